"""Output paths: the check every command makes before it writes a file.

`check_output_path` refuses a file name with the wrong suffix, a file in a
folder that does not exist, and an existing file unless overwriting was asked
for, each with a `ConfigError` naming the option, so that a command fails
before it has computed or written anything. This module imports no JAX.
"""

from __future__ import annotations

from pathlib import Path

from jdem.errors import ConfigError


def check_output_path(flag: str, path: Path, overwrite: bool, suffix: str) -> None:
    """Raise `ConfigError` unless `path` can be written: right suffix, existing folder, no file unless `overwrite`."""
    if path.suffix.lower() != suffix:
        raise ConfigError(flag, str(path), f"a file name ending in {suffix}")
    if not path.parent.is_dir():
        raise ConfigError(flag, str(path), "a file in an existing directory")
    if path.exists() and not overwrite:
        raise ConfigError(flag, str(path), "a file that does not exist yet (or pass --force to overwrite)")
