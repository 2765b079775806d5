"""Files lose nothing under concurrent use, a full disk and memory limits (issue 15).

- one writer per run: a second `jdem run` (or `--resume`, `--force`, `export --force`) on a run that a
  running `jdem run` writes refuses at once (exit 2, naming the file and the PID), and the first run's file
  is the undisturbed run's; a lock left by a SIGKILLed run does not block `--resume`;
- a full disk (an injected ENOSPC) at a snapshot, a checkpoint, the XDMF sidecar and a fields file stops
  at the first failed write (exit 3, one line, no library traceback, no temporary left), and `--resume`
  (or running `jdem fields` again) gives the undisturbed result;
- a read-only output folder is refused before anything is written (exit 2);
- a run too large for the memory is refused before anything is allocated (exit 2, naming run.particle_count).
"""

from __future__ import annotations

import errno
import os
import re
import signal
import time
from pathlib import Path
from types import SimpleNamespace

import h5py
import numpy as np
import pytest
import tomli_w
from contact_runs import contacts, cylindrical_point, write_run
from helpers import finish, start_run, wait_for_checkpoint_after
from ring_helpers import INNER_RADIUS_M, RING_TABLE

import jdem.runs.checkpoint as checkpoint
import jdem.runs.run_file as run_file
from jdem.cli import EXIT_CONFIG_ERROR, EXIT_SIMULATION_ERROR, main
from jdem.runs import file_safety
from jdem.runs.file_safety import lock_path
from jdem.runs.run_file import differing_datasets, open_run

ROOT = Path(__file__).parents[1]
# 64 particles falling in a box: 8 chunks of 250 steps, a snapshot after every chunk, a checkpoint after every 2
CONFIG = {
    "run": {
        "duration_s": 0.008,
        "particle_count": 64,
        "seed": 3,
        "time_step_s": 4e-6,
        "steps_per_chunk": 250,
        "snapshot_interval_s": 0.001,
        "checkpoint_interval_steps": 500,
    },
    "box": {"size_m": [0.012, 0.012, 0.03]},
    "contact_list": {"pairs_per_particle": 0.5, "cell_capacity": 12},
}
SNAPSHOTS = 9
ENOSPC_MESSAGE = "No space left on device (errno 28, ENOSPC)"


def run_cli(*args: str | Path) -> int:
    return main([str(arg) for arg in args])


def temporaries(directory: Path) -> list[str]:
    return sorted(path.name for path in directory.iterdir() if path.name.endswith(".tmp"))


@pytest.fixture(scope="module")
def config(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("config") / "config.toml"
    path.write_text(tomli_w.dumps(CONFIG))
    return path


@pytest.fixture(scope="module")
def reference(config, tmp_path_factory) -> Path:
    """The undisturbed run."""
    out = tmp_path_factory.mktemp("reference") / "run.h5"
    assert run_cli("run", config, "--out", out, "--no-progress") == 0
    return out


def assert_undisturbed(out: Path, reference: Path) -> None:
    assert differing_datasets(out, reference) == []
    assert differing_datasets(out.with_suffix(".checkpoint.h5"), reference.with_suffix(".checkpoint.h5")) == []
    assert sorted(path.name for path in out.parent.iterdir()) == ["run.checkpoint.h5", "run.h5", "run.xdmf"]


def wait_for_lock(process, out: Path, timeout_s: float = 120.0) -> None:
    """Wait until the running `process` holds the lock of `out` (its lock file names its PID)."""
    lock = lock_path(out)
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if lock.exists() and f"PID {process.pid} " in lock.read_text():
            return
        if process.poll() is not None:
            pytest.fail(f"jdem run ended (code {process.returncode}) before taking its lock:\n{process.stdout.read()}")
        time.sleep(0.01)
    pytest.fail("no lock within the timeout")


# --- one writer per run ---


def test_a_second_writer_is_refused_at_once_and_the_first_run_is_undisturbed(config, reference, tmp_path, capsys):
    out = tmp_path / "run.h5"
    first = start_run(config, out)
    try:
        wait_for_lock(first, out)
        for mode in (["--resume"], ["--force"], []):
            started = time.monotonic()
            assert run_cli("run", config, "--out", out, "--no-progress", *mode) == EXIT_CONFIG_ERROR
            assert time.monotonic() - started < 5.0  # at once: before building anything
            error = capsys.readouterr().err
            assert error.count("\n") == 1, error
            assert f"{out} is being written by another process (PID {first.pid} on " in error, error
        wait_for_checkpoint_after(first, out.with_suffix(".checkpoint.h5"), -1)  # the run file exists
        assert run_cli("export", out, "--force") == EXIT_CONFIG_ERROR  # the sidecar is the run's: a writer too
        assert f"PID {first.pid}" in capsys.readouterr().err
        with open_run(out) as run:  # readers keep working
            assert run.snapshot_count >= 1
    finally:
        code, output = finish(first)
    assert code == 0, output
    assert_undisturbed(out, reference)


def test_a_lock_left_by_a_killed_run_does_not_block_resume(config, reference, tmp_path, capsys):
    out = tmp_path / "run.h5"
    process = start_run(config, out)
    wait_for_checkpoint_after(process, out.with_suffix(".checkpoint.h5"), 0)
    os.kill(process.pid, signal.SIGKILL)
    code, _ = finish(process)
    assert code == -signal.SIGKILL
    assert lock_path(out).exists()  # left behind, but no longer held
    assert run_cli("run", config, "--out", out, "--no-progress", "--resume") == 0
    assert "resuming from step" in capsys.readouterr().out
    assert_undisturbed(out, reference)


# --- a full disk ---


class _FailsWhenReleased:
    """What h5py does on a full disk: a chunk written when its dataset is released fails, and h5py can only
    report it as an "Exception ignored" (through `sys.unraisablehook`)."""

    def __del__(self) -> None:
        raise RuntimeError(
            "Can't decrement id ref count (file write failed: time = Thu Dec 17 08:52:38 2026\n, filename = "
            "'run.h5', file descriptor = 3, errno = 28, error message = 'No space left on device', buf = 0x0)"
        )


@pytest.mark.parametrize("how", ["raised", "ignored by h5py"])
def test_a_full_disk_at_a_snapshot_stops_there_and_resume_gives_the_undisturbed_run(
    config, reference, tmp_path, capsys, monkeypatch, how
):
    out = tmp_path / "run.h5"
    original = run_file._append_rows
    calls = []

    def failing_append_rows(dataset, rows):
        if dataset.name == "/particles/velocity":
            calls.append(dataset.name)
            if len(calls) == 4:  # snapshot 3 (0 is written by create_run_file)
                if how == "raised":
                    raise OSError(errno.ENOSPC, "No space left on device")
                _FailsWhenReleased()
        return original(dataset, rows)

    monkeypatch.setattr(run_file, "_append_rows", failing_append_rows)
    assert run_cli("run", config, "--out", out, "--no-progress") == EXIT_SIMULATION_ERROR
    error = capsys.readouterr().err
    assert error.count("\n") == 1 and "Traceback" not in error and "Exception ignored" not in error, error
    assert f"writing a snapshot to the run file {out} failed: {ENOSPC_MESSAGE}" in error, error
    assert "the run stopped at t = 0.003 s" in error and "--resume" in error
    assert len(calls) == 4  # stopped at the first failure
    assert temporaries(tmp_path) == [] and not lock_path(out).exists()
    with open_run(out) as run:  # as of its last committed snapshot
        assert run.snapshot_count == 3
    monkeypatch.undo()
    assert run_cli("run", config, "--out", out, "--no-progress", "--resume") == 0
    assert_undisturbed(out, reference)


def failing_image_writes(monkeypatch, suffix: str, failing_call: int) -> list[Path]:
    """Make the `failing_call`-th whole-file write of a file named *`suffix` fail half-way with ENOSPC."""
    original = run_file.write_image
    calls: list[Path] = []

    def write_image(path, data):
        if path.name.endswith(suffix):
            calls.append(path)
            if len(calls) == failing_call:
                original(path, data[: len(data) // 2])  # the temporary exists, then the disk is full
                raise OSError(errno.ENOSPC, "No space left on device", str(path))
        return original(path, data)

    monkeypatch.setattr(run_file, "write_image", write_image)
    monkeypatch.setattr(checkpoint, "write_image", write_image)
    return calls


def test_a_full_disk_at_a_checkpoint_keeps_the_last_one_and_resume_gives_the_undisturbed_run(
    config, reference, tmp_path, capsys, monkeypatch
):
    out = tmp_path / "run.h5"
    failing_image_writes(monkeypatch, ".checkpoint.h5.tmp", 3)  # the checkpoint after chunk 4 (the first is at t = 0)
    assert run_cli("run", config, "--out", out, "--no-progress") == EXIT_SIMULATION_ERROR
    error = capsys.readouterr().err
    assert error.count("\n") == 1 and "Traceback" not in error, error
    assert f"writing the checkpoint {out.with_suffix('.checkpoint.h5')} failed: {ENOSPC_MESSAGE}" in error, error
    assert "the run stopped at t = 0.004 s; the last checkpoint" in error
    assert temporaries(tmp_path) == []
    with h5py.File(out.with_suffix(".checkpoint.h5"), "r") as handle:
        assert handle.attrs["chunks_done"] == 2
    monkeypatch.undo()
    assert run_cli("run", config, "--out", out, "--no-progress", "--resume") == 0
    assert_undisturbed(out, reference)


def test_a_full_disk_at_the_sidecar_stops_the_run_and_resume_gives_the_undisturbed_run(
    config, reference, tmp_path, capsys, monkeypatch
):
    out = tmp_path / "run.h5"
    original = Path.write_text
    sidecars = []

    def failing_write_text(self, *args, **kwargs):
        if self.name.endswith(".xdmf.tmp"):
            sidecars.append(self)
            if len(sidecars) == 2:
                self.touch()  # the temporary exists, then the disk is full
                raise OSError(errno.ENOSPC, "No space left on device", str(self))
        return original(self, *args, **kwargs)

    monkeypatch.setattr(Path, "write_text", failing_write_text)
    assert run_cli("run", config, "--out", out, "--no-progress") == EXIT_SIMULATION_ERROR
    error = capsys.readouterr().err
    assert error.count("\n") == 1 and f"writing the XDMF sidecar {out.with_suffix('.xdmf')} failed: {ENOSPC_MESSAGE}" in error
    assert temporaries(tmp_path) == []
    monkeypatch.undo()
    assert run_cli("run", config, "--out", out, "--no-progress", "--resume") == 0
    assert_undisturbed(out, reference)


def ring_run(directory: Path) -> Path:
    """A tiny synthetic ring-cell run (two touching spheres, one apart, one fixed)."""
    radius = 1.1e-3
    position = np.array([cylindrical_point(15e-3, 0.5, 5e-3), cylindrical_point(15e-3 + 2.2e-3 - 1e-5, 0.5, 5e-3),
                         cylindrical_point(22e-3, 0.2, 3e-3), cylindrical_point(INNER_RADIUS_M, 0.7, 5e-3)])
    velocity = np.zeros((4, 3))
    snapshots = [(t, position, velocity, contacts([(0, 1)], [1e-5], [f])) for t, f in ((0.0, 9e-3), (1.0, 1e-3))]
    return write_run(directory / "run.h5", RING_TABLE, np.full(4, radius), np.array([1e-5, 1e-5, 1e-5, 1.0]),
                     np.array([0, 0, 0, 1], bool), snapshots)


def test_a_full_disk_at_a_fields_file_leaves_nothing_and_a_rerun_gives_the_undisturbed_file(tmp_path, capsys, monkeypatch):
    run = ring_run(tmp_path)
    options = ["--from", "0", "--kernel", "bin", "--bin-size", "8e-3", "--no-progress"]
    assert main(["fields", str(run), *options, "--out", str(tmp_path / "reference.h5")]) == 0
    failing_image_writes(monkeypatch, "fields.h5.tmp", 1)
    out = tmp_path / "fields.h5"
    capsys.readouterr()
    assert main(["fields", str(run), *options, "--out", str(out)]) == EXIT_SIMULATION_ERROR
    error = capsys.readouterr().err
    assert error == f"jdem fields: error: writing the fields file {out} failed: {ENOSPC_MESSAGE}\n"
    assert not out.exists() and temporaries(tmp_path) == [] and not lock_path(out).exists()
    monkeypatch.undo()
    assert main(["fields", str(run), *options, "--out", str(out)]) == 0
    assert differing_datasets(out, tmp_path / "reference.h5") == []


# --- a read-only folder ---


def test_an_unwritable_output_folder_is_refused_before_anything_is_written(config, tmp_path, capsys, monkeypatch):
    folder = tmp_path / "out"
    folder.mkdir()
    access = os.access
    monkeypatch.setattr(file_safety.os, "access", lambda path, mode: False if Path(path) == folder else access(path, mode))
    assert run_cli("run", config, "--out", folder / "run.h5", "--no-progress") == EXIT_CONFIG_ERROR
    error = capsys.readouterr().err
    assert f"cannot write {folder / 'run.h5'}: the folder {folder} is not writable" in error, error
    assert list(folder.iterdir()) == []


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into a 0o555 folder (permission bits do not stop it)")
def test_a_read_only_output_folder_is_refused_before_anything_is_written(config, tmp_path, capsys):
    folder = tmp_path / "read_only"
    folder.mkdir()
    folder.chmod(0o555)
    try:
        assert run_cli("run", config, "--out", folder / "run.h5", "--no-progress") == EXIT_CONFIG_ERROR
        assert "is not writable" in capsys.readouterr().err
        assert list(folder.iterdir()) == []
    finally:
        folder.chmod(0o755)


# --- memory ---


@pytest.mark.parametrize("mode", [[], ["--estimate"]])
def test_a_run_too_large_for_the_memory_is_refused_before_allocating(tmp_path, capsys, monkeypatch, mode):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    out = tmp_path / "out" / "run.h5"
    started = time.monotonic()
    config = ROOT / "experiments" / "ring_paper_full.toml"
    target = [] if mode else ["--out", out]
    assert run_cli("run", config, "--set", "run.particle_count=100000000", *target, *mode) == EXIT_CONFIG_ERROR
    assert time.monotonic() - started < 10.0
    error = capsys.readouterr().err
    assert error.startswith("jdem run: error: run.particle_count = 100000000: the run needs about ") and error.count("\n") == 1
    assert "of memory at its peak, more than the " in error and " available (" in error and "lower run.particle_count" in error
    assert list(tmp_path.iterdir()) == []


def test_the_estimate_prints_the_memory_beside_the_time(config, capsys):
    assert run_cli("run", config, "--estimate") == 0
    printed = capsys.readouterr().out
    assert "expected wall time: " in printed and "  expected peak memory: about " in printed and " available (" in printed


def test_a_full_disk_at_the_run_file_s_creation_leaves_nothing(config, tmp_path, capsys, monkeypatch):
    out = tmp_path / "run.h5"
    failing_image_writes(monkeypatch, "run.h5.tmp", 1)
    assert run_cli("run", config, "--out", out, "--no-progress") == EXIT_SIMULATION_ERROR
    error = capsys.readouterr().err
    assert error.count("\n") == 1 and f"writing the run file {out} failed: {ENOSPC_MESSAGE}" in error, error
    assert "the run stopped at t = 0 s before its first checkpoint: free space, then start it again (with --force if files were left)" in error
    assert list(tmp_path.iterdir()) == []


def test_too_little_free_space_stops_the_run_before_the_append_and_resume_gives_the_undisturbed_run(
    config, reference, tmp_path, capsys, monkeypatch
):
    out = tmp_path / "run.h5"
    checks = []

    def statvfs(path):
        checks.append(path)
        return SimpleNamespace(f_bavail=0 if len(checks) == 3 else 2**40, f_frsize=1)  # full before snapshot 3

    monkeypatch.setattr(file_safety.os, "statvfs", statvfs)
    assert run_cli("run", config, "--out", out, "--no-progress") == EXIT_SIMULATION_ERROR
    error = capsys.readouterr().err
    assert f"writing a snapshot to the run file {out} failed: {ENOSPC_MESSAGE}: about " in error and " needed, 0 free" in error
    assert error.count("\n") == 1 and temporaries(tmp_path) == []
    with open_run(out) as run:
        assert run.snapshot_count == 3 and run.closed_cleanly  # HDF5 never met the full disk
    monkeypatch.undo()
    assert run_cli("run", config, "--out", out, "--no-progress", "--resume") == 0
    assert_undisturbed(out, reference)


def test_an_atomic_replacement_fsyncs_file_and_folder_and_a_failed_one_keeps_the_old_file(tmp_path, monkeypatch):
    """`jdem.atomic_files.write_bytes_atomically`, under every whole-file output (the filling cache, the
    calibration's reports, the fault record): the new bytes land under the name only after the temporary is
    fsynced, and the folder is fsynced after the rename; a write that fails half-way (ENOSPC) raises
    `FileWriteError` naming the output, leaves the old file as it was and no temporary beside it."""
    from jdem import atomic_files
    from jdem.errors import FileWriteError

    path = tmp_path / "report.json"
    synced: list[Path] = []
    fsync = atomic_files.fsync_path
    monkeypatch.setattr(atomic_files, "fsync_path", lambda target: (synced.append(Path(target)), fsync(target))[1])
    atomic_files.write_bytes_atomically(path, b"old", "the report")
    assert path.read_bytes() == b"old" and synced == [atomic_files.temporary_path(path), tmp_path]
    per_process = atomic_files.temporary_path(path, per_process=True)
    assert per_process.parent == tmp_path and str(os.getpid()) in per_process.name != atomic_files.temporary_path(path).name

    def half_written(target: Path, data) -> None:
        Path(target).write_bytes(bytes(data)[: len(data) // 2])
        raise OSError(errno.ENOSPC, "No space left on device", str(target))

    monkeypatch.setattr(atomic_files, "write_image", half_written)
    for per_process in (False, True):
        with pytest.raises(FileWriteError, match=rf"writing the report {path} failed: {re.escape(ENOSPC_MESSAGE)}; free space"):
            atomic_files.write_bytes_atomically(path, b"new content", "the report", "free space", per_process=per_process)
        assert path.read_bytes() == b"old" and sorted(tmp_path.iterdir()) == [path]


def test_a_locus_csv_whose_write_fails_keeps_the_old_file_and_exits_3(tmp_path, monkeypatch, capsys):
    """The CSV writers (`jdem.runs.csv_files`) replace their file atomically: `jdem locus --out --force` over an
    existing CSV on a full disk exits 3 naming the CSV, and the old CSV is still there, whole."""
    from test_locus_cli import write_synthetic

    from jdem import atomic_files
    from jdem.cli import main

    fields, out = write_synthetic(tmp_path / "fields.h5"), tmp_path / "locus.csv"
    assert main(["locus", str(fields), "--out", str(out)]) == 0
    before = out.read_bytes()

    def full_disk(target: Path, data) -> None:
        Path(target).write_bytes(bytes(data)[:10])
        raise OSError(errno.ENOSPC, "No space left on device", str(target))

    monkeypatch.setattr(atomic_files, "write_image", full_disk)
    capsys.readouterr()
    assert main(["locus", str(fields), "--out", str(out), "--force"]) == 3
    assert f"writing the locus CSV {out} failed" in capsys.readouterr().err
    assert out.read_bytes() == before and sorted(path.name for path in tmp_path.iterdir()) == ["fields.h5", "locus.csv"]
