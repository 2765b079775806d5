"""Run files and checkpoints: schema, round trips, interrupted appends, corruption, atomic replacement, XDMF."""

from __future__ import annotations

import subprocess
import sys
import textwrap
import xml.etree.ElementTree as ElementTree
from pathlib import Path

import h5py
import jax
import numpy as np
import pytest

from jdem.runs import checkpoint as ckpt
from jdem.simulate.contact_list import ContactListSpec
from jdem.errors import FileWriteError
from jdem.runs.restart import state_template
from jdem.errors import ConfigError
from jdem.runs.run_file import (
    SCHEMA_VERSION,
    Contacts,
    CorruptFileError,
    RunHeader,
    Snapshot,
    append_snapshot,
    create_run_file,
    open_run,
    read_all,
    truncate_run,
    write_xdmf,
)
from jdem.scenarios import build_scenario, parse_config

N = 5


def make_snapshot(index: int, rng: np.random.Generator, dtype=np.float64) -> Snapshot:
    """A snapshot with `index` contacts (so that the ragged layout is exercised, including 0 rows)."""
    pairs = np.stack([np.arange(index), np.arange(index) + 1], axis=-1).astype(np.int32) % N
    return Snapshot(
        time_s=0.5 * index,
        step=10 * index,
        position_m=rng.normal(size=(N, 3)).astype(dtype),
        velocity_m_per_s=rng.normal(size=(N, 3)).astype(dtype),
        angular_velocity_rad_per_s=rng.normal(size=(N, 3)).astype(dtype),
        kinetic_energy_J=float(index),
        contacts=Contacts(
            pairs=pairs,
            normal_force_N=rng.normal(size=index).astype(dtype),
            tangential_force_N=rng.normal(size=(index, 3)).astype(dtype),
            overlap_m=rng.uniform(size=index).astype(dtype),
            max_overlap_m=rng.uniform(size=index).astype(dtype),
            branch=np.full(index, 2, np.int8),
        ),
    )


def header(dtype=np.float64, run_id: str = "run-a") -> RunHeader:
    return RunHeader(
        run_id=run_id,
        scenario="box",
        config_toml='[run]\nduration_s = 1.0\n',
        jdem_version="test",
        time_step_s=1e-6,
        collision_time_s=5e-5,
        radius_m=np.linspace(1e-3, 2e-3, N).astype(dtype),
        mass_kg=np.linspace(1e-6, 2e-6, N).astype(dtype),
        fixed=np.array([False, True, False, False, True]),
    )


def write_run(path: Path, count: int, dtype=np.float64, run_id: str = "run-a") -> list[Snapshot]:
    rng = np.random.default_rng(0)
    snapshots = [make_snapshot(index, rng, dtype) for index in range(count)]
    create_run_file(path, header(dtype, run_id), snapshots[0])
    for snapshot in snapshots[1:]:
        append_snapshot(path, snapshot)
    return snapshots


def assert_snapshots_equal(read: Snapshot, written: Snapshot) -> None:
    assert read.time_s == written.time_s and read.step == written.step
    assert read.kinetic_energy_J == written.kinetic_energy_J
    for name in ("position_m", "velocity_m_per_s", "angular_velocity_rad_per_s"):
        assert np.array_equal(getattr(read, name), getattr(written, name))
        assert getattr(read, name).dtype == getattr(written, name).dtype
    for name in ("pairs", "normal_force_N", "tangential_force_N", "overlap_m", "max_overlap_m", "branch"):
        assert np.array_equal(getattr(read.contacts, name), getattr(written.contacts, name))


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_snapshots_round_trip_with_the_documented_layout(tmp_path, dtype):
    path = tmp_path / "run.h5"
    snapshots = write_run(path, 4, dtype)
    with open_run(path) as run:
        assert run.closed_cleanly and run.snapshot_count == 4 and run.particle_count == N
        assert np.array_equal(run.offsets, [0, 0, 1, 3, 6])
        for index, snapshot in enumerate(snapshots):
            assert_snapshots_equal(run.snapshot(index), snapshot)
        assert np.array_equal(run.fixed, header().fixed) and run.fixed.dtype == bool
        assert run.config_toml == header().config_toml
    with h5py.File(path, "r") as handle:  # the layout docs/output_schema.md promises, readable by plain h5py
        assert handle.attrs["format"] == "jdem-run" and handle.attrs["schema_version"] == SCHEMA_VERSION
        assert handle["particles/position"].shape == (4, N, 3) and handle["particles/position"].dtype == dtype
        assert handle["contacts/pairs"].shape == (6, 2) and handle["contacts/offsets"].shape == (5,)
        assert handle["time"].attrs["units"] == "s" and handle["contacts/normal_force"].attrs["units"] == "N"
        assert handle["particles/position"].fletcher32


def test_a_newer_schema_version_is_refused_with_the_version_needed(tmp_path):
    path = tmp_path / "run.h5"
    write_run(path, 1)
    with h5py.File(path, "r+") as handle:
        handle.attrs["schema_version"] = SCHEMA_VERSION + 1
    with pytest.raises(CorruptFileError, match=f"schema version {SCHEMA_VERSION + 1}.*a newer jdem is needed"):
        with open_run(path):
            pass


@pytest.mark.parametrize("damage", ["truncate", "garbage", "not_a_run"])
def test_damaged_run_files_raise_a_clear_error(tmp_path, damage):
    path = tmp_path / "run.h5"
    write_run(path, 3)
    data = path.read_bytes()
    if damage == "truncate":
        path.write_bytes(data[: len(data) // 2])
        expected = "not a readable HDF5 file"
    elif damage == "garbage":
        path.write_bytes(b"\x00" * 2048)
        expected = "not a readable HDF5 file"
    else:
        with h5py.File(path, "w") as handle:
            handle["x"] = 1
        expected = "not a jdem-run file"
    with pytest.raises(CorruptFileError, match=expected):
        with open_run(path):
            pass


def test_a_corrupted_data_chunk_fails_its_checksum(tmp_path):
    path = tmp_path / "run.h5"
    snapshots = write_run(path, 3)
    with h5py.File(path, "r") as handle:
        offset = handle["particles/position"].id.get_chunk_info(2).byte_offset
    with path.open("r+b") as stream:
        stream.seek(offset + 8)
        stream.write(b"\xff" * 8)
    with open_run(path) as run:
        assert_snapshots_equal(run.snapshot(1), snapshots[1])
        with pytest.raises(CorruptFileError, match="snapshot 2 is unreadable"):
            run.snapshot(2)


def test_missing_file_is_a_config_error(tmp_path):
    with pytest.raises(ConfigError, match="no such file"):
        with open_run(tmp_path / "absent.h5"):
            pass


KILL_DURING_APPEND = textwrap.dedent(
    """
    import os, signal, sys
    import h5py
    sys.path.insert(0, {tests!r})
    from test_io import make_snapshot
    import numpy as np
    from jdem.runs.run_file import append_snapshot

    calls = 0
    original = h5py.Dataset.__setitem__

    def dying_setitem(self, key, value):  # die in the middle of the append, after some datasets were written
        global calls
        calls += 1
        if calls == 4:
            os.kill(os.getpid(), signal.SIGKILL)
        original(self, key, value)

    h5py.Dataset.__setitem__ = dying_setitem
    append_snapshot({path!r}, make_snapshot(5, np.random.default_rng(1)))
    """
)


def test_a_writer_killed_during_an_append_leaves_a_readable_repairable_file(tmp_path):
    path = tmp_path / "run.h5"
    snapshots = write_run(path, 3)
    script = KILL_DURING_APPEND.format(tests=str(Path(__file__).parent), path=str(path))
    result = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120)
    assert result.returncode == -9, result.stderr
    with pytest.raises(OSError, match="already open for write"):  # what plain HDF5 tools see
        h5py.File(path, "r")
    with open_run(path) as run:  # jdem reads through the flag: the committed snapshots are intact
        assert not run.closed_cleanly and run.snapshot_count == 3
        assert_snapshots_equal(run.snapshot(2), snapshots[2])
    truncate_run(path, 2, "run-a")  # what --resume does: rewrite to the checkpoint's snapshots
    with h5py.File(path, "r") as handle:
        assert handle["time"].shape == (2,) and handle["contacts/pairs"].shape == (1, 2)
    with open_run(path) as run:
        assert run.closed_cleanly and run.snapshot_count == 2
        for index in range(2):
            assert_snapshots_equal(run.snapshot(index), snapshots[index])
    append_snapshot(path, snapshots[2])  # and the repaired file takes appends again
    with open_run(path) as run:
        assert_snapshots_equal(run.snapshot(2), snapshots[2])


KILL_AT_THE_APPEND_OPEN = textwrap.dedent(
    """
    import os, signal, sys
    import h5py
    sys.path.insert(0, {tests!r})
    from test_io import make_snapshot
    import numpy as np
    from jdem.runs.run_file import append_snapshot

    def die(*arguments):  # the first thing after the file is open: switching to SWMR, or else the first write
        os.kill(os.getpid(), signal.SIGKILL)

    h5py.File.swmr_mode = h5py.File.swmr_mode.setter(die)
    h5py.Dataset.__setitem__ = die
    append_snapshot({path!r}, make_snapshot(5, np.random.default_rng(1)))
    """
)


def test_a_writer_killed_as_soon_as_it_opened_the_file_for_an_append_leaves_it_readable(tmp_path):
    """The append opens the file in SWMR mode in one call: killed at once, before any write, the file is
    still one that jdem reads (a writer opened without SWMR and switched after leaves an unreadable flag)."""
    path = tmp_path / "run.h5"
    snapshots = write_run(path, 3)
    script = KILL_AT_THE_APPEND_OPEN.format(tests=str(Path(__file__).parent), path=str(path))
    result = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120)
    assert result.returncode == -9, result.stderr
    with open_run(path) as run:
        assert not run.closed_cleanly and run.snapshot_count == 3
        assert_snapshots_equal(run.snapshot(2), snapshots[2])


def test_truncate_and_refuse_another_runs_file(tmp_path):
    path = tmp_path / "run.h5"
    snapshots = write_run(path, 4)
    with pytest.raises(CorruptFileError, match="belongs to run run-a"):
        truncate_run(path, 2, "run-b")
    with pytest.raises(CorruptFileError, match="fewer than the checkpoint's 5"):
        truncate_run(path, 5, "run-a")
    truncate_run(path, 3, "run-a")
    with open_run(path) as run:
        assert run.closed_cleanly and run.snapshot_count == 3 and np.array_equal(run.offsets, [0, 0, 1, 3])
        assert run.dataset("contacts/overlap").shape == (3,)
        assert_snapshots_equal(run.snapshot(2), snapshots[2])
    inode = path.stat().st_ino
    truncate_run(path, 3, "run-a")  # nothing to cut: the file is left as it is
    assert path.stat().st_ino == inode


KILL_DURING_TRUNCATE = textwrap.dedent(
    """
    import os, signal, sys
    import h5py
    import jdem.runs.run_file as run_file

    def die(*arguments):
        os.kill(os.getpid(), signal.SIGKILL)

    h5py.Dataset.resize = die  # the first write of a cut in place
    setattr(run_file, {patched!r}, die)
    run_file.truncate_run(run_file.Path({path!r}), 2, "run-a")
    """
)


@pytest.mark.parametrize("patched", ["_copy_snapshots", "replace_atomically"])  # before the copy, and before its rename
def test_a_resume_killed_while_it_cut_the_run_file_back_leaves_it_whole_and_readable(tmp_path, patched):
    """`--resume` cuts a cleanly closed run file back to the checkpoint's snapshots by a copy renamed into place,
    never in place: killed at any point, the file is the one it was (a kill during an in-place resize through
    h5py.File(r+) left it flagged as open for writing, unreadable)."""
    path = tmp_path / "run.h5"
    snapshots = write_run(path, 4)
    script = KILL_DURING_TRUNCATE.format(patched=patched, path=str(path))
    result = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120)
    assert result.returncode == -9, result.stderr
    with h5py.File(path, "r") as handle:  # what plain HDF5 tools see
        assert handle["time"].shape == (4,)
    with open_run(path) as run:
        assert run.closed_cleanly and run.snapshot_count == 4
        assert_snapshots_equal(run.snapshot(3), snapshots[3])
    truncate_run(path, 2, "run-a")  # and the next resume cuts it back
    with open_run(path) as run:
        assert run.snapshot_count == 2
        assert_snapshots_equal(run.snapshot(1), snapshots[1])


def test_xdmf_references_resolve_to_the_datasets_they_declare(tmp_path):
    path = tmp_path / "run.h5"
    snapshots = write_run(path, 3, np.float32)
    xdmf = write_xdmf(path)
    assert xdmf == tmp_path / "run.xdmf"
    root = ElementTree.parse(xdmf).getroot()
    grids = root.findall("./Domain/Grid/Grid")
    assert [float(grid.find("Time").get("Value")) for grid in grids] == [s.time_s for s in snapshots]
    with h5py.File(path, "r") as handle:
        for index, grid in enumerate(grids):
            assert grid.find("Topology").get("NumberOfElements") == str(N)
            names = {a.get("Name") for a in grid.findall("Attribute")}
            assert names == {"radius", "velocity", "angular_velocity"}
            for item in grid.iter("DataItem"):
                if item.get("Format") != "HDF":
                    continue
                file_name, dataset = item.text.split(":")
                assert file_name == "run.h5"
                shape = tuple(int(d) for d in item.get("Dimensions").split())
                assert handle[dataset].shape == shape
                assert int(item.get("Precision")) == handle[dataset].dtype.itemsize
            for slab in grid.iter("DataItem"):
                if slab.get("ItemType") == "HyperSlab":
                    start, stride, count = np.array(slab.find("DataItem").text.split(), int).reshape(3, 3)
                    assert list(start) == [index, 0, 0] and list(count) == [1, N, 3] and list(stride) == [1, 1, 1]


# --- checkpoints ---------------------------------------------------------------------------------

TINY_BOX = {
    "run": {"duration_s": 0.001, "particle_count": 8, "time_step_s": 4e-6, "steps_per_chunk": 50},
    "box": {"size_m": [0.012, 0.012, 0.012]},
}


def random_tree(template, seed: int):
    """Random values of the template's shapes and dtypes."""
    rng = np.random.default_rng(seed)
    leaves, treedef = jax.tree_util.tree_flatten(template)
    values = []
    for leaf in leaves:
        if leaf.dtype == bool:
            values.append(rng.uniform(size=leaf.shape) < 0.5)
        elif np.issubdtype(leaf.dtype, np.integer):
            values.append(rng.integers(0, 100, size=leaf.shape).astype(leaf.dtype))
        else:
            values.append(rng.normal(size=leaf.shape).astype(leaf.dtype))
    return jax.tree_util.tree_unflatten(treedef, [jax.numpy.asarray(v) for v in values])


@pytest.fixture(scope="module")
def scenario():
    return build_scenario(parse_config(TINY_BOX))


def make_checkpoint(scenario, seed: int) -> ckpt.Checkpoint:
    return ckpt.Checkpoint(
        state=random_tree(state_template(scenario), seed),
        particles=scenario.particles,
        contact_list=ContactListSpec(skin_m=2e-4, max_radius_m=1.5e-3, pair_capacity=17, cell_capacity=9),
        progress=ckpt.RunProgress(chunks_done=3, snapshot_count=2),
        run_id="run-a",
        config_toml="[run]\n",
        seed=7,
    )


def assert_trees_bitwise_equal(first, second) -> None:
    first_leaves = ckpt.leaves_by_name(first)
    second_leaves = ckpt.leaves_by_name(second)
    assert first_leaves.keys() == second_leaves.keys()
    for name, value in first_leaves.items():
        assert value.dtype == second_leaves[name].dtype, name
        assert value.tobytes() == second_leaves[name].tobytes(), name


def test_checkpoint_round_trip_is_bitwise_and_keeps_every_leaf_by_name(tmp_path, scenario):
    path = tmp_path / "run.checkpoint.h5"
    written = make_checkpoint(scenario, 0)
    ckpt.save_checkpoint(path, written)
    loaded = ckpt.load_checkpoint(path, state_template(scenario), scenario.particles)
    assert_trees_bitwise_equal(loaded.state, written.state)
    assert_trees_bitwise_equal(loaded.particles, written.particles)
    assert loaded.contact_list == written.contact_list and loaded.progress == written.progress
    assert (loaded.run_id, loaded.config_toml, loaded.seed) == ("run-a", "[run]\n", 7)
    with h5py.File(path, "r") as handle:
        assert "state/contacts/history/max_overlap_m" in handle and "state/wall_history/0/tangential_spring_m" in handle
        assert len(handle.attrs["sha256"]) == 64
    assert not (tmp_path / "run.checkpoint.h5.tmp").exists()


@pytest.mark.parametrize("damage", ["flip_data", "edit_attribute", "truncate"])
def test_a_damaged_checkpoint_is_detected(tmp_path, scenario, damage):
    path = tmp_path / "run.checkpoint.h5"
    ckpt.save_checkpoint(path, make_checkpoint(scenario, 0))
    if damage == "flip_data":
        with h5py.File(path, "r") as handle:
            offset = handle["state/motion/position_m"].id.get_offset()
        with path.open("r+b") as stream:
            stream.seek(offset)
            stream.write(b"\x01\x02\x03")
        expected = "checksum mismatch"
    elif damage == "edit_attribute":
        with h5py.File(path, "r+") as handle:
            handle.attrs["chunks_done"] = 4
        expected = "checksum mismatch"
    else:
        data = path.read_bytes()
        path.write_bytes(data[: len(data) // 3])
        expected = "not a readable HDF5 file"
    with pytest.raises(CorruptFileError, match=expected):
        ckpt.load_checkpoint(path, state_template(scenario), scenario.particles)


def test_a_failed_checkpoint_write_leaves_the_previous_checkpoint_intact(tmp_path, scenario, monkeypatch):
    path = tmp_path / "run.checkpoint.h5"
    first = make_checkpoint(scenario, 0)
    ckpt.save_checkpoint(path, first)
    original = h5py.Group.create_dataset
    written = []

    def failing_create_dataset(self, name, *args, **kwargs):
        written.append(name)
        if len(written) == 5:
            raise OSError("disk full (simulated)")
        return original(self, name, *args, **kwargs)

    monkeypatch.setattr(h5py.Group, "create_dataset", failing_create_dataset)
    with pytest.raises(FileWriteError, match="disk full"):
        ckpt.save_checkpoint(path, make_checkpoint(scenario, 1))
    monkeypatch.undo()
    assert not path.with_name(path.name + ".tmp").exists()  # the failed write's temporary is removed
    loaded = ckpt.load_checkpoint(path, state_template(scenario), scenario.particles)
    assert_trees_bitwise_equal(loaded.state, first.state)
    ckpt.save_checkpoint(path, make_checkpoint(scenario, 1))  # a leftover temporary file does not block the next write
    loaded = ckpt.load_checkpoint(path, state_template(scenario), scenario.particles)
    assert_trees_bitwise_equal(loaded.state, make_checkpoint(scenario, 1).state)


def test_a_checkpoint_with_other_leaves_or_dtypes_is_refused(tmp_path, scenario):
    path = tmp_path / "run.checkpoint.h5"
    ckpt.save_checkpoint(path, make_checkpoint(scenario, 0))
    template = state_template(scenario)
    with h5py.File(path, "r+") as handle:  # rewrite a leaf with another dtype and fix the checksum
        values = handle["state/step"][()]
        del handle["state/step"]
        handle["state/step"] = np.int32(values)
        arrays = read_all(handle)
        metadata = {key: ckpt._python(value) for key, value in handle.attrs.items() if key != "sha256"}
        handle.attrs["sha256"] = ckpt.digest(arrays, metadata)
    with pytest.raises(ConfigError, match="step has dtype int32, expected int64"):
        ckpt.load_checkpoint(path, template, scenario.particles)
