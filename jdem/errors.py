"""Errors that jdem reports to its users."""

from __future__ import annotations

import errno as errno_codes
import os
import re
from typing import Any

_ERRNO_IN_MESSAGE = re.compile(r"errno = (\d+)")  # how HDF5's messages state the OS error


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


def describe(error: BaseException) -> str:
    """An OS error on one line: "No space left on device (errno 28, ENOSPC)", without HDF5's multi-line details."""
    code = getattr(error, "errno", None)
    if not isinstance(code, int):
        found = _ERRNO_IN_MESSAGE.search(str(error))
        code = int(found.group(1)) if found else None
    if isinstance(code, int) and code in errno_codes.errorcode:
        return f"{os.strerror(code)} (errno {code}, {errno_codes.errorcode[code]})"
    return " ".join(str(error).split()) or type(error).__name__
