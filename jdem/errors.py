"""Errors that jdem reports to its users."""

from __future__ import annotations

from typing import Any


class ConfigError(ValueError):
    """An invalid parameter: names the parameter, the value given and the allowed range.

    The command line turns it into a one-line message and exit code 2.
    """

    def __init__(self, parameter: str, value: Any, allowed: str, message: str | None = None) -> None:
        self.parameter = parameter
        self.value = value
        self.allowed = allowed
        super().__init__(message or f"invalid {parameter} = {value!r}: allowed {allowed}")


class SimulationError(RuntimeError):
    """A run that cannot continue (NaN, explosion, escaped particle); says what, where and why."""


class FileWriteError(SimulationError):
    """A failed write (disk full, file removed, no permission): the command stops at the first one.

    The command line turns it into a one-line message and exit code 3. `path` is the file, `problem` the OS
    error on one line, `advice` what to do (e.g. free space, then --resume).
    """

    def __init__(self, path: Any, what: str, problem: str, advice: str = "") -> None:
        self.path = path
        self.what = what
        self.problem = problem
        self.advice = advice
        text = f"writing {what} {path} failed: {problem}"
        super().__init__(f"{text}; {advice}" if advice else text)
