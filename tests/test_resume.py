"""Kill and resume: `jdem run` in subprocesses, SIGKILLed twice at random times mid-run, then `--resume`.

The interrupted run must end bitwise identical to an uninterrupted one (every
dataset of the run file and every leaf of the final checkpoint), lose at most
the work since its last checkpoint, and keep its snapshots readable.
"""

from __future__ import annotations

import os
import random
import signal
import subprocess
import time
from pathlib import Path

import tomli_w
from helpers import attributes_but_run_id, checkpoint_attributes, finish, start_run, wait_for_checkpoint_after

from jdem.runs.run_file import differing_datasets, open_run

STEPS_PER_CHUNK = 1000
CHECKPOINT_CHUNKS = 10
CHUNKS = 100
# 64 particles falling onto the bottom wall: 100 chunks, a checkpoint every 10, a snapshot every 5. (Growth of the
# contact list and SIGINT are covered in-process by tests/test_run_cli.py, where they cost less time.)
CONFIG = {
    "run": {
        "duration_s": CHUNKS * STEPS_PER_CHUNK * 4e-6,
        "particle_count": 64,
        "seed": 3,
        "time_step_s": 4e-6,
        "steps_per_chunk": STEPS_PER_CHUNK,
        "snapshot_interval_s": 5 * STEPS_PER_CHUNK * 4e-6,
        "checkpoint_interval_steps": CHECKPOINT_CHUNKS * STEPS_PER_CHUNK,
    },
    "box": {"size_m": [0.012, 0.012, 0.03]},
    "contact_list": {"pairs_per_particle": 4.0, "cell_capacity": 12},
}


def kill_after_next_checkpoint(
    process: subprocess.Popen, checkpoint: Path, chunks_done: int, delay_s: float
) -> tuple[dict, str]:
    """SIGKILL `process` `delay_s` after its first checkpoint beyond `chunks_done`; returns the checkpoint left
    and the process's output."""
    wait_for_checkpoint_after(process, checkpoint, chunks_done)
    time.sleep(delay_s)
    assert process.poll() is None, "the run ended before it could be killed"
    process.send_signal(signal.SIGKILL)
    code, output = finish(process)
    assert code == -signal.SIGKILL
    left = checkpoint_attributes(checkpoint)
    assert chunks_done < left["chunks_done"] < CHUNKS
    return left, output


def assert_at_most_the_work_since_the_checkpoint_is_lost(out: Path, checkpoint: dict) -> None:
    with open_run(out) as run:  # the snapshots up to the checkpoint (and any after it) are readable
        assert run.snapshot_count >= checkpoint["snapshot_count"]
        steps = [run.snapshot(i).step for i in range(run.snapshot_count)]
    lost_steps = steps[-1] - checkpoint["chunks_done"] * STEPS_PER_CHUNK
    # at most one checkpoint interval: a kill between the snapshot of a checkpoint's chunk and that checkpoint
    # (the driver appends the snapshot first) leaves the snapshot of the interval's last chunk, exactly an interval
    assert steps == sorted(steps) and lost_steps <= CHECKPOINT_CHUNKS * STEPS_PER_CHUNK


def test_sigkill_twice_then_resume_gives_the_uninterrupted_trajectory_bitwise(tmp_path):
    config = tmp_path / "config.toml"
    config.write_text(tomli_w.dumps(CONFIG))
    (tmp_path / "reference").mkdir()
    reference_out = tmp_path / "reference" / "run.h5"
    reference = start_run(config, reference_out)  # runs beside the interrupted one
    out = tmp_path / "run.h5"
    checkpoint = out.with_suffix(".checkpoint.h5")
    rng = random.Random(os.urandom(8))
    delays_s = [rng.uniform(0.0, 0.3) for _ in range(2)]

    # SIGKILL at a random time after the first periodic checkpoint, and again after the resumed run's first.
    killed, _ = kill_after_next_checkpoint(start_run(config, out), checkpoint, 0, delays_s[0])
    assert_at_most_the_work_since_the_checkpoint_is_lost(out, killed)
    process = start_run(config, out, "--resume")
    killed_again, output = kill_after_next_checkpoint(process, checkpoint, killed["chunks_done"], delays_s[1])
    assert f"resuming from step {killed['chunks_done'] * STEPS_PER_CHUNK} " in output
    assert_at_most_the_work_since_the_checkpoint_is_lost(out, killed_again)

    code, output = finish(start_run(config, out, "--resume"))
    assert code == 0 and f"resuming from step {killed_again['chunks_done'] * STEPS_PER_CHUNK} " in output, output
    code, output = finish(reference)
    assert code == 0, output

    assert checkpoint_attributes(checkpoint)["chunks_done"] == CHUNKS
    assert differing_datasets(out, reference_out) == [], f"kill delays {delays_s}"
    assert differing_datasets(checkpoint, reference_out.with_suffix(".checkpoint.h5")) == [], f"kill delays {delays_s}"
    assert attributes_but_run_id(out) == attributes_but_run_id(reference_out)  # the config and the time step
