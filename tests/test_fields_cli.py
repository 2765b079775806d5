"""`jdem fields`: the fields file of a tiny synthetic ring run with known answers, its h5py-only reader, and its errors.

The run: three free spheres (a = 1.1 mm) in the 60° sector, turning rigidly at
Ω; two of them touch along r̂ with δ = 10 µm and a normal force that differs
between the snapshots (9, 1, 3 mN at t = 0, 1, 2 s); a heavy fixed sphere
(part of a wall) is at rest. With one bin over the whole cell every field is a
closed form (written out here, independently of jdem.analysis.coarse_graining).
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest
from contact_runs import contacts, cylindrical_point, write_run
from ring_helpers import BOX_TABLE, INNER_RADIUS_M, OUTER_RADIUS_M, RING_TABLE, SECTOR_ANGLE_RAD

from jdem.cli import EXIT_CONFIG_ERROR, main
from jdem.analysis.coarse_graining import CellBounds, Kernel, ToroidalGrid, coarse_grain, make_frame, stack_frames
from jdem.runs.fields_file import FIELD_UNITS, read_fields
from jdem.runs.run_file import CorruptFileError, open_run
from jdem.simulate.particles import spheres_from_masses
from jdem.simulate.space import PeriodicSector

RADIUS_M = 1.1e-3
OVERLAP_M = 1e-5
OMEGA_RAD_PER_S = 0.3
FORCES_N = (9e-3, 1e-3, 3e-3)  # at t = 0, 1, 2 s; the window --from 0.5 holds the last two
TIMES_S = (0.0, 1.0, 2.0)
TOP_M = 5e-3 + RADIUS_M  # the highest free-particle top
SEPARATION_M = 2.0 * RADIUS_M - OVERLAP_M
FREE_RADII_M = (15e-3, 15e-3 + SEPARATION_M, 22e-3)


def particles() -> tuple[np.ndarray, np.ndarray]:
    """Positions (4, 3) and velocities (4, 3): A and B touching along r̂ at φ = 30°, C apart, D fixed at the wall."""
    free = [cylindrical_point(FREE_RADII_M[0], math.radians(30), 5e-3),
            cylindrical_point(FREE_RADII_M[1], math.radians(30), 5e-3),
            cylindrical_point(FREE_RADII_M[2], math.radians(10), 3e-3)]
    position = np.array(free + [cylindrical_point(INNER_RADIUS_M, math.radians(40), 5e-3)])
    velocity = OMEGA_RAD_PER_S * np.stack([-position[:, 1], position[:, 0], np.zeros(4)], axis=-1)
    velocity[3] = 0.0
    return position, velocity


@pytest.fixture(scope="module")
def ring_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    position, velocity = particles()
    snapshots = [(t, position, velocity, contacts([(0, 1)], [OVERLAP_M], [force])) for t, force in zip(TIMES_S, FORCES_N)]
    path = tmp_path_factory.mktemp("fields") / "run.h5"
    return write_run(path, RING_TABLE, np.full(4, RADIUS_M), np.array([1e-5, 1e-5, 1e-5, 1.0]), np.array([0, 0, 0, 1], bool), snapshots)


@pytest.fixture(scope="module")
def one_bin_fields(ring_run: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, str, str]:
    """fields.h5 of the window t >= 0.5 s in one bin with the bin kernel; and what the command printed."""
    out = tmp_path_factory.mktemp("one_bin") / "fields.h5"
    command = [sys.executable, "-m", "jdem", "fields", str(ring_run), "--from", "0.5", "--kernel", "bin",
               "--radial-bins", "1", "--height-bins", "1", "--out", str(out)]
    result = subprocess.run(command, capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    return out, result.stdout, result.stderr


def test_one_bin_fields_are_the_closed_forms(one_bin_fields: tuple[Path, str, str]) -> None:
    out, printed, progress = one_bin_fields
    stored = read_fields(out)
    fields = stored.arrays
    volume = 0.5 * SECTOR_ANGLE_RAD * (OUTER_RADIUS_M**2 - INNER_RADIUS_M**2) * TOP_M
    mean_force = 0.5 * (FORCES_N[1] + FORCES_N[2])
    radial_stress = mean_force * SEPARATION_M / volume  # −Σ f⊗l over both particles: f_n (2a − δ) r̂r̂
    assert set(fields) == set(FIELD_UNITS)
    assert fields["snapshot_count"] == 2
    assert fields["volume_fraction"][0, 0] == pytest.approx(3 * 4 / 3 * math.pi * RADIUS_M**3 / volume, rel=1e-12)
    assert fields["bulk_density_kg_per_m3"][0, 0] == pytest.approx(3e-5 / volume, rel=1e-12)  # the fixed 1 kg is wall
    assert fields["coordination_number"][0, 0] == pytest.approx(2.0 / 3.0)
    assert fields["mean_overlap_m"][0, 0] == pytest.approx(OVERLAP_M)
    assert fields["mean_normal_force_N"][0, 0] == pytest.approx(mean_force)
    assert fields["angular_velocity_rad_per_s"][0, 0] == pytest.approx(OMEGA_RAD_PER_S, rel=1e-12)
    assert fields["velocity_m_per_s"][0, 0] == pytest.approx([0.0, OMEGA_RAD_PER_S * np.mean(FREE_RADII_M), 0.0], abs=1e-12)
    expected_stress = np.zeros((3, 3))
    expected_stress[0, 0] = radial_stress
    np.testing.assert_allclose(fields["stress_contact_normal_Pa"][0, 0], expected_stress, rtol=1e-10, atol=1e-12 * radial_stress)
    np.testing.assert_allclose(fields["stress_kinetic_Pa"][0, 0], 0.0, atol=1e-12 * radial_stress)  # a rigid rotation
    np.testing.assert_allclose(fields["stress_Pa"][0, 0], expected_stress, rtol=1e-10, atol=1e-12 * radial_stress)
    assert fields["pressure_Pa"][0, 0] == pytest.approx(radial_stress / 3.0, rel=1e-10)
    assert fields["shear_stress_Pa"][0, 0] == pytest.approx(0.0, abs=1e-12 * radial_stress)
    assert fields["deviatoric_stress_Pa"][0, 0] == pytest.approx(radial_stress / 2.0, rel=1e-10)
    assert fields["deviatoric_invariant_Pa"][0, 0] == pytest.approx(radial_stress / math.sqrt(3.0), rel=1e-10)
    assert not fields["strain_rate_valid"][0, 0]  # a single bin has no neighbours
    setup = stored.setup
    assert setup.snapshot_times_s.tolist() == [1.0, 2.0] and setup.averaging_time_s == 1.0
    assert (setup.window_from_s, setup.window_to_s) == (0.5, math.inf)
    assert setup.radial_edges_m.tolist() == [INNER_RADIUS_M, OUTER_RADIUS_M]
    assert setup.height_edges_m == pytest.approx([0.0, TOP_M], rel=1e-12)
    assert setup.volume_m3[0, 0] == pytest.approx(volume, rel=1e-12)
    assert (setup.kernel, setup.kernel_radial_width_m, setup.scenario, setup.run_id) == ("bin", 0.0, "ring_cell", "synthetic")
    assert setup.sector_angle_rad == pytest.approx(SECTOR_ANGLE_RAD)
    assert (setup.wall_inner_radius_m, setup.wall_outer_radius_m, setup.wall_bottom_m) == (INNER_RADIUS_M, OUTER_RADIUS_M, 0.0)
    assert setup.include_tangential is True and "scenario = \"ring_cell\"" in setup.config_toml
    last_step = round(TIMES_S[-1] / 3.6e-6)  # the run's step at the last snapshot averaged (ring_helpers.write_run)
    assert (setup.run_particle_count, setup.run_last_step, setup.run_particle_steps) == (4, last_step, 4 * last_step)
    with h5py.File(out, "r") as handle:
        assert handle["fields/pressure_Pa"].attrs["units"] == "Pa" and handle["fields/velocity_m_per_s"].attrs["units"] == "m/s"
    assert "2 snapshots from t = 1 s to 2 s" in printed and "1 x 1 bins" in printed
    assert "averaging" in progress and "2/2" in progress  # the progress bar


def test_the_reader_needs_no_jax(one_bin_fields: tuple[Path, str, str]) -> None:
    out, _, _ = one_bin_fields
    code = (
        "import json, sys\n"
        "from jdem.runs.fields_file import read_fields\n"
        "stored = read_fields(sys.argv[1])\n"
        "print(json.dumps({'jax': sorted(m for m in sys.modules if m.split('.')[0] in ('jax', 'jaxlib')),\n"
        "                  'pressure': stored.arrays['pressure_Pa'].tolist(), 'kernel': stored.setup.kernel}))\n"
    )
    result = subprocess.run([sys.executable, "-c", code, str(out)], capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stderr
    report = json.loads(result.stdout)
    assert report["jax"] == [] and report["kernel"] == "bin"
    assert report["pressure"] == read_fields(out).arrays["pressure_Pa"].tolist()


def test_default_grid_and_gaussian_kernel_match_the_library(ring_run: Path, tmp_path: Path, capsys) -> None:
    """Defaults: bins of a0 (15 in r over 16 mm, z in whole bins over the top), a Gaussian of w = a0, wall correction."""
    out = tmp_path / "fields.h5"
    assert main(["fields", str(ring_run), "--from", "0.5", "--to", "1.5", "--out", str(out), "--no-progress"]) == 0
    stored = read_fields(out)
    grid = ToroidalGrid(SECTOR_ANGLE_RAD, (INNER_RADIUS_M, OUTER_RADIUS_M), (0.0, 6 * RADIUS_M), 15, 6)
    with open_run(ring_run) as run:
        snapshot = run.snapshot(1)
        run_particles = spheres_from_masses(run.radius_m, run.mass_kg, run.fixed)
    touching = snapshot.contacts
    frames = stack_frames([make_frame(snapshot.position_m, snapshot.velocity_m_per_s, touching.pairs, touching.overlap_m,
                                      touching.normal_force_N, touching.tangential_force_N)])
    space = PeriodicSector(SECTOR_ANGLE_RAD, 0.0, OUTER_RADIUS_M, -RADIUS_M, TOP_M)
    expected = coarse_grain(frames, run_particles, grid, Kernel.gaussian(RADIUS_M), space, CellBounds(INNER_RADIUS_M, OUTER_RADIUS_M, 0.0))
    np.testing.assert_allclose(stored.setup.height_edges_m, grid.height_edges_m, rtol=1e-12)
    np.testing.assert_allclose(stored.setup.radial_edges_m, grid.radial_edges_m, rtol=1e-12)
    assert (stored.setup.kernel, stored.setup.kernel_radial_width_m, stored.setup.kernel_height_width_m) == ("gaussian", RADIUS_M, RADIUS_M)
    assert stored.setup.snapshot_times_s.tolist() == [1.0] and stored.setup.window_to_s == 1.5
    for name, values in stored.arrays.items():
        np.testing.assert_allclose(values, np.asarray(getattr(expected, name)), rtol=1e-9, atol=1e-15, err_msg=name)
    assert "15 x 6 bins" in capsys.readouterr().out


def test_blocks_are_the_fields_of_their_own_windows_and_leave_the_windows_fields_as_they_were(ring_run: Path, tmp_path: Path, capsys) -> None:
    """--blocks 2 over the three snapshots: blocks of 2 and 1 (t = 0, 1 and t = 2), each block's p and |τ| the
    bits of `jdem fields` over that block's window alone, the window's fields the bits of a run without blocks."""
    common = ["--radial-bins", "3", "--height-bins", "2", "--no-progress"]
    plain, blocked = tmp_path / "plain.h5", tmp_path / "blocked.h5"
    assert main(["fields", str(ring_run), "--from", "0", "--out", str(plain), *common]) == 0
    assert read_fields(plain).blocks is None
    assert main(["fields", str(ring_run), "--from", "0", "--blocks", "2", "--out", str(blocked), *common]) == 0
    assert "blocks: 2 consecutive blocks of 2 or 1 snapshots" in capsys.readouterr().out
    stored = read_fields(blocked)
    for name, values in read_fields(plain).arrays.items():
        np.testing.assert_array_equal(stored.arrays[name], values, err_msg=name)
    blocks = stored.blocks
    assert blocks is not None and blocks.count == 2 and blocks.snapshot_count.tolist() == [2, 1]
    for block, (start, end) in enumerate(((0.0, 1.0), (2.0, 2.0))):
        alone = tmp_path / f"block{block}.h5"
        # the same grid: z up to the highest top in the whole window (the same in every snapshot here)
        assert main(["fields", str(ring_run), "--from", str(start), "--to", str(end), "--out", str(alone), *common]) == 0
        fields = read_fields(alone).arrays
        np.testing.assert_array_equal(blocks.pressure_Pa[block], fields["pressure_Pa"])
        np.testing.assert_array_equal(blocks.shear_stress_Pa[block], fields["shear_stress_Pa"])
    assert blocks.pressure_Pa[0].max() > 0.0 and not np.array_equal(blocks.pressure_Pa[0], blocks.pressure_Pa[1])
    with h5py.File(blocked, "r") as handle:
        assert handle["blocks/pressure_Pa"].attrs["units"] == "Pa" and handle["blocks/pressure_Pa"].fletcher32


def test_blocks_that_do_not_fit_the_fields_are_a_corrupt_file(ring_run: Path, tmp_path: Path, capsys) -> None:
    out = tmp_path / "fields.h5"
    assert main(["fields", str(ring_run), "--from", "0", "--blocks", "3", "--bin-size", "8e-3", "--out", str(out), "--no-progress"]) == 0
    with h5py.File(out, "r+") as handle:
        del handle["blocks/shear_stress_Pa"]
        handle.create_dataset("blocks/shear_stress_Pa", data=np.zeros((3, 5, 5)))
    with pytest.raises(CorruptFileError, match=r"inconsistent blocks .*p \(3, 2, 1\), \|tau\| \(3, 5, 5\)"):
        read_fields(out)
    with h5py.File(out, "r+") as handle:
        del handle["blocks/pressure_Pa"]
        handle.create_dataset("blocks/pressure_Pa", data=np.zeros((3, 5, 5)))
    with pytest.raises(CorruptFileError, match=r"blocks of shape \(5, 5\) for fields of \(2, 1\)"):
        read_fields(out)


def test_an_existing_output_is_kept_without_force_and_replaced_with_it(ring_run: Path, tmp_path: Path, capsys) -> None:
    out = tmp_path / "fields.h5"
    out.write_bytes(b"keep me")
    options = ["fields", str(ring_run), "--from", "1.5", "--kernel", "bin", "--bin-size", "8e-3", "--out", str(out), "--no-progress"]
    assert main(options) == EXIT_CONFIG_ERROR
    assert "--out" in capsys.readouterr().err and out.read_bytes() == b"keep me"
    assert main(options + ["--force"]) == 0
    stored = read_fields(out)
    assert stored.arrays["pressure_Pa"].shape == (2, 1)  # 16 mm / 8 mm in r; ceil(6.1 mm / 8 mm) in z
    assert stored.setup.height_edges_m.tolist() == pytest.approx([0.0, 8e-3])
    assert stored.arrays["mean_normal_force_N"][0, 0] == pytest.approx(FORCES_N[2])


def test_a_window_without_contacts_has_no_contact_stress(tmp_path: Path) -> None:
    position, velocity = particles()
    run = write_run(tmp_path / "run.h5", RING_TABLE, np.full(4, RADIUS_M), np.full(4, 1e-5), np.array([0, 0, 0, 1], bool),
                    [(0.0, position, velocity, contacts([], [], []))])
    out = tmp_path / "fields.h5"
    assert main(["fields", str(run), "--from", "0", "--kernel", "bin", "--bin-size", "8e-3", "--out", str(out), "--no-progress"]) == 0
    fields = read_fields(out).arrays
    assert np.all(fields["coordination_number"] == 0.0) and np.all(fields["stress_contact_normal_Pa"] == 0.0)
    assert fields["volume_fraction"].sum() > 0.0


@pytest.mark.parametrize(
    ("options", "message"),
    [
        (["--from", "5"], "no snapshots in the window --from 5 s: the run has 0 to 2 s (3 snapshots)"),
        (["--from", "0.2", "--to", "0.8"], "no snapshots in the window --from 0.2 --to 0.8 s: the run has 0 to 2 s"),
        (["--from", "1", "--to", "0.5"], "invalid --to = 0.5: allowed >= --from (1 s)"),
        (["--from", "nan"], "invalid --from = nan"),
        (["--from", "0", "--bin-size", "1e-3", "--radial-bins", "4", "--height-bins", "4"], "invalid --bin-size"),
        (["--from", "0", "--radial-bins", "4"], "invalid --height-bins = None: allowed a number of bins >= 1 (it goes with --radial-bins)"),
        (["--from", "0", "--radial-bins", "0", "--height-bins", "3"], "invalid --radial-bins = 0"),
        (["--from", "0", "--bin-size", "0.5"], "invalid --bin-size = 0.5: allowed > 0 and <= Ro - Ri = 0.016 m"),
        (["--from", "0", "--bin-size=-1e-3"], "invalid --bin-size = -0.001"),
        (["--from", "0", "--kernel", "bin", "--width", "1e-3"], "invalid --width = 0.001: allowed no width with --kernel bin"),
        (["--from", "0", "--width", "0"], "invalid --width = 0.0"),
        (["--from", "0", "--blocks", "1"], "invalid --blocks = 1: allowed 2 <= B <= 3 (the window's snapshots"),
        (["--from", "0.5", "--blocks", "3"], "invalid --blocks = 3: allowed 2 <= B <= 2 (the window's snapshots"),
    ],
)
def test_bad_options_exit_2_naming_the_option_and_write_nothing(ring_run: Path, tmp_path: Path, capsys, options, message) -> None:
    out = tmp_path / "fields.h5"
    assert main(["fields", str(ring_run), *options, "--out", str(out), "--no-progress"]) == EXIT_CONFIG_ERROR
    error = capsys.readouterr().err
    assert error.startswith("jdem fields: error: ") and message in error and error.count("\n") == 1
    assert list(tmp_path.iterdir()) == []


def test_a_box_run_a_missing_file_and_the_run_file_itself_are_refused(tmp_path: Path, capsys) -> None:
    position = np.array([[0.003, 0.003, 0.003], [0.006, 0.006, 0.003]])
    box = write_run(tmp_path / "box.h5", BOX_TABLE, np.full(2, RADIUS_M), np.full(2, 1e-5), np.zeros(2, bool),
                    [(0.0, position, np.zeros((2, 3)), contacts([], [], []))])
    out = tmp_path / "fields.h5"
    assert main(["fields", str(box), "--from", "0", "--out", str(out)]) == EXIT_CONFIG_ERROR
    assert "is a 'box' run, not a ring-cell run" in capsys.readouterr().err
    assert main(["fields", str(tmp_path / "absent.h5"), "--from", "0", "--out", str(out)]) == EXIT_CONFIG_ERROR
    assert "absent.h5: no such file" in capsys.readouterr().err
    assert main(["fields", str(box), "--from", "0", "--out", str(box), "--force"]) == EXIT_CONFIG_ERROR
    assert "a file other than the run file" in capsys.readouterr().err
    assert main(["fields", str(box), "--from", "0", "--out", str(tmp_path / "fields.csv")]) == EXIT_CONFIG_ERROR
    assert "invalid --out" in (error := capsys.readouterr().err) and "a file name ending in .h5" in error
    assert not out.exists() and sorted(p.name for p in tmp_path.iterdir()) == ["box.h5"]
