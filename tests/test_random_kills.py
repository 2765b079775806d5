"""Six SIGKILLs at seeded random points of one small `jdem run`, each followed by `--resume`.

The run (16 particles falling onto the bottom wall, 32 chunks of 200 steps, a
snapshot after every chunk, a checkpoint after every 2) is killed six times
and resumed with `--resume` after each kill. The kill points come from a seeded
`random.Random` (`KILL_SEED`):

- "external": the test sends SIGKILL at a random moment (0–30 ms) after the
  run has checkpointed past a random chunk: inside a chunk, between chunks, or
  during an append or a checkpoint, wherever the process is then;
- "append": the run kills itself (SIGKILL) inside its k-th snapshot append,
  after the j-th of the datasets has grown and before the commit marker
  `/time` is extended (`KILLER`, which wraps `jdem.runs.run_file._append_rows`);
- "checkpoint": the run kills itself inside its k-th checkpoint, while the
  temporary file is being written, or once it is complete but not yet renamed,
  or after the rename but before the XDMF sidecar is rewritten.

After every kill the test checks that the checkpoint is readable (it verifies
its checksum) and never goes back, that the run file opens and holds at least
the checkpoint's snapshots, in order and readable, losing at most the work
since the checkpoint; at the end, that every snapshot any killed file held is
bitwise that of an uninterrupted run (no snapshot lost or altered), and that
the final run file and checkpoint equal the uninterrupted run's in every
dataset, with no temporary file left behind.

Speed: the subprocesses share a JAX persistent compilation cache (in the test's
temporary directory): only the first run compiles; the uninterrupted reference
run starts once it was killed (so that no process reads a cache entry while
another writes it) and runs beside the resumed ones.
"""

from __future__ import annotations

import json
import os
import random
import signal
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import tomli_w
from helpers import attributes_but_run_id, checkpoint_attributes, finish, start_run, wait_for_checkpoint_after

from jdem.runs.checkpoint import read_checkpoint_file
from jdem.runs.run_file import differing_datasets, open_run

KILL_SEED = 20240607
STEPS_PER_CHUNK = 200
CHUNKS = 32
CHECKPOINT_CHUNKS = 2
TIME_STEP_S = 4e-6
CONFIG = {
    "run": {
        "duration_s": CHUNKS * STEPS_PER_CHUNK * TIME_STEP_S,
        "particle_count": 16,
        "seed": 5,
        "time_step_s": TIME_STEP_S,
        "steps_per_chunk": STEPS_PER_CHUNK,
        "snapshot_interval_s": STEPS_PER_CHUNK * TIME_STEP_S,
        "checkpoint_interval_steps": CHECKPOINT_CHUNKS * STEPS_PER_CHUNK,
    },
    "box": {"size_m": [0.012, 0.012, 0.03]},
    "contact_list": {"pairs_per_particle": 4.0, "cell_capacity": 12},  # room enough: the list never grows
}
ROWS_BEFORE_THE_TIME_AXIS = 9  # an append grows 6 contact and 3 particle datasets before the scalars and /time
KILLS = ("external", "external", "append", "append", "checkpoint", "checkpoint")

# Runs `jdem` (argv[2:]) and SIGKILLs itself at the point described by the JSON argv[1]:
# {"event": "append", "occurrence": k, "part": j}: in the k-th append, after the j-th dataset grew;
# {"event": "checkpoint", "occurrence": k, "part": "writing" | "written" | "renamed"}: in the k-th checkpoint.
KILLER = '''
import json, os, signal, sys

import jdem.runs.checkpoint
import jdem.runs.driver
import jdem.runs.run_file
from jdem.cli import main

plan = json.loads(sys.argv[1])
count = {"append": 0, "rows": 0, "checkpoint": 0}


def die(where):
    print(f"killing myself {where}", flush=True)
    os.kill(os.getpid(), signal.SIGKILL)


def counted(event, function):
    def wrapper(*args, **kwargs):
        count[event] += 1
        count["rows"] = 0
        return function(*args, **kwargs)
    return wrapper


def due():
    return count[plan["event"]] == plan["occurrence"]


if plan["event"] == "append":
    append_rows = jdem.runs.run_file._append_rows

    def rows(dataset, values):
        append_rows(dataset, values)
        count["rows"] += 1
        if due() and count["rows"] == plan["part"]:
            die(f"in append {count['append']} after {dataset.name} grew")

    jdem.runs.run_file._append_rows = rows
    jdem.runs.driver.append_snapshot = counted("append", jdem.runs.driver.append_snapshot)
else:
    jdem.runs.driver.save_checkpoint = counted("checkpoint", jdem.runs.driver.save_checkpoint)
    digest, replace, write_xdmf = jdem.runs.checkpoint.digest, jdem.runs.checkpoint.replace_atomically, jdem.runs.driver.write_xdmf

    def at(part, function):
        def wrapper(*args, **kwargs):
            if due() and plan["part"] == part:
                die(f"in checkpoint {count['checkpoint']} ({part})")
            return function(*args, **kwargs)
        return wrapper

    jdem.runs.checkpoint.digest = at("writing", digest)  # the datasets are in the temporary file, its attributes not yet
    jdem.runs.checkpoint.replace_atomically = at("written", replace)
    jdem.runs.driver.write_xdmf = at("renamed", write_xdmf)

sys.exit(main(sys.argv[2:]))
'''


def kill_plan(rng: random.Random) -> list[dict]:
    """The six kills in a random order; the first is external (the first launch must leave a checkpoint)."""
    later = list(KILLS[1:])
    rng.shuffle(later)
    plan = []
    for event in [KILLS[0], *later]:
        if event == "external":
            plan.append({"event": event, "after_chunks": 2 * rng.randint(1, 2), "delay_s": rng.uniform(0.0, 0.03)})
        elif event == "append":
            plan.append({"event": event, "occurrence": rng.randint(1, 3), "part": rng.randint(1, ROWS_BEFORE_THE_TIME_AXIS)})
        else:
            part = rng.choice(["writing", "written", "renamed"])
            plan.append({"event": event, "occurrence": rng.randint(1, 2), "part": part})
    return plan


def compilation_cache(directory: Path) -> dict[str, str]:
    """The environment of a subprocess that caches every compiled function in `directory`."""
    return os.environ | {
        "JAX_COMPILATION_CACHE_DIR": str(directory),
        "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0",
        "JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES": "0",
    }


def snapshots(path: Path) -> list[dict[str, np.ndarray]]:
    """Every committed snapshot of a run file, as arrays (time, step, motion, contacts)."""
    with open_run(path) as run:
        taken = []
        for index in range(run.snapshot_count):
            snapshot = run.snapshot(index)
            contacts = snapshot.contacts
            taken.append({
                "time": np.asarray(snapshot.time_s), "step": np.asarray(snapshot.step),
                "position": snapshot.position_m, "velocity": snapshot.velocity_m_per_s,
                "angular_velocity": snapshot.angular_velocity_rad_per_s, "pairs": contacts.pairs,
                "normal_force": contacts.normal_force_N, "tangential_force": contacts.tangential_force_N,
                "overlap": contacts.overlap_m, "max_overlap": contacts.max_overlap_m, "branch": contacts.branch,
            })
    return taken


def same_bits(one: dict[str, np.ndarray], other: dict[str, np.ndarray]) -> bool:
    return all(one[name].dtype == other[name].dtype and one[name].tobytes() == other[name].tobytes() for name in one)


def test_six_random_sigkills_then_resume_give_the_uninterrupted_run_bitwise(tmp_path: Path) -> None:
    config = tmp_path / "config.toml"
    config.write_text(tomli_w.dumps(CONFIG))
    (tmp_path / "reference").mkdir()
    reference_out = tmp_path / "reference" / "run.h5"
    reference = None  # started once the first run compiled everything into the cache
    killer = tmp_path / "killer.py"
    killer.write_text(KILLER)
    environment = compilation_cache(tmp_path / "cache")
    out = tmp_path / "run" / "run.h5"
    out.parent.mkdir()
    checkpoint = out.with_suffix(".checkpoint.h5")
    plan = kill_plan(random.Random(KILL_SEED))

    chunks_done = 0  # of the last checkpoint
    kept: list[list[dict[str, np.ndarray]]] = []  # the snapshots each killed run file held
    for number, kill in enumerate(plan):
        context = f"kill {number} {kill} (seed {KILL_SEED})"
        resume = ["--resume"] if number else []
        if kill["event"] == "external":
            process = start_run(config, out, *resume, env=environment)
            wait_for_checkpoint_after(process, checkpoint, chunks_done + kill["after_chunks"] - 1)
            time.sleep(kill["delay_s"])
            assert process.poll() is None, f"{context}: the run ended before it could be killed"
            process.send_signal(signal.SIGKILL)
        else:
            process = start_run(config, out, *resume, launcher=[sys.executable, str(killer), json.dumps(kill)], env=environment)
        code, output = finish(process)
        assert code == -signal.SIGKILL, f"{context}: exit code {code}\n{output}"
        assert (kill["event"] != "external") == ("killing myself" in output), f"{context}\n{output}"  # where planned
        if number:
            assert f"resuming from step {chunks_done * STEPS_PER_CHUNK} " in output, f"{context}\n{output}"

        arrays, metadata = read_checkpoint_file(checkpoint)  # readable, checksum verified
        assert chunks_done <= metadata["chunks_done"] < CHUNKS, context
        assert int(arrays["state/step"]) == metadata["chunks_done"] * STEPS_PER_CHUNK, context
        chunks_done = metadata["chunks_done"]
        held = snapshots(out)  # the run file opens (also if killed in an append) and its snapshots are readable
        steps = [int(snapshot["step"]) for snapshot in held]
        assert len(held) >= metadata["snapshot_count"], context
        assert steps == [STEPS_PER_CHUNK * index for index in range(len(held))], context
        assert steps[-1] - chunks_done * STEPS_PER_CHUNK <= CHECKPOINT_CHUNKS * STEPS_PER_CHUNK, context  # lost at most
        kept.append(held)
        if reference is None:
            reference = start_run(config, reference_out, env=environment)  # beside the interrupted run
        print(f"{context}: checkpoint after {chunks_done} chunks, {len(held)} snapshots; {output.splitlines()[-1]}")

    code, output = finish(start_run(config, out, "--resume", env=environment))
    assert code == 0 and f"resuming from step {chunks_done * STEPS_PER_CHUNK} " in output, output
    code, output = finish(reference)
    assert code == 0, output

    assert checkpoint_attributes(checkpoint)["chunks_done"] == CHUNKS
    assert differing_datasets(out, reference_out) == [], f"kill plan {plan}"
    assert differing_datasets(checkpoint, reference_out.with_suffix(".checkpoint.h5")) == [], f"kill plan {plan}"
    assert attributes_but_run_id(out) == attributes_but_run_id(reference_out)
    uninterrupted = snapshots(reference_out)
    assert len(uninterrupted) == CHUNKS + 1
    for number, held in enumerate(kept):  # whatever a killed run file held was the uninterrupted run's
        assert all(same_bits(snapshot, uninterrupted[index]) for index, snapshot in enumerate(held)), f"kill {number}"
    assert sorted(path.name for path in out.parent.iterdir()) == ["run.checkpoint.h5", "run.h5", "run.xdmf"]


@pytest.mark.parametrize("seed", [KILL_SEED])
def test_the_kill_plan_covers_appends_checkpoints_and_external_kills(seed: int) -> None:
    plan = kill_plan(random.Random(seed))
    assert len(plan) >= 5 and plan[0]["event"] == "external"
    assert sorted(kill["event"] for kill in plan) == sorted(KILLS)
