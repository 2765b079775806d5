"""Atomic file replacement: a file that is always its old content or its new one, never a partial write.

The pattern every jdem output follows (run files, checkpoints, the filling cache, the calibration's
reports, the compiled native library): write the new content to a temporary beside the file
(`temporary_for`, removed if the write fails), fsync it, rename it over the file and fsync the
folder (`replace_atomically`), so that a crash or a power cut at any point leaves the old file or
the new one, and the rename itself survives. `write_bytes_atomically` does all of it for bytes
already in memory and turns an `OSError` (a full disk, no permission) into a `FileWriteError` that
names the file.

A loose module (rank 0 in docs/architecture.md): it imports nothing of jdem but its errors, and no
JAX, so that every layer can write its files through it.
"""

from __future__ import annotations

import contextlib
import os
from pathlib import Path
from typing import Iterator

from jdem.errors import FileWriteError, describe


def fsync_path(path: Path) -> None:
    """Flush a file's (or a folder's) data to the disk."""
    descriptor = os.open(path, os.O_RDONLY)
    try:
        os.fsync(descriptor)
    finally:
        os.close(descriptor)


def temporary_path(path: Path, per_process: bool = False) -> Path:
    """The name under which `path` is written before `replace_atomically`, in the same folder.

    `path.tmp`, or `.path.<pid>.tmp` with `per_process` (for a file that no writer's lock guards, such as
    the filling cache, which two processes may write at once: each then renames a whole file of its own).
    """
    path = Path(path)
    return path.with_name(f".{path.name}.{os.getpid()}.tmp" if per_process else f"{path.name}.tmp")


@contextlib.contextmanager
def temporary_for(path: Path, per_process: bool = False) -> Iterator[Path]:
    """The temporary name of `path` (`temporary_path`); removed if the block fails."""
    temporary = temporary_path(path, per_process)
    try:
        yield temporary
    except BaseException:
        with contextlib.suppress(OSError):
            temporary.unlink()
        raise


def replace_atomically(temporary: Path, path: Path) -> None:
    """fsync `temporary`, rename it to `path` and fsync the folder: `path` is always old or new, never partial."""
    fsync_path(temporary)
    os.replace(temporary, path)
    fsync_path(Path(path).parent)


def write_image(path: Path, data: memoryview | bytes) -> None:
    """Write the bytes `data` to the file `path` (a new file); raises `OSError` on a failed write."""
    with Path(path).open("wb") as stream:
        stream.write(data)


def write_bytes_atomically(
    path: Path,
    data: memoryview | bytes,
    what: str,
    advice: str = "",
    per_process: bool = False,
    create_folder: bool = False,
) -> None:
    """Replace the file `path` by `data` atomically (`temporary_for`, `write_image`, `replace_atomically`),
    creating its folder first with `create_folder`.

    Raises `FileWriteError` naming `what`, `path` and the OS error (and `advice`, what to do) if any step
    fails; the temporary is then removed and `path` is as it was.
    """
    path = Path(path)
    try:
        if create_folder:
            path.parent.mkdir(parents=True, exist_ok=True)
        with temporary_for(path, per_process) as temporary:
            write_image(temporary, data)
            replace_atomically(temporary, path)
    except OSError as error:
        raise FileWriteError(path, what, describe(error), advice) from error
