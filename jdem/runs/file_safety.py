"""Safe output files: one writer per output, and writes that stop at their first failure.

One writer: `writer_lock(path)` holds an exclusive `fcntl.flock` on the lock
file `path.lock` (e.g. `run.h5.lock`) beside the output for as long as the
writing command runs. The lock file holds the writer's PID, host, command
and start time, for the message a second writer gets: it refuses at once with
`OutputLockedError` (a `ConfigError`: exit code 2) before writing anything.
The kernel releases a flock when its process ends, however it ends, so a
lock file left by a killed process (SIGKILL) blocks nothing: the next writer
takes it over. The holder removes the lock file when it is done. Readers take
no lock.

Checked writes: `checked_writes(path)` turns every failure while writing an
HDF5 file into one `FileWriteError` (exit code 3 from the command line) that
names the file and the OS error, including the failures h5py cannot raise
(HDF5 writes cached chunks when a dataset or file is closed, and h5py reports
an error there only as an "Exception ignored" traceback on stderr).
(The temporary, fsync and rename of a whole-file write are `jdem.atomic_files`'.) `require_space`
stops a write before HDF5 meets a full disk; HDF5 cannot close a file whose
writes failed (and may crash at exit), so after such a failure the command
line ends its process without exit handlers (`hdf5_write_failed`).

This module imports no JAX.
"""

from __future__ import annotations

import contextlib
import datetime
import errno as errno_codes
import fcntl
import os
import socket
import sys
from pathlib import Path
from typing import Iterator

from jdem.errors import ConfigError, FileWriteError, SimulationError, describe

LOCK_SUFFIX = ".lock"


def lock_path(path: Path) -> Path:
    """`run.h5` -> `run.h5.lock`."""
    return path.with_name(path.name + LOCK_SUFFIX)


class OutputLockedError(ConfigError):
    """Another process is writing this output (it holds the output's lock)."""

    def __init__(self, flag: str, path: Path, holder: str) -> None:
        message = (
            f"{path} is being written by another process ({holder}; lock {lock_path(path)}): "
            "wait for it to end or stop it (a stopped run continues with --resume)"
        )
        super().__init__(flag, str(path), "an output that no other process is writing", message)


def _holder(descriptor: int) -> str:
    try:
        text = os.pread(descriptor, 4096, 0).decode(errors="replace").strip()
    except OSError:
        text = ""
    return text or "PID unknown"


def check_writable_folder(flag: str, path: Path) -> None:
    """Raise `ConfigError` if the folder of `path` (or its nearest existing parent) cannot be written."""
    folder = path.parent
    while not folder.exists() and folder != folder.parent:
        folder = folder.parent
    if not os.access(folder, os.W_OK | os.X_OK):
        message = f"cannot write {path}: the folder {folder} is not writable (choose another {flag} or fix its permissions)"
        raise ConfigError(flag, str(path), "a file in a writable folder", message)


@contextlib.contextmanager
def writer_lock(path: Path, flag: str = "--out", create_folder: bool = False) -> Iterator[None]:
    """Hold the exclusive writer's lock of the output `path` while the block runs.

    Raises `OutputLockedError` if another process holds it, and `ConfigError` if
    the folder cannot be written (or, without `create_folder`, does not exist).
    With `create_folder`, missing folders are created, and removed again if the
    block leaves them empty.
    """
    path = Path(path)
    check_writable_folder(flag, path)
    created: list[Path] = []
    if create_folder:
        missing = [parent for parent in (path.parent, *path.parent.parents) if not parent.exists()]
        created = missing  # deepest first
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
        except OSError as error:
            raise ConfigError(flag, str(path), "a file in a folder that can be created", f"cannot create {path.parent}: {describe(error)}") from error
    lock = lock_path(path)
    try:
        descriptor = _acquire(lock, path, flag)
    except BaseException:
        _remove_empty(created)
        raise
    try:
        holder = (
            f"PID {os.getpid()} on {socket.gethostname()}, `{' '.join(sys.argv) or 'python'}`, since "
            f"{datetime.datetime.now(datetime.timezone.utc):%Y-%m-%d %H:%M:%S} UTC"
        )
        with contextlib.suppress(OSError):  # the holder's line is for messages only (it may not fit a full disk)
            os.ftruncate(descriptor, 0)
            os.pwrite(descriptor, (holder + "\n").encode(), 0)
        yield
    finally:
        with contextlib.suppress(OSError):
            os.unlink(lock)  # while still holding it: a waiting writer then sees another file and retries
        os.close(descriptor)
        _remove_empty(created)


def _acquire(lock: Path, path: Path, flag: str) -> int:
    while True:
        try:
            descriptor = os.open(lock, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
        except OSError as error:
            message = f"cannot write beside {path}: {describe(error)} (choose another {flag} or fix the folder)"
            raise ConfigError(flag, str(path), "a file in a writable folder", message) from error
        try:
            fcntl.flock(descriptor, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = _holder(descriptor)
            os.close(descriptor)
            raise OutputLockedError(flag, path, holder) from None
        try:  # the previous holder may have removed the file between our open and flock
            current = os.stat(lock)
        except FileNotFoundError:
            current = None
        if current is not None and os.path.samestat(os.fstat(descriptor), current):
            return descriptor
        os.close(descriptor)


def _remove_empty(folders: list[Path]) -> None:
    for folder in folders:
        with contextlib.suppress(OSError):
            folder.rmdir()


class _Failures:
    """What h5py reports only through `sys.unraisablehook` / `sys.excepthook` while writing: kept as one-line
    texts (`describe`), never as the exceptions, whose tracebacks would keep alive the HDF5 object that is
    being released (HDF5 then crashes)."""

    def __init__(self) -> None:
        self.errors: list[str] = []

    def unraisable(self, report) -> None:  # noqa: ANN001
        if report.exc_value is not None:
            self.errors.append(describe(report.exc_value))

    def exception(self, kind, value, traceback) -> None:  # noqa: ANN001
        self.errors.append(describe(value))


@contextlib.contextmanager
def checked_writes(path: Path, what: str) -> Iterator[_Failures]:
    """Raise `FileWriteError` naming `path` and the OS error for any failure while the block writes `path`.

    A failure h5py cannot raise (while it closes a dataset or the file) is
    collected instead of printed; `raise_collected(failures, ...)` turns it
    into the error inside the block (e.g. before a commit marker is written),
    and the end of the block does in any case.
    """
    global _hdf5_failed
    failures = _Failures()
    previous = sys.unraisablehook, sys.excepthook
    sys.unraisablehook, sys.excepthook = failures.unraisable, failures.exception
    try:
        try:
            yield failures
        finally:
            sys.unraisablehook, sys.excepthook = previous
    except SimulationError:  # a `FileWriteError` already (or a fault of the caller's)
        raise
    except (OSError, RuntimeError) as error:  # h5py raises both for HDF5's failed writes
        _hdf5_failed = True  # (also for a plain write: the process then ends without exit handlers, harmlessly)
        raise FileWriteError(path, what, failures.errors[0] if failures.errors else describe(error)) from error
    except BaseException as error:
        if failures.errors:
            _hdf5_failed = True
            raise FileWriteError(path, what, failures.errors[0]) from error
        raise
    if failures.errors:
        _hdf5_failed = True
        raise FileWriteError(path, what, failures.errors[0])


_hdf5_failed = False


def hdf5_write_failed() -> bool:
    """Whether a write inside HDF5 failed in this process (HDF5 may then crash in its exit handler)."""
    return _hdf5_failed


def require_space(path: Path, what: str, needed_bytes: int) -> None:
    """Raise `FileWriteError` (ENOSPC) if the file system of `path` has less than `needed_bytes` free, so that
    a full disk stops a write before HDF5 meets it."""
    try:
        stats = os.statvfs(Path(path).parent)
    except OSError:
        return
    free = stats.f_bavail * stats.f_frsize
    if free < needed_bytes:
        problem = f"{describe(OSError(errno_codes.ENOSPC, ''))}: about {needed_bytes} bytes needed, {free} free"
        raise FileWriteError(path, what, problem)


def raise_collected(failures: _Failures, path: Path, what: str) -> None:
    """Raise `FileWriteError` if a write inside `checked_writes` has failed so far."""
    if failures.errors:
        raise FileWriteError(path, what, failures.errors[0])
