"""`jdem run` options: `--resume --until` (extending a run bitwise), `--set` overrides, `--estimate`.

The extension test runs a tiny box (64 particles falling onto the bottom wall,
chunks of 1000 steps, a snapshot every 2 chunks) for 2500 steps, extends it to
3000 (stopped right after the extension rewrote the checkpoint, then resumed:
the first chunk runs the 500 steps left of the longer run's third chunk; the
old end snapshot at step 2500 is dropped) and then to 6000 (from a chunk
boundary; the end snapshot at step 3000 is not on the grid and is dropped), and
compares every dataset of the run file and of the final checkpoint with a run
configured for 6000 steps from the start.
"""

from __future__ import annotations

import tomllib
from pathlib import Path

import h5py
import pytest
import tomli_w

from jdem.runs import driver
from jdem.runs.checkpoint import read_checkpoint_file
from jdem.cli import main
from jdem.runs.run_file import differing_datasets, open_run

TIME_STEP_S = 4e-6
CONFIG = {
    "run": {
        "duration_s": 2500 * TIME_STEP_S,
        "particle_count": 64,
        "seed": 3,
        "time_step_s": TIME_STEP_S,
        "steps_per_chunk": 1000,
        "snapshot_interval_s": 2000 * TIME_STEP_S,
    },
    "box": {"size_m": [0.012, 0.012, 0.03]},
    "contact_list": {"pairs_per_particle": 4.0, "cell_capacity": 12},
}
LONG_S = 6000 * TIME_STEP_S


def run_cli(*args) -> int:
    return main([str(arg) for arg in args])


@pytest.fixture(scope="module")
def config_path(tmp_path_factory):
    path = tmp_path_factory.mktemp("config") / "box.toml"
    path.write_text(tomli_w.dumps(CONFIG))
    return path


def recorded_duration(path) -> float:
    with open_run(path) as run:
        return tomllib.loads(run.config_toml)["run"]["duration_s"]


def test_an_extended_run_is_bitwise_the_run_configured_longer_from_the_start(config_path, tmp_path, capsys, monkeypatch):
    reference = tmp_path / "reference.h5"
    assert run_cli("run", config_path, "--out", reference, "--no-progress", "--set", f"run.duration_s={LONG_S!r}") == 0
    out = tmp_path / "run.h5"
    assert run_cli("run", config_path, "--out", out, "--no-progress") == 0
    with open_run(out) as run:
        assert run.dataset("step")[:].tolist() == [0, 2000, 2500]
    capsys.readouterr()

    # extending to 3000 steps, stopped at once after the extension rewrote the checkpoint (as a kill there would)
    def stop(*args):
        raise KeyboardInterrupt

    monkeypatch.setattr(driver, "_advance", stop)
    assert run_cli("run", config_path, "--out", out, "--no-progress", "--resume", "--until", 3000 * TIME_STEP_S) == 130
    monkeypatch.undo()
    printed = capsys.readouterr().out
    assert "extending the run to t = 0.012 s (3000 steps)" in printed and "resuming from step 2500 " in printed
    arrays, metadata = read_checkpoint_file(out.with_suffix(".checkpoint.h5"))
    assert int(arrays["state/step"]) == 2500 and (metadata["chunks_done"], metadata["snapshot_count"]) == (2, 2)
    with open_run(out) as run:
        assert run.dataset("step")[:].tolist() == [0, 2000]  # 2500 was the old end, off the new grid
    assert recorded_duration(out) == 3000 * TIME_STEP_S

    # the checkpoint now belongs to the 3000-step run: resuming it (no --until) runs the rest of its third chunk
    assert run_cli("run", config_path, "--out", out, "--no-progress", "--resume", "--set", f"run.duration_s={3000 * TIME_STEP_S!r}") == 0
    with open_run(out) as run:
        assert run.dataset("step")[:].tolist() == [0, 2000, 3000]

    assert run_cli("run", config_path, "--out", out, "--no-progress", "--resume", "--until", LONG_S) == 0
    assert differing_datasets(out, reference) == []
    assert differing_datasets(out.with_suffix(".checkpoint.h5"), reference.with_suffix(".checkpoint.h5")) == []
    with h5py.File(out, "r") as extended, h5py.File(reference, "r") as configured:
        assert extended.attrs["config_toml"] == configured.attrs["config_toml"]
    _, metadata = read_checkpoint_file(out.with_suffix(".checkpoint.h5"))
    assert metadata["chunks_done"] == 6 and tomllib.loads(metadata["config_toml"])["run"]["duration_s"] == LONG_S
    assert out.with_suffix(".xdmf").read_text().count("<Time ") == 4

    # done: the same --until again changes nothing; a plain --resume with the file's shorter duration is refused
    before = out.read_bytes()
    assert run_cli("run", config_path, "--out", out, "--resume", "--until", LONG_S) == 0
    assert "already complete" in capsys.readouterr().out
    assert run_cli("run", config_path, "--out", out, "--resume") == 2
    error = capsys.readouterr().err
    assert "to continue or extend it to another duration, give --until" in error
    assert "run.duration_s: 0.024 in the run, 0.01 in the config" in error
    assert out.read_bytes() == before


def test_until_cannot_shorten_a_run_nor_start_one_nor_change_more_than_the_duration(config_path, tmp_path, capsys):
    out = tmp_path / "run.h5"
    assert run_cli("run", config_path, "--out", out, "--no-progress") == 0
    before = out.read_bytes(), out.with_suffix(".checkpoint.h5").read_bytes()
    capsys.readouterr()
    assert run_cli("run", config_path, "--out", out, "--resume", "--until", 0.004) == 2
    assert "the run is already at t = 0.01 s (step 2500), beyond the asked end t = 0.004 s" in capsys.readouterr().err
    assert run_cli("run", config_path, "--out", out, "--resume", "--until", 0.02, "--set", "run.seed=4") == 2
    assert "run.seed: 3 in the run, 4 in the config" in capsys.readouterr().err
    assert run_cli("run", config_path, "--out", tmp_path / "new.h5", "--until", 0.02) == 2
    assert "--until extends an existing run: use it with --resume" in capsys.readouterr().err
    assert run_cli("run", config_path, "--out", out, "--resume", "--until", -1) == 2
    assert "invalid --until = -1.0: allowed > 0 s" in capsys.readouterr().err
    assert (out.read_bytes(), out.with_suffix(".checkpoint.h5").read_bytes()) == before
    assert not (tmp_path / "new.h5").exists()


def test_set_overrides_are_recorded_and_validated_like_the_file(config_path, tmp_path, capsys):
    out = tmp_path / "run.h5"
    overrides = ("--set", "run.duration_s=0.004", "--set", "contact.adhesive_over_elastic=0.4", "--set", "run.precision=float32")
    assert run_cli("run", config_path, "--out", out, "--no-progress", *overrides) == 0
    with open_run(out) as run:
        stored = tomllib.loads(run.config_toml)
    assert stored["run"]["duration_s"] == 0.004 and stored["contact"]["adhesive_over_elastic"] == 0.4
    assert stored["run"]["precision"] == "float32" and stored["run"]["seed"] == 3


@pytest.mark.parametrize(
    ("assignment", "message"),
    [
        ("contact.adhesive_over_elastik=0.2", "unknown key contact.adhesive_over_elastik (did you mean 'adhesive_over_elastic'?)"),
        ("contakt.adhesive_over_elastic=0.2", "unknown key contakt (did you mean 'contact'?)"),
        ("contact.adhesive_over_elastic=-1", "invalid contact.adhesive_over_elastic = -1.0: allowed >= 0"),
        ("run.seed=three", "invalid run.seed = 'three': allowed an integer"),
        ("run.precision=float16", "invalid run.precision = 'float16': allowed one of 'float64', 'float32'"),
        ("run.seed.low=1", "invalid --set = 'run.seed.low=1': allowed a key inside a table (run.seed is not a table)"),
        ("adhesion", "invalid --set = 'adhesion': allowed KEY=VALUE with a dotted key"),
        ("contact..model=linear", "invalid --set = 'contact..model=linear': allowed KEY=VALUE"),
    ],
)
def test_bad_set_overrides_exit_2_and_write_nothing(config_path, tmp_path, capsys, assignment, message):
    assert run_cli("run", config_path, "--out", tmp_path / "run.h5", "--set", assignment) == 2
    error = capsys.readouterr().err
    assert error.startswith("jdem run: error: ") and message in error, error
    assert list(tmp_path.iterdir()) == []


def test_estimate_measures_the_rate_and_writes_nothing(config_path, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert run_cli("run", config_path, "--estimate", "--set", "run.duration_s=0.04") == 0
    printed = capsys.readouterr().out
    assert "estimate for the box scenario (nothing is written):" in printed
    assert "N = 64 particles (64 free, 0 fixed); 10000 steps (0.04 s); 6.4e+05 particle-steps" in printed
    rate = float(printed.split("  rate: ")[1].split(" particle-steps/s")[0])
    slowest, fastest = (float(value) for value in printed.split("the median of 3 timings of 200 steps (")[1].split(")")[0].split(" to "))
    assert slowest <= rate <= fastest
    wall_s = float(printed.split("expected wall time: ")[1].split(" s in the time loop")[0])
    assert rate > 0.0 and wall_s == pytest.approx(6.4e5 / rate, rel=1e-2)  # both printed to 3 digits
    assert list(tmp_path.iterdir()) == []
    assert run_cli("run", config_path) == 2
    assert "invalid --out = None: allowed a run file (.h5) to write (required unless --estimate)" in capsys.readouterr().err


def test_estimate_of_a_ring_cell_without_its_filling_measures_the_filling_and_fills_nothing(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    ring = Path(__file__).parents[1] / "experiments" / "ring_tiny.toml"
    assert run_cli("run", ring, "--estimate", "--set", "run.particle_count=100") == 0
    printed = capsys.readouterr().out
    assert f"filling: not cached ({tmp_path / 'cache' / 'jdem' / 'fillings'}" in printed
    assert "it is computed first, for at most 112000 steps ([filling] max_duration_s = 0.4 s" in printed
    assert "particle-steps/s, the median of 3 timings of 200 steps (" in printed
    assert ") of the filling from its loose initial lattice" in printed
    assert "(100 free, " in printed and "138362 steps (0.5 s)" in printed and " of filling, then " in printed
    # nothing written but, in a process that had not built them yet, the native kernels in the cache
    assert [path.name for path in tmp_path.iterdir()] in ([], ["cache"])
    assert not (tmp_path / "cache" / "jdem" / "fillings").exists() or not any((tmp_path / "cache" / "jdem" / "fillings").iterdir())
