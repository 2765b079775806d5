"""`jdem locus`: selection, CSV, fits, plot and errors on a synthetic fields file with a known locus.

The fields file is written with `jdem.runs.fields_file.write_fields` from hand-made
arrays on a 4 × 5 grid: p from 20 to 400 Pa, |τ| = 0.15 p + 15 (p/200)² exactly
(the paper's μ* and c2 for kc/k2 = 1/10), strain rates from 0.01 to 0.5 1/s, one
bin with a high rate but no valid strain rate and one empty bin (both to be
left out). The run config it records has k1/k2 = 0.2, kc/k2 = 0.1: χ_f = 4/11.
"""

from __future__ import annotations

import csv
import math
from pathlib import Path

import h5py
import numpy as np
import pytest
from contact_runs import ADHESIVE_TABLE

from calibration.targets import read_target

from jdem.cli import EXIT_CONFIG_ERROR, main
from jdem.runs.csv_files import LOCUS_CSV_COLUMNS
from jdem.analysis.coarse_graining import ToroidalFields
from jdem.runs.driver import canonical_config_toml
from jdem.runs.fields_file import AveragingSetup, BlockStresses, write_fields
from jdem.analysis.locus import block_standard_error, fit_cohesive_locus, select_locus_points
from jdem.scenarios import parse_config

RADIAL_EDGES_M = np.linspace(0.010, 0.026, 5)
HEIGHT_EDGES_M = np.linspace(0.0, 0.010, 6)
SHAPE = (4, 5)
FRICTION, COHESION_PA, PRESSURE_SCALE_PA = 0.15, 15.0, 200.0
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def synthetic_fields() -> ToroidalFields:
    pressure = np.linspace(20.0, 400.0, 20).reshape(SHAPE)
    rate = np.linspace(0.01, 0.5, 20).reshape(SHAPE)
    rate[0, 0] = 0.9  # no valid strain rate there
    valid = np.ones(SHAPE, bool)
    valid[0, 0] = False
    occupied = np.ones(SHAPE, bool)
    occupied[3, 4] = False
    grid, tensor = np.zeros(SHAPE), np.zeros(SHAPE + (3, 3))
    arrays = {name: grid for name in ("inside_fraction", "bulk_density_kg_per_m3", "mean_overlap_m", "mean_normal_force_N",
                                       "angular_velocity_rad_per_s", "shear_plane_angle_rad", "deviatoric_stress_Pa",
                                       "deviatoric_invariant_Pa")}
    arrays |= {name: tensor for name in ("stress_contact_normal_Pa", "stress_contact_tangential_Pa", "stress_kinetic_Pa", "stress_Pa")}
    return ToroidalFields(
        radius_m=0.5 * (RADIAL_EDGES_M[1:] + RADIAL_EDGES_M[:-1]),
        height_m=0.5 * (HEIGHT_EDGES_M[1:] + HEIGHT_EDGES_M[:-1]),
        snapshot_count=np.asarray(2.0),
        occupied=occupied,
        volume_fraction=0.6 - 0.01 * np.arange(20.0).reshape(SHAPE),
        coordination_number=4.0 + 0.1 * np.arange(20.0).reshape(SHAPE),
        velocity_m_per_s=np.zeros(SHAPE + (3,)),
        strain_rate_per_s=rate,
        strain_rate_valid=valid,
        pressure_Pa=pressure,
        shear_stress_Pa=FRICTION * pressure + COHESION_PA * (pressure / PRESSURE_SCALE_PA) ** 2,
        **arrays,
    )


def write_synthetic(path: Path, times_s: tuple[float, ...] = (1.0, 3.0), table: dict = ADHESIVE_TABLE,
                    run_particles_and_last_step: tuple[int, int] | None = None, blocks: BlockStresses | None = None) -> Path:
    setup = AveragingSetup(
        run_file="synthetic_run.h5", run_id="synthetic", scenario="ring_cell",
        config_toml=canonical_config_toml(parse_config(table)),
        window_from_s=times_s[0], window_to_s=math.inf, snapshot_times_s=np.asarray(times_s),
        sector_angle_rad=math.radians(60.0), radial_edges_m=RADIAL_EDGES_M, height_edges_m=HEIGHT_EDGES_M,
        kernel="bin", kernel_radial_width_m=0.0, kernel_height_width_m=0.0,
        wall_inner_radius_m=0.010, wall_outer_radius_m=0.026, wall_bottom_m=0.0,
        include_tangential=True, occupied_volume_fraction=0.01,
        **({} if run_particles_and_last_step is None else dict(zip(("run_particle_count", "run_last_step"), run_particles_and_last_step))),
    )
    return write_fields(path, setup, synthetic_fields(), blocks)


@pytest.fixture
def fields_file(tmp_path: Path) -> Path:
    return write_synthetic(tmp_path / "fields.h5")


def expected_rows(min_rate: float) -> np.ndarray:
    """(P, 7) the CSV's columns for the bins with a valid rate ≥ min_rate, in grid order."""
    fields = synthetic_fields()
    chosen = fields.strain_rate_valid & fields.occupied & (fields.strain_rate_per_s >= min_rate)
    radius, height = np.meshgrid(fields.radius_m, fields.height_m, indexing="ij")
    columns = [fields.pressure_Pa, fields.shear_stress_Pa, fields.strain_rate_per_s, radius, height,
               fields.volume_fraction, fields.coordination_number]
    return np.stack([column[chosen] for column in columns], axis=-1)


def read_rows(path: Path, errors: bool = False) -> np.ndarray:
    """(P, 7) the point columns of a locus CSV (its header checked: with the two standard errors if `errors`)."""
    with path.open(newline="") as stream:
        reader = csv.reader(stream)
        assert next(reader) == ["pressure_Pa", "shear_stress_Pa", "strain_rate_per_s", "r_m", "z_m", "volume_fraction", "coordination",
                                *(["shear_stress_sd_Pa", "pressure_sd_Pa"] if errors else []), "run_particle_steps"]
        return np.array([[float(value) for value in row[:7]] for row in reader])


def test_the_locus_csv_fits_and_plot(fields_file: Path, tmp_path: Path, capsys) -> None:
    out, plot = tmp_path / "locus.csv", tmp_path / "locus.png"
    assert main(["locus", str(fields_file), "--out", str(out), "--plot", str(plot), "--paper-curves"]) == 0
    printed = capsys.readouterr().out
    expected = expected_rows(0.08)
    assert [name for name, _ in LOCUS_CSV_COLUMNS] == ["pressure_Pa", "shear_stress_Pa", "strain_rate_per_s", "r_m", "z_m", "volume_fraction", "coordination"]
    np.testing.assert_allclose(read_rows(out), expected, rtol=1e-8)
    assert expected.shape[0] == 16  # rates 0.01 + 0.49 k/19 >= 0.08 from k = 3 on, less the empty bin (k = 19)
    assert "16 of 18 bins qualified (occupied, with a valid strain rate; 20 bins in all) at strain rate >= 0.08 1/s" in printed
    assert "mu* = 0.15 ± " in printed and "c2 = 15 ± " in printed and "p_f = 200 Pa (fixed)" in printed
    high = fit_cohesive_locus(expected[:, 0], expected[:, 1], 4.0 / 11.0, 200.0)
    assert f"chi_f = {4 / 11:.4g} for k1/k2 = 0.2, kc/k2 = 0.1" in printed
    assert f"mu* = {high.friction:.4g} ± {high.friction_error:.2g}, chi_f c_f = {high.cohesion_Pa:.4g}" in printed
    assert f"c_f = {high.cohesion_scale_Pa:.4g} ± " in printed and f"({high.point_count} points)" in printed
    assert high.point_count == int(np.sum(expected[:, 0] >= 200.0)) > 2
    png = plot.read_bytes()
    assert png.startswith(PNG_SIGNATURE) and len(png) > 20_000


def test_the_locus_csv_says_what_its_run_took_where_the_fields_file_records_it(tmp_path: Path) -> None:
    without, with_run = tmp_path / "old.h5", tmp_path / "new.h5"
    write_synthetic(without)  # as a fields file written before the run's cost was recorded
    write_synthetic(with_run, run_particles_and_last_step=(638, 276_723))
    for fields, cell in ((without, ""), (with_run, str(638 * 276_723))):
        out = tmp_path / f"{fields.stem}.csv"
        assert main(["locus", str(fields), "--out", str(out)]) == 0
        with out.open(newline="") as stream:
            rows = list(csv.DictReader(stream))
        assert len(rows) == 16 and {row["run_particle_steps"] for row in rows} == {cell}
        target = read_target(out)
        assert target.run_particle_steps == (int(cell) if cell else None)
        np.testing.assert_allclose(target.pressure_Pa, expected_rows(0.08)[:, 0], rtol=1e-8)


BLOCK_OFFSETS = np.array([-1.5, -0.5, 0.5, 1.5])  # four blocks about the window's value: s_B = sqrt(5/3) x the scale


def synthetic_blocks(shear_scale_Pa: np.ndarray) -> BlockStresses:
    """Four blocks whose p scatter by 1 % and |τ| by `shear_scale_Pa` (Nr, Nz) about the synthetic fields."""
    fields = synthetic_fields()
    return BlockStresses(
        snapshot_count=np.array([3, 3, 2, 2]),
        pressure_Pa=fields.pressure_Pa[None] + 0.01 * fields.pressure_Pa[None] * BLOCK_OFFSETS[:, None, None],
        shear_stress_Pa=fields.shear_stress_Pa[None] + shear_scale_Pa[None] * BLOCK_OFFSETS[:, None, None],
    )


def test_blocks_give_every_point_its_standard_errors_in_the_csv_a_target_reads_and_in_the_plot(tmp_path: Path, capsys) -> None:
    shear_scale = 0.5 + 0.1 * np.arange(20.0).reshape(SHAPE)
    fields_path = write_synthetic(tmp_path / "fields.h5", blocks=synthetic_blocks(shear_scale))
    out, plot = tmp_path / "locus.csv", tmp_path / "locus.png"
    assert main(["locus", str(fields_path), "--out", str(out), "--plot", str(plot)]) == 0
    printed = capsys.readouterr().out
    fields = synthetic_fields()
    chosen = fields.strain_rate_valid & fields.occupied & (fields.strain_rate_per_s >= 0.08)
    standard_error = math.sqrt(5.0 / 3.0) / 2.0  # s_B / sqrt(B) of the offsets, B = 4
    with out.open(newline="") as stream:
        rows = list(csv.DictReader(stream))
    assert list(rows[0]) == [name for name, _ in LOCUS_CSV_COLUMNS] + ["shear_stress_sd_Pa", "pressure_sd_Pa", "run_particle_steps"]
    np.testing.assert_allclose([float(row["shear_stress_sd_Pa"]) for row in rows], standard_error * shear_scale[chosen], rtol=1e-8)
    np.testing.assert_allclose([float(row["pressure_sd_Pa"]) for row in rows], standard_error * 0.01 * fields.pressure_Pa[chosen], rtol=1e-8)
    np.testing.assert_allclose(read_rows(out, errors=True), expected_rows(0.08), rtol=1e-8)  # the points themselves unchanged
    target = read_target(out)
    assert target.sd_column is not None and target.sd_column.name == "shear_stress_sd_Pa"
    np.testing.assert_allclose(target.shear_stress_sd_Pa, standard_error * shear_scale[chosen], rtol=1e-8)
    median = np.median(standard_error * shear_scale[chosen])
    assert f"standard errors by batch means over 4 blocks: median {median:.3g} Pa in |tau|" in printed
    # the offsets are a trend (perfectly correlated blocks): merged in pairs (−1, +1) their error grows to 1 from sqrt(5/3)/2
    assert f"changes the median standard error of |tau| by {(1.0 / standard_error - 1.0) * 100:+.0f} %" in printed
    assert "the blocks are correlated and the errors too small" in printed
    assert printed.count("by batch means over 4 blocks (each block fitted): mu* ± ") == 2  # Eq. 5 and the high-pressure form
    assert plot.read_bytes().startswith(PNG_SIGNATURE)
    blocks = synthetic_blocks(shear_scale)
    with pytest.raises(ValueError, match="both block stresses"):
        select_locus_points(fields, 0.08, None, blocks.pressure_Pa, None)
    with pytest.raises(ValueError, match="at least 2 blocks"):
        block_standard_error(blocks.shear_stress_Pa[:1])


def test_a_zero_standard_error_leaves_the_errors_out_of_the_csv_so_that_it_stays_a_target(tmp_path: Path, capsys) -> None:
    shear_scale = np.ones(SHAPE)
    shear_scale[2, 3] = 0.0  # identical blocks in one bin on the locus
    fields_path = write_synthetic(tmp_path / "fields.h5", blocks=synthetic_blocks(shear_scale))
    out = tmp_path / "locus.csv"
    assert main(["locus", str(fields_path), "--out", str(out)]) == 0
    assert "1 points with a zero standard error" in capsys.readouterr().out
    np.testing.assert_allclose(read_rows(out), expected_rows(0.08), rtol=1e-8)
    assert read_target(out).shear_stress_sd_Pa is None


def test_the_threshold_from_the_shear_strain_and_a_free_pressure_scale(fields_file: Path, tmp_path: Path, capsys) -> None:
    out = tmp_path / "locus.csv"
    # t_av = 3 s − 1 s: a shear of 0.5 needs γ̇ >= 0.25 1/s
    assert main(["locus", str(fields_file), "--min-shear-strain", "0.5", "--free-pressure-scale", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    np.testing.assert_allclose(read_rows(out), expected_rows(0.25), rtol=1e-8)
    assert "at strain rate >= 0.25 1/s (shear t_av * rate >= 0.5)" in printed
    assert "(fitted)" in printed and "p_f fitted" in printed


def test_the_scaled_paper_threshold_follows_the_runs_wall_speed(fields_file: Path, tmp_path: Path, capsys) -> None:
    out = tmp_path / "locus.csv"
    ring = ADHESIVE_TABLE["ring"]
    rate = 0.08 * ring["rotation_frequency_per_s"] * ring["split_radius_m"] / (0.01 * 0.085)
    assert main(["locus", str(fields_file), "--scaled-paper-threshold", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    np.testing.assert_allclose(read_rows(out), expected_rows(rate), rtol=1e-8)
    assert f"at strain rate >= {rate:.4g} 1/s" in printed


def test_a_surface_margin_leaves_out_the_top_bins_and_says_how_many(fields_file: Path, tmp_path: Path, capsys) -> None:
    """ν never halves in the synthetic columns, so the surface is the top bin's centre (9 mm); one bin height
    (the bin kernel's width) below it keeps z <= 7 mm."""
    out = tmp_path / "locus.csv"
    assert main(["locus", str(fields_file), "--surface-margin", "1", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    every = expected_rows(0.08)
    kept = every[every[:, 4] <= 0.007 + 1e-12]
    assert 0 < kept.shape[0] < every.shape[0]
    np.testing.assert_allclose(read_rows(out), kept, rtol=1e-8)
    assert f"{every.shape[0] - kept.shape[0]} more left out within 2 mm of the free surface" in printed


def test_the_papers_regimes_at_a_fixed_friction(fields_file: Path, capsys) -> None:
    assert main(["locus", str(fields_file), "--fixed-friction", "0.15"]) == 0
    printed = capsys.readouterr().out
    rows = expected_rows(0.08)
    low = rows[:, 0] < 200.0
    excess = rows[:, 1] - 0.15 * rows[:, 0]
    high = float(np.mean(excess[~low]))
    assert "the paper's regimes at mu* = 0.15, border p_f = 200 Pa:" in printed
    assert f"c2 = {15:.4g} ± " in printed and f"({int(low.sum())} points, rms" in printed  # the synthetic locus is Eq. 5
    assert f"chi_f c_f = {high:.4g} ± " in printed and f"c_f = {high / (4 / 11):.4g} Pa" in printed
    assert main(["locus", str(fields_file), "--fixed-friction", "0.15", "--free-pressure-scale"]) == 2
    assert "--fixed-friction" in capsys.readouterr().err


def test_the_stiffness_ratios_can_be_overridden(fields_file: Path, capsys) -> None:
    assert main(["locus", str(fields_file), "--k1-over-k2", "0.5", "--kc-over-k2", "0.2"]) == 0
    assert f"chi_f = {1 / 6:.4g} for k1/k2 = 0.5, kc/k2 = 0.2" in capsys.readouterr().out


def test_too_few_points_are_written_but_not_fitted(fields_file: Path, tmp_path: Path, capsys) -> None:
    out = tmp_path / "locus.csv"
    assert main(["locus", str(fields_file), "--min-strain-rate", "0.43", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert read_rows(out).shape == (2, 7)
    assert "no fit: 2 points cannot fit 2 parameters" in printed
    assert printed.count("no fit:") == 2


def test_no_bin_on_the_locus_exits_2_and_writes_nothing(fields_file: Path, tmp_path: Path, capsys) -> None:
    out, plot = tmp_path / "locus.csv", tmp_path / "locus.png"
    assert main(["locus", str(fields_file), "--min-strain-rate", "10", "--out", str(out), "--plot", str(plot)]) == EXIT_CONFIG_ERROR
    error = capsys.readouterr().err
    assert error.startswith("jdem locus: error: no bin on the locus: 0 of 18 bins qualified") and "--min-strain-rate" in error
    assert "the largest strain rate is 0.9 1/s" in error
    assert not out.exists() and not plot.exists()


@pytest.mark.parametrize(
    ("options", "message"),
    [
        (["--pressure-scale", "0"], "invalid --pressure-scale = 0.0: allowed a finite number > 0"),
        (["--pressure-scale", "inf"], "invalid --pressure-scale = inf"),
        (["--min-strain-rate=-1"], "invalid --min-strain-rate = -1.0: allowed a finite number >= 0"),
        (["--min-shear-strain", "0"], "invalid --min-shear-strain = 0.0: allowed a finite number > 0"),
        (["--k1-over-k2", "0"], "invalid --k1-over-k2 = 0.0: allowed 0 < k1/k2 <= 1"),
        (["--k1-over-k2", "1.5"], "invalid --k1-over-k2 = 1.5"),
        (["--kc-over-k2=-0.1"], "invalid --kc-over-k2 = -0.1"),
        (["--high-pressure-min=-5"], "invalid --high-pressure-min = -5.0"),
        (["--surface-margin=-1"], "invalid --surface-margin = -1.0: allowed a finite number >= 0"),
        (["--out", "locus.txt"], "invalid --out = "),
        (["--plot", "locus.csv"], "invalid --plot = "),
    ],
)
def test_bad_options_exit_2_naming_the_option(fields_file: Path, tmp_path: Path, capsys, options, message) -> None:
    options = [str(tmp_path / value) if value.startswith("locus.") else value for value in options]
    assert main(["locus", str(fields_file), *options]) == EXIT_CONFIG_ERROR
    error = capsys.readouterr().err
    assert error.startswith("jdem locus: error: ") and message in error and error.count("\n") == 1
    assert sorted(path.name for path in tmp_path.iterdir()) == ["fields.h5"]


def test_existing_outputs_other_files_and_single_snapshots_are_refused(fields_file: Path, tmp_path: Path, capsys) -> None:
    plot = tmp_path / "locus.png"
    plot.write_bytes(b"keep me")
    assert main(["locus", str(fields_file), "--plot", str(plot)]) == EXIT_CONFIG_ERROR
    assert "invalid --plot" in capsys.readouterr().err and plot.read_bytes() == b"keep me"
    assert main(["locus", str(tmp_path / "absent.h5")]) == EXIT_CONFIG_ERROR
    assert "absent.h5: no such file" in capsys.readouterr().err
    not_fields = tmp_path / "not_fields.h5"
    not_fields.write_bytes(b"\x89HDF\r\n\x1a\n" + b"\0" * 64)
    assert main(["locus", str(not_fields)]) == EXIT_CONFIG_ERROR
    assert "not_fields.h5: not a readable HDF5 file" in capsys.readouterr().err
    single = write_synthetic(tmp_path / "single.h5", times_s=(2.0,))
    assert main(["locus", str(single), "--min-shear-strain", "1"]) == EXIT_CONFIG_ERROR
    assert "a fields file averaged over more than one snapshot" in capsys.readouterr().err


def test_a_run_file_is_not_a_fields_file(tmp_path: Path, capsys) -> None:
    run_like = tmp_path / "run.h5"
    with h5py.File(run_like, "w") as handle:
        handle.attrs.update({"format": "jdem-run", "schema_version": 1})
    assert main(["locus", str(run_like)]) == EXIT_CONFIG_ERROR
    assert "not a jdem-fields file (format attribute is 'jdem-run')" in capsys.readouterr().err
