"""`jdem sweep`: members against single runs, sharding over 2 CPU devices, bitwise resume, an isolated fault,
bad inputs, and member files that the other commands read."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import tomllib
from pathlib import Path

import h5py
import jax
import numpy as np
import pytest

from jdem.runs import sweep
from jdem.runs.checkpoint import read_checkpoint_file
from jdem.runs.run_file import differing_datasets, open_run
from jdem.scenarios import parse_config
from jdem.scenarios.ring_cell import make_cell

from helpers import run_cli, write_config

jax.devices()  # JAX's backend starts with this process's device count: `--devices 64` cannot add devices here

# 27 particles falling under 60 m/s² onto the bottom wall of a low box: 8 chunks of 500 steps, a snapshot after
# every chunk, a checkpoint after every 2; contacts from the 4th chunk on.
BOX = {
    "run": {
        "duration_s": 0.016,
        "particle_count": 27,
        "seed": 3,
        "time_step_s": 4e-6,
        "steps_per_chunk": 500,
        "snapshot_interval_s": 0.002,
        "checkpoint_interval_steps": 1000,
    },
    "box": {"size_m": [0.012, 0.012, 0.0125], "gravity_m_per_s2": [0.0, 0.0, -60.0]},
    "contact_list": {"pairs_per_particle": 3.0, "cell_capacity": 12},
}
ADHESION = "contact.adhesive_over_elastic=0,0.2"
LABELS = ("member_000_kc0", "member_001_kc0.2")


def trajectory(path: Path) -> dict[str, np.ndarray]:
    """The per-particle series of a run file (all snapshots)."""
    with open_run(path) as run:
        return {name: run.dataset(f"particles/{name}")[: run.snapshot_count] for name in ("position", "velocity")}


@pytest.fixture(scope="module")
def swept(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """The config and the folder of an uninterrupted two-member sweep (kc/k2 = 0, 0.2)."""
    directory = tmp_path_factory.mktemp("sweep")
    config = write_config(directory, BOX)
    assert run_cli("sweep", config, "--values", ADHESION, "--out", directory / "out", "--no-progress") == 0
    return config, directory / "out"


def test_the_members_are_the_single_runs_of_their_configs(swept, tmp_path):
    """Each member file records its full config, and `jdem run` of that config gives its trajectory to round-off."""
    _, folder = swept
    for label, adhesion in zip(LABELS, (0.0, 0.2)):
        member = folder / f"{label}.h5"
        with open_run(member) as run:
            recorded = tomllib.loads(run.config_toml)
            assert run.snapshot_count == 9
        assert recorded["contact"]["adhesive_over_elastic"] == adhesion
        single = tmp_path / f"{label}.h5"
        assert run_cli("run", write_config(tmp_path, recorded, f"{label}.toml"), "--out", single, "--no-progress") == 0
        ours, theirs = trajectory(member), trajectory(single)
        for name in ours:
            np.testing.assert_allclose(ours[name], theirs[name], rtol=1e-9, atol=1e-12, err_msg=f"{label} {name}")
    rows = (folder / "summary.csv").read_text().splitlines()
    assert rows[0].startswith("member,run_file,adhesive_over_elastic,friction_coefficient,parameters,status")
    assert [row.split(",")[5] for row in rows[1:]] == ["completed", "completed"]


def test_an_interrupted_sweep_resumes_bitwise(swept, tmp_path, monkeypatch, capsys):
    config, reference = swept
    append = sweep.append_snapshot
    appended = []

    def append_then_interrupt(path, snapshot):  # Ctrl-C arrives while the 3rd chunk's snapshots are written
        append(path, snapshot)
        appended.append(snapshot.step)
        if len(appended) == 2 * 3:
            signal.raise_signal(signal.SIGINT)

    monkeypatch.setattr(sweep, "append_snapshot", append_then_interrupt)
    out = tmp_path / "out"
    assert run_cli("sweep", config, "--values", ADHESION, "--out", out, "--no-progress") == 130
    monkeypatch.undo()
    _, interrupted = read_checkpoint_file(out / "sweep.checkpoint.h5")
    assert interrupted["chunks_done"] == 3 and interrupted["snapshot_count"] == 4
    assert run_cli("sweep", config, "--values", "contact.adhesive_over_elastic=0,0.3", "--out", out, "--resume") == 2
    assert "differ from the sweep's" in capsys.readouterr().err
    assert run_cli("sweep", config, "--values", ADHESION, "--out", out, "--resume", "--no-progress") == 0
    assert "resuming from chunk 3" in capsys.readouterr().out
    for label in LABELS:
        assert differing_datasets(out / f"{label}.h5", reference / f"{label}.h5") == []
    assert differing_datasets(out / "sweep.checkpoint.h5", reference / "sweep.checkpoint.h5") == []


def test_a_faulting_member_is_stopped_and_named_while_the_others_go_on(tmp_path, capsys):
    """A member 100 times softer explodes on landing (an overlap above [run] max_overlap_over_min_radius): it is
    stopped at the start of that chunk with its fault file, its snapshots before are kept, the other completes."""
    config = write_config(tmp_path, BOX)
    out = tmp_path / "out"
    assert run_cli("sweep", config, "--values", "contact.elastic_stiffness_N_per_m=500,5", "--out", out, "--no-progress") == 3
    captured = capsys.readouterr()
    soft = "member_001_elastic_stiffness_N_per_m5"
    assert f"{soft} (contact.elastic_stiffness_N_per_m = 5) stopped: explosion" in captured.out
    assert f"jdem sweep: member {soft} stopped: explosion" in captured.err
    fault = json.loads((out / f"{soft}.fault.json").read_text())
    assert fault["member"].startswith(soft) and fault["particle_ids"] and 0 < fault["chunk_start_step"] < 4000
    with open_run(out / f"{soft}.h5") as run:  # every snapshot before the faulty chunk
        assert run.snapshot_count == fault["chunk_start_step"] // 500 + 1
        assert np.all(np.isfinite(run.dataset("particles/velocity")[: run.snapshot_count]))
    with open_run(out / "member_000_elastic_stiffness_N_per_m500.h5") as run:
        assert run.snapshot_count == 9 and run.snapshot(8).contacts.count > 0
    assert not (out / "member_000_elastic_stiffness_N_per_m500.fault.json").exists()
    statuses = [row.split(",")[5] for row in (out / "summary.csv").read_text().splitlines()[1:]]
    assert statuses == ["completed", "faulted"]
    arrays, _ = read_checkpoint_file(out / "sweep.checkpoint.h5")
    assert arrays["state/step"].tolist() == [4000, fault["chunk_start_step"]]  # the faulted member stays frozen


def test_a_member_faulted_before_the_checkpoint_stays_stopped_on_resume(tmp_path, monkeypatch, capsys):
    """Interrupted after the soft member's fault (at step 1000) and resumed: the same files as uninterrupted."""
    config = write_config(tmp_path, BOX)
    values = ("--values", "contact.elastic_stiffness_N_per_m=500,5")
    reference, out = tmp_path / "reference", tmp_path / "out"
    assert run_cli("sweep", config, *values, "--out", reference, "--no-progress") == 3
    append = sweep.append_snapshot
    appended = []

    def append_then_interrupt(path, snapshot):  # 2 + 2 snapshots of chunks 1 and 2, then 1 per chunk
        append(path, snapshot)
        appended.append(snapshot.step)
        if len(appended) == 6:
            signal.raise_signal(signal.SIGINT)

    monkeypatch.setattr(sweep, "append_snapshot", append_then_interrupt)
    assert run_cli("sweep", config, *values, "--out", out, "--no-progress") == 130
    monkeypatch.undo()
    soft = "member_001_elastic_stiffness_N_per_m5"
    assert json.loads((out / f"{soft}.fault.json").read_text())["chunk_start_step"] == 1000
    capsys.readouterr()
    assert run_cli("sweep", config, *values, "--out", out, "--resume", "--no-progress") == 3
    assert f"member {soft} stopped: explosion" in capsys.readouterr().err  # still named as faulted
    for label in ("member_000_elastic_stiffness_N_per_m500", soft):
        assert differing_datasets(out / f"{label}.h5", reference / f"{label}.h5") == []
    assert differing_datasets(out / "sweep.checkpoint.h5", reference / "sweep.checkpoint.h5") == []
    assert (out / "summary.csv").read_text() == (reference / "summary.csv").read_text()


def test_sharded_over_two_cpu_devices_matches_the_unsharded_batch(swept, tmp_path):
    """`--devices 2` in a fresh process (it asks JAX for 2 CPU devices), 3 members padded to 4, the first 5
    chunks (contacts from the 4th)."""
    config, reference = swept
    out = tmp_path / "out"
    command = [sys.executable, "-m", "jdem", "sweep", str(config), "--values", "contact.adhesive_over_elastic=0,0.1,0.2",
               "--out", str(out), "--devices", "2", "--set", "run.duration_s=0.01", "--no-progress"]
    environment = {key: value for key, value in os.environ.items() if key != "XLA_FLAGS"}
    result = subprocess.run(command, capture_output=True, text=True, env=environment, timeout=300)
    assert result.returncode == 0, result.stderr
    assert "sweep of 3 members (padded to 4) split over 2 devices" in result.stdout
    for ours, theirs in (("member_000_kc0", LABELS[0]), ("member_002_kc0.2", LABELS[1])):
        sharded, unsharded = trajectory(out / f"{ours}.h5"), trajectory(reference / f"{theirs}.h5")
        for name in sharded:
            assert len(sharded[name]) == 6
            np.testing.assert_allclose(sharded[name], unsharded[name][:6], rtol=1e-9, atol=1e-12, err_msg=f"{ours} {name}")


@pytest.mark.parametrize(
    "options, message",
    [
        (["--values", "contact.adhesive_over_elasticc=0,1"], "adhesive_over_elastic"),
        (["--values", "contact.adhesive_over_elastic=0,-1"], "invalid contact.adhesive_over_elastic = -1.0: allowed >= 0"),
        (["--values", "contact.adhesive_over_elastic=0,[1"], "contact.adhesive_over_elastic"),
        (["--values", "contact.adhesive_over_elastic"], "--values"),
        (["--values", "run.seed=1,2"], "a key of [contact]"),
        (["--values", "contact.model=\"luding\",\"linear\"", "--set", "contact.adhesive_over_elastic=0"], "contact model"),
        (["--values", "contact.adhesive_over_elastic=0,1", "--devices", "64"], "invalid --devices = 64: allowed 1 to"),
        (["--values", "contact.adhesive_over_elastic=0,1", "--devices", "0"], "--devices"),
        (["--values", "contact.adhesive_over_elastic=0,1", "--locus-from", "0"], "invalid --locus-from = 0.0: allowed a sweep of a ring cell"),
    ],
)
def test_bad_input_exits_2_naming_the_parameter_and_writes_nothing(tmp_path, capsys, options, message):
    config = write_config(tmp_path, BOX)
    assert run_cli("sweep", config, "--out", tmp_path / "out", *options) == 2
    assert message in capsys.readouterr().err
    assert sorted(path.name for path in tmp_path.iterdir()) == ["config.toml"]


def test_an_existing_sweep_is_kept_without_force(swept, capsys):
    config, folder = swept
    before = {path.name: path.stat().st_mtime_ns for path in folder.iterdir()}
    assert run_cli("sweep", config, "--values", ADHESION, "--out", folder) == 2
    error = capsys.readouterr().err
    assert "output exists" in error and "--force" in error
    assert {path.name: path.stat().st_mtime_ns for path in folder.iterdir()} == before


RING = {
    "scenario": "ring_cell",
    "run": {"duration_s": 0.0004, "particle_count": 150, "seed": 3, "time_step_s": 4e-6, "steps_per_chunk": 100},
    "ring": {"inner_radius_m": 0.010, "split_radius_m": 0.020, "outer_radius_m": 0.026, "sector_angle_deg": 60.0,
             "rotation_frequency_per_s": 2.0},
}


def test_ring_cell_members_are_read_by_fields_and_export_and_give_their_loci(tmp_path, capsys):
    """A ring-cell sweep from a given packing (`[filling] file`: here the loose lattice): `jdem fields` and
    `jdem export` read a member's run file as a `jdem run` file; `--locus-from` writes each member's locus
    (here none: nothing has sheared) to loci.csv and loci.png."""
    table = RING | {"filling": {"file": str(tmp_path / "packing.npz")}}
    np.savez(tmp_path / "packing.npz", position_m=make_cell(parse_config(table)).lattice_position_m)
    out = tmp_path / "out"
    values = "contact.friction_coefficient=0.01,0.5"
    config = write_config(tmp_path, table)
    assert run_cli("sweep", config, "--values", values, "--out", out, "--locus-from", "0", "--no-progress") == 0
    assert "member_000_mu0.01: 0 bins on the locus" in capsys.readouterr().out
    loci = (out / "loci.csv").read_text().splitlines()
    assert loci[0].startswith("member,adhesive_over_elastic,friction_coefficient,points,friction,friction_error,cohesion_Pa")
    assert [row.split(",")[:4] for row in loci[1:]] == [["member_000_mu0.01", "0.2", "0.01", "0"], ["member_001_mu0.5", "0.2", "0.5", "0"]]
    assert (out / "loci.png").stat().st_size > 0
    member = out / "member_001_mu0.5.h5"
    assert run_cli("fields", member, "--from", "0", "--out", tmp_path / "fields.h5", "--no-progress") == 0
    assert run_cli("export", member, "--force") == 0
    with h5py.File(member) as handle:
        recorded = tomllib.loads(handle.attrs["config_toml"])
    assert recorded["contact"]["friction_coefficient"] == 0.5 and recorded["filling"]["file"] == str(tmp_path / "packing.npz")
