"""`jdem run` and `jdem export` in-process: outputs, schedule, bad inputs, overwrite protection, faults."""

from __future__ import annotations

import contextlib
import io
import json
import shutil
import signal
import tomllib
from pathlib import Path

import h5py
import numpy as np
import pytest

from jdem.runs import driver
from jdem.runs.checkpoint import read_checkpoint_file
from jdem.runs.restart import state_template
from jdem.runs.run_file import differing_datasets, open_run
from jdem.pytree import replace
from jdem.scenarios import build_scenario, parse_config

from helpers import run_cli, write_config

# 64 particles falling onto the bottom wall: 8 chunks of 1000 steps, a snapshot after every chunk, a checkpoint
# after every 2. The contact list starts with 32 pair slots and overflows in the 7th chunk, as the bed forms.
BASE = {
    "run": {
        "duration_s": 0.032,
        "particle_count": 64,
        "seed": 3,
        "time_step_s": 4e-6,
        "steps_per_chunk": 1000,
        "snapshot_interval_s": 0.004,
        "checkpoint_interval_steps": 2000,
    },
    "box": {"size_m": [0.012, 0.012, 0.03]},
    "contact_list": {"pairs_per_particle": 0.5, "cell_capacity": 12},
}
SHORT = {"run": {"duration_s": 0.004}}  # one chunk, no contacts yet


def with_changes(base: dict, changes: dict) -> dict:
    """`base` with the (nested) `changes` applied."""
    merged = {key: dict(value) if isinstance(value, dict) else value for key, value in base.items()}
    for key, value in changes.items():
        if isinstance(value, dict) and isinstance(merged.get(key), dict):
            merged[key] = merged[key] | value
        else:
            merged[key] = value
    return merged


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory):
    """One complete run of BASE, shared by the tests that only read its outputs."""
    directory = tmp_path_factory.mktemp("run")
    config = write_config(directory, BASE)
    out = directory / "run.h5"
    with contextlib.redirect_stdout(io.StringIO()) as printed:
        code = run_cli("run", config, "--out", out)
    return code, config, out, printed.getvalue()


def test_a_run_writes_trajectory_checkpoint_and_sidecar(finished_run):
    code, config, out, printed = finished_run
    assert code == 0
    with open_run(out) as run:
        assert run.snapshot_count == 9
        assert np.array_equal(run.dataset("step")[:], np.arange(9) * 1000)
        assert np.allclose(run.time_s, np.arange(9) * 1000 * 4e-6, rtol=1e-12)
        stored = tomllib.loads(run.config_toml)
        defaults = {"checkpoint_interval_wall_s": 600.0, "precision": "float64", "max_overlap_over_min_radius": 0.5}
        assert stored["run"] == BASE["run"] | defaults
        assert stored["box"]["walls"] == ["z-"] and stored["contact"]["model"] == "luding"
        assert run.attributes["time_step_s"] == 4e-6
        assert np.all(run.radius_m > 0) and not run.fixed.any()
        last = run.snapshot(8)
        assert last.position_m.shape == (64, 3) and np.all(np.isfinite(last.position_m))
        assert last.contacts.count > 0 and np.all(last.contacts.overlap_m > 0.0)
        assert np.all(last.contacts.pairs[:, 0] < last.contacts.pairs[:, 1])
        assert np.all(last.contacts.max_overlap_m > 0.0)
    arrays, metadata = read_checkpoint_file(out.with_suffix(".checkpoint.h5"))
    assert metadata["chunks_done"] == 8 and metadata["snapshot_count"] == 9 and int(arrays["state/step"]) == 8000
    assert metadata["pair_capacity"] > 32  # grown, recorded, and said
    grew = [line for line in printed.splitlines() if line.startswith("the contact list grew")]
    assert grew and grew[0].startswith("the contact list grew (32 -> ") and "was redone with them" in grew[0]
    assert f"-> {metadata['pair_capacity']:,} pair slots" in grew[-1]
    assert out.with_suffix(".xdmf").read_text().count("<Time ") == 9


def test_the_start_message_states_time_step_collision_time_and_cost(tmp_path, capsys):
    config = write_config(tmp_path, with_changes(BASE, SHORT))
    assert run_cli("run", config, "--out", tmp_path / "new" / "run.h5") == 0  # creates the directory
    captured = capsys.readouterr()
    assert "dt = 4e-06 s (configured; t_c = 0.0001807 s" in captured.out
    assert "6.4e+04 particle-steps" in captured.out and "completed t = 0.004 s" in captured.out
    assert "step/s" in captured.err and "t = 0.004/0.004 s" in captured.err  # the progress bar


def test_existing_output_is_not_overwritten_without_force(finished_run, tmp_path, capsys):
    _, config, out, _ = finished_run
    before = out.read_bytes()
    assert run_cli("run", config, "--out", out) == 2
    assert "use --force to overwrite or --resume to continue" in capsys.readouterr().err
    assert out.read_bytes() == before


def test_force_replaces_a_run(tmp_path):
    config = write_config(tmp_path, with_changes(BASE, SHORT))
    out = tmp_path / "run.h5"
    (out.parent / "run.fault.json").write_text("{}")
    out.write_bytes(b"an old run")
    assert run_cli("run", config, "--out", out, "--force") == 0
    with open_run(out) as run:
        assert run.snapshot_count == 2
    assert not (out.parent / "run.fault.json").exists()


def test_resume_of_a_complete_run_does_nothing(finished_run, capsys):
    _, config, out, _ = finished_run
    before = out.read_bytes()
    assert run_cli("run", config, "--out", out, "--resume") == 0
    assert "already complete" in capsys.readouterr().out
    assert out.read_bytes() == before


def test_resume_with_another_config_refuses_and_shows_the_difference(finished_run, tmp_path, capsys):
    _, _, out, _ = finished_run
    before = out.read_bytes()
    changed = write_config(tmp_path, with_changes(BASE, {"run": {"seed": 4}, "contact": {"friction_coefficient": 0.5}}))
    assert run_cli("run", changed, "--out", out, "--resume") == 2
    error = capsys.readouterr().err
    assert "the config differs from the run's" in error
    assert "run.seed: 3 in the run, 4 in the config" in error
    assert "contact.friction_coefficient: 0.01 in the run, 0.5 in the config" in error
    assert out.read_bytes() == before


def test_resume_without_a_checkpoint_or_with_a_corrupt_one_is_refused(finished_run, tmp_path, capsys):
    _, config, finished, _ = finished_run
    out = tmp_path / "run.h5"
    shutil.copy(finished, out)
    assert run_cli("run", config, "--out", out, "--resume") == 2
    assert "no checkpoint" in capsys.readouterr().err
    checkpoint = shutil.copy(finished.with_suffix(".checkpoint.h5"), out.with_suffix(".checkpoint.h5"))
    with h5py.File(checkpoint, "r+") as handle:
        handle.attrs["snapshot_count"] = 1
    assert run_cli("run", config, "--out", out, "--resume") == 2
    assert "checksum mismatch" in capsys.readouterr().err
    assert differing_datasets(out, finished) == []


BAD_CONFIGS = [
    ({"run": {"duraton_s": 1.0}}, "unknown key run.duraton_s (did you mean 'duration_s'?)"),
    ({"run": {"particle_count": "many"}}, "invalid run.particle_count = 'many': allowed an integer"),
    ({"run": {"particle_count": 0}}, "invalid run.particle_count = 0: allowed >= 1"),
    ({"run": {"duration_s": -1.0}}, "invalid run.duration_s = -1.0: allowed > 0"),
    ({"run": {"time_step_s": 1e-4}}, "run.time_step_s <= t_c/10 = 1.807e-05 s (t_c = 0.0001807 s)"),
    ({"run": {"precision": "float16"}}, "invalid run.precision = 'float16': allowed one of 'float64', 'float32'"),
    ({"run": {"steps_per_chunk": 0}}, "invalid run.steps_per_chunk = 0"),
    ({"run": {"particle_count": 5000}}, "invalid particle count = 5000: allowed <= 81 lattice sites"),
    ({"box": {"walls": ["x-"]}}, "no wall on a periodic axis (x- is periodic)"),
    ({"box": {"walls": ["bottom"]}}, "invalid box.walls = ['bottom']: allowed faces from x-, x+"),
    ({"box": {"walls": ["z-", "z-"]}}, "each face at most once"),
    ({"box": {"size_m": [0.012, 0.012]}}, "invalid box.size_m = [0.012, 0.012]: allowed a list of 3 values"),
    ({"box": {"size_m": [0.006, 0.012, 0.03]}}, "= 0.006: allowed >= 3"),
    ({"box": {"periodic": [True, "no", False]}}, "invalid box.periodic[1] = 'no': allowed true or false"),
    ({"contact": {"plastic_over_elastic": 1.5}}, "invalid contact.plastic_over_elastic = 1.5: allowed > 0 and < 1"),
    ({"contact": {"normal_viscosity_kg_per_s": 10.0}}, "the contact is over-damped"),
    ({"contact_list": {"cell_capacity": 0}}, "invalid contact_list.cell_capacity = 0: allowed >= 1"),
    ({"scenario": "ring"}, "invalid scenario = 'ring': allowed one of 'box'"),
    ({"partikles": {}}, "unknown key partikles (did you mean 'particles'?)"),
]


@pytest.mark.parametrize(("changes", "message"), BAD_CONFIGS)
def test_bad_configs_exit_2_with_a_message_and_write_nothing(tmp_path, capsys, changes, message):
    config = write_config(tmp_path, with_changes(BASE, changes))
    out_dir = tmp_path / "out"
    out_dir.mkdir()
    assert run_cli("run", config, "--out", out_dir / "run.h5") == 2
    error = capsys.readouterr().err
    assert error.startswith("jdem run: error: ") and message in error
    assert list(out_dir.iterdir()) == []


def test_missing_duration_missing_file_and_bad_toml_exit_2(tmp_path, capsys):
    config = write_config(tmp_path, {"run": {"particle_count": 8}})
    assert run_cli("run", config, "--out", tmp_path / "run.h5") == 2
    assert "run.duration_s = None: allowed a value (this key is required)" in capsys.readouterr().err
    assert run_cli("run", tmp_path / "absent.toml", "--out", tmp_path / "run.h5") == 2
    assert "allowed an existing TOML file" in capsys.readouterr().err
    broken = tmp_path / "broken.toml"
    broken.write_text("[run\nduration_s = 1")
    assert run_cli("run", broken, "--out", tmp_path / "run.h5") == 2
    assert "valid TOML" in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["broken.toml", "config.toml"]


def test_particles_escaping_through_a_face_without_wall_stop_the_run(tmp_path, capsys):
    table = with_changes(BASE, {"box": {"walls": []}})
    config = write_config(tmp_path, table)
    out = tmp_path / "run.h5"
    assert run_cli("run", config, "--out", out) == 3
    error = capsys.readouterr().err
    assert "jdem run: simulation stopped: " in error
    assert "particle(s) left the box [0, 0.012 × 0.012 × 0.03] m" in error
    fault = json.loads(out.with_suffix(".fault.json").read_text())
    assert fault["particle_ids"] and "left the box" in fault["error"]
    with open_run(out) as run:  # the last good checkpoint and its snapshots are kept
        positions = np.stack([run.snapshot(i).position_m for i in range(run.snapshot_count)])
    assert np.all(positions[..., 2] >= 0.0)
    _, metadata = read_checkpoint_file(out.with_suffix(".checkpoint.h5"))
    assert metadata["chunks_done"] < 8


def test_an_overlap_above_the_limit_stops_the_run_as_an_explosion(tmp_path, capsys):
    table = with_changes(BASE, {"run": {"max_overlap_over_min_radius": 1e-9}})
    config = write_config(tmp_path, table)
    out = tmp_path / "run.h5"
    assert run_cli("run", config, "--out", out) == 3
    error = capsys.readouterr().err
    assert "explosion: an overlap reached" in error and "between particles" in error
    assert json.loads(out.with_suffix(".fault.json").read_text())["particle_ids"]


def test_float32_precision_reaches_the_state_and_the_particles():
    scenario = build_scenario(parse_config(with_changes(BASE, {"run": {"precision": "float32"}})))
    state = state_template(scenario)
    assert state.motion.position_m.dtype == np.float32 and state.contacts.history.max_overlap_m.dtype == np.float32
    assert scenario.particles.radius_m.dtype == np.float32 and state.time_s.dtype == np.float64


def test_export_writes_the_sidecar_and_protects_an_existing_one(finished_run, tmp_path, capsys):
    _, _, out, _ = finished_run
    assert run_cli("export", out) == 2
    assert "use --force to overwrite" in capsys.readouterr().err
    elsewhere = tmp_path / "view.xdmf"
    assert run_cli("export", out, "--xdmf", elsewhere) == 0
    text = elsewhere.read_text()
    assert text.count("<Time ") == 9 and f"{Path('..') / out.parent.name / out.name}:/particles/position" in text
    assert run_cli("export", out, "--force") == 0
    assert run_cli("export", tmp_path / "absent.h5", "--xdmf", tmp_path / "x.xdmf") == 2


def test_sigint_checkpoints_and_resume_continue_bitwise_after_a_contact_list_growth(
    finished_run, tmp_path, monkeypatch, capsys
):
    _, config, reference, _ = finished_run
    append = driver.append_snapshot
    appended = []

    def append_then_interrupt(path, snapshot):  # Ctrl-C arrives while the 7th chunk's snapshot is written
        append(path, snapshot)
        appended.append(snapshot.step)
        if len(appended) == 7:
            signal.raise_signal(signal.SIGINT)

    monkeypatch.setattr(driver, "append_snapshot", append_then_interrupt)
    out = tmp_path / "run.h5"
    before = signal.getsignal(signal.SIGINT)  # the default handler, or SIG_IGN where the suite runs in the background
    assert run_cli("run", config, "--out", out, "--no-progress") == 130
    assert "interrupted at t = 0.028 s (step 7000)" in capsys.readouterr().out
    monkeypatch.undo()
    assert signal.getsignal(signal.SIGINT) is before  # the run's handler is gone, the one before it is back
    _, interrupted = read_checkpoint_file(out.with_suffix(".checkpoint.h5"))
    assert interrupted["chunks_done"] == 7 and interrupted["snapshot_count"] == 8
    assert interrupted["pair_capacity"] > 32  # the list grew before the interruption

    assert run_cli("run", config, "--out", out, "--resume", "--no-progress") == 0
    assert "resuming from step 7000 " in capsys.readouterr().out
    assert differing_datasets(out, reference) == []
    assert differing_datasets(out.with_suffix(".checkpoint.h5"), reference.with_suffix(".checkpoint.h5")) == []


def test_a_nan_in_the_state_stops_the_run_keeping_the_last_checkpoint(tmp_path, capsys, monkeypatch):
    """A velocity that becomes NaN during the third chunk: exit 3, a message with the time window and the
    likely cause, the fault file, and the run file and checkpoint of the chunks before (none lost)."""
    calls = {"count": 0}
    real_run_chunk = driver.run_chunk

    def poisoned_run_chunk(system, state, law, particles, num_steps):
        calls["count"] += 1
        if calls["count"] == 3:
            velocity = state.motion.velocity_m_per_s.at[5, 0].set(np.nan)
            state = replace(state, motion=replace(state.motion, velocity_m_per_s=velocity))
        return real_run_chunk(system, state, law, particles, num_steps)

    monkeypatch.setattr(driver, "run_chunk", poisoned_run_chunk)
    out = tmp_path / "run.h5"
    assert run_cli("run", write_config(tmp_path, BASE), "--out", out) == 3
    error = capsys.readouterr().err
    assert "simulation stopped: a position or force became NaN/Inf between t = " in error and "time step too large" in error
    fault = json.loads(out.with_suffix(".fault.json").read_text())
    assert "NaN/Inf" in fault["error"] and fault["chunk_start_step"] > 0
    with open_run(out) as run:
        assert run.snapshot_count >= 1 and np.all(np.isfinite(run.dataset("particles/velocity")[: run.snapshot_count]))
    _, metadata = read_checkpoint_file(out.with_suffix(".checkpoint.h5"))
    assert metadata["chunks_done"] == 2  # the two good chunks are kept; the poisoned one is not committed
