"""Calibration targets and units: reading locus CSVs (jdem locus's own included) and the stress mapping.

Fast, no simulation. Every bad target must raise a ConfigError naming the file, the row and the column.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from calibration.targets import Target, read_target
from calibration.units import StressScaling, scaled
from jdem.analysis.locus import LocusPoints
from jdem.errors import ConfigError
from jdem.runs.csv_files import LOCUS_CSV_COLUMNS, write_locus_csv


def write(path: Path, text: str) -> Path:
    path.write_text(text, encoding="utf-8")
    return path


def locus_points(count: int = 5) -> LocusPoints:
    pressure = np.linspace(20.0, 180.0, count)
    return LocusPoints(
        pressure_Pa=pressure,
        shear_stress_Pa=0.3 * pressure + 5.0,
        strain_rate_per_s=np.full(count, 0.5),
        radius_m=np.linspace(0.01, 0.02, count),
        height_m=np.full(count, 0.005),
        volume_fraction=np.full(count, 0.58),
        coordination_number=np.full(count, 4.2),
        min_strain_rate_per_s=0.08,
        candidate_count=count,
    )


def test_the_csv_of_jdem_locus_is_a_target_as_it_stands(tmp_path):
    points = locus_points()
    path = tmp_path / "locus.csv"
    write_locus_csv(path, points, 638 * 276_723)
    lines = path.read_text().splitlines()
    assert lines[0] == ",".join(name for name, _ in LOCUS_CSV_COLUMNS) + ",run_particle_steps"
    assert all(line.endswith(f",{638 * 276_723}") for line in lines[1:])
    target = read_target(path)
    assert target.run_particle_steps == 638 * 276_723
    write_locus_csv(path, points, None)  # a fields file that does not say what its run took
    assert path.read_text().splitlines()[1].endswith(",") and read_target(path).run_particle_steps is None
    np.testing.assert_allclose(target.pressure_Pa, points.pressure_Pa, rtol=1e-8)
    np.testing.assert_allclose(target.shear_stress_Pa, points.shear_stress_Pa, rtol=1e-8)
    assert target.shear_stress_sd_Pa is None
    assert target.source == path and target.pressure_kind == "mean"
    assert (target.pressure_column.name, target.pressure_column.unit) == ("pressure_Pa", "Pa")
    assert (target.shear_column.name, target.shear_column.unit) == ("shear_stress_Pa", "Pa")
    assert target.scalings == () and "5 points" in target.describe()


def test_kilopascal_columns_are_converted_and_their_units_kept(tmp_path):
    path = write(
        tmp_path / "tester.csv",
        "# ring shear tester export\n"
        "normal_stress_kPa,shear_stress_kPa,shear_stress_sd_Pa,operator\n"
        "2.0,1.1,30,ann\n\n1.0,0.6,20,ann\n3.0,1.5,40,bob\n",
    )
    target = read_target(path)
    np.testing.assert_allclose(target.pressure_Pa, [2000.0, 1000.0, 3000.0])
    np.testing.assert_allclose(target.shear_stress_Pa, [1100.0, 600.0, 1500.0])
    np.testing.assert_allclose(target.shear_stress_sd_Pa, [30.0, 20.0, 40.0])
    assert target.pressure_kind == "normal" and target.run_particle_steps is None
    assert (target.pressure_column.unit, target.shear_column.unit, target.sd_column.unit) == ("kPa", "kPa", "Pa")
    assert "normal stress" in target.describe()
    assert read_target(write(tmp_path / "mean.csv", "mean_stress_MPa,shear_stress_Pa\n1e-3,1\n2e-3,2\n3e-3,3\n")).pressure_kind == "mean"


HEADER = "pressure_Pa,shear_stress_Pa,shear_stress_sd_Pa\n"
GOOD_ROWS = ["10,5,1", "20,8,1", "30,11,1"]


def rows_with(index: int, row: str) -> str:
    rows = list(GOOD_ROWS)
    rows[index] = row
    return HEADER + "\n".join(rows) + "\n"


@pytest.mark.parametrize(
    ("text", "row", "column", "words"),
    [
        ("p_Pa,shear_stress_Pa\n1,1\n2,2\n3,3\n", "header", "pressure_Pa", ["no pressure column", "'p_Pa'", "normal_stress_<unit>"]),
        ("pressure_Pa,tau_Pa\n1,1\n2,2\n3,3\n", "header", "shear_stress_Pa", ["no shear stress column", "'tau_Pa'"]),
        ("pressure_psi,shear_stress_Pa\n1,1\n2,2\n3,3\n", "header", "pressure_psi", ["unknown unit 'psi'"]),
        ("pressure_Pa,shear_stress_kpa\n1,1\n2,2\n3,3\n", "header", "shear_stress_kpa", ["unknown unit 'kpa'", "case-sensitive"]),
        ("pressure,shear_stress_Pa\n1,1\n2,2\n3,3\n", "header", "pressure", ["no unit"]),
        ("pressure_Pa,normal_stress_kPa,shear_stress_Pa\n1,1,1\n2,2,2\n3,3,3\n", "header", "normal_stress_kPa", ["2 columns"]),
        (rows_with(1, "20,abc,1"), "2 (line 3)", "shear_stress_Pa", ["'abc' is not a number"]),
        (rows_with(2, "30,,1"), "3 (line 4)", "shear_stress_Pa", ["empty cell"]),
        (rows_with(0, "nan,5,1"), "1 (line 2)", "pressure_Pa", ["not finite"]),
        (rows_with(2, "30,inf,1"), "3 (line 4)", "shear_stress_Pa", ["not finite"]),
        (rows_with(1, "-20,8,1"), "2 (line 3)", "pressure_Pa", ["negative pressure"]),
        (rows_with(2, "30,11,-1"), "3 (line 4)", "shear_stress_sd_Pa", ["not positive"]),
        (rows_with(0, "10,5,0"), "1 (line 2)", "shear_stress_sd_Pa", ["not positive"]),
        (HEADER + "10,5,1\n20,8,1\n", "2 (the last)", "pressure_Pa", ["2 data rows", "3 needed"]),
        (HEADER, "header", "pressure_Pa", ["0 data rows"]),
        ("", "header", "pressure_Pa", ["empty"]),
        ("# note\npressure_Pa,shear_stress_Pa,run_particle_steps\n1,1,\n2,2,1.5e6\n3,3,\n", "2 (line 4)", "run_particle_steps", ["'1.5e6' is not a positive integer"]),
        ("pressure_Pa,shear_stress_Pa,run_particle_steps\n1,1,0\n2,2,0\n3,3,0\n", "1 (line 2)", "run_particle_steps", ["'0' is not a positive integer"]),
        ("pressure_Pa,shear_stress_Pa,run_particle_steps\n1,1,10\n2,2,10\n3,3,11\n", "3 (line 4)", "run_particle_steps", ["11 differs from the 10"]),
    ],
)
def test_a_bad_target_names_the_file_the_row_and_the_column(tmp_path, text, row, column, words):
    path = write(tmp_path / "bad.csv", text)
    with pytest.raises(ConfigError) as caught:
        read_target(path)
    message = str(caught.value)
    assert message.startswith(f"target {path}, row {row}, column {column!r}: "), message
    for word in words:
        assert word in message, (word, message)


def test_min_points_is_the_number_of_parameters_plus_one_or_what_is_asked(tmp_path):
    path = write(tmp_path / "two.csv", HEADER + "10,5,1\n20,8,1\n")
    assert read_target(path, min_points=2).count == 2
    with pytest.raises(ConfigError, match="fewer than the 4 needed"):
        read_target(write(tmp_path / "three.csv", HEADER + "\n".join(GOOD_ROWS)), min_points=4)


def test_a_missing_file_is_a_config_error(tmp_path):
    with pytest.raises(ConfigError, match="no such file"):
        read_target(tmp_path / "absent.csv")


def test_extra_columns_with_longer_names_are_ignored(tmp_path):
    path = write(tmp_path / "extra.csv", "pressure_Pa,shear_stress_Pa,shear_stress_error_Pa,pressure_bin_index\n1,2,3,4\n2,3,4,5\n3,4,5,6\n")
    target = read_target(path)
    np.testing.assert_array_equal(target.shear_stress_Pa, [2.0, 3.0, 4.0])
    assert target.shear_stress_sd_Pa is None


# --- units -------------------------------------------------------------------------------------------------------

A_PHYS, K_PHYS = 20e-6, 2.0e3  # a 20 µm powder, k2 = 2000 N/m
A_MODEL, K_MODEL = 1.1e-3, 500.0  # the paper's grains


def a_target() -> Target:
    return Target(
        pressure_Pa=np.array([1.0e3, 2.0e3, 4.0e3]),
        shear_stress_Pa=np.array([700.0, 1100.0, 1900.0]),
        shear_stress_sd_Pa=np.array([30.0, 40.0, 50.0]),
    )


def test_the_particle_mapping_keeps_stress_times_radius_over_stiffness():
    target = a_target()
    scaling = StressScaling.from_particles(A_PHYS, K_PHYS, A_MODEL, K_MODEL)
    model = scaled(target, scaling)
    # The invariant, computed independently: σ a / k2 in the test equals σ a / k2 in the model.
    for phys, mapped in [(target.pressure_Pa, model.pressure_Pa), (target.shear_stress_Pa, model.shear_stress_Pa),
                         (target.shear_stress_sd_Pa, model.shear_stress_sd_Pa)]:
        np.testing.assert_allclose(mapped * A_MODEL / K_MODEL, phys * A_PHYS / K_PHYS, rtol=1e-14)
    np.testing.assert_allclose(model.shear_stress_Pa / model.pressure_Pa, target.shear_stress_Pa / target.pressure_Pa)
    assert math.isclose(scaling.factor, (A_PHYS / A_MODEL) * (K_MODEL / K_PHYS))
    assert model.scalings == (scaling.description,) and "keeping stress x radius / k2" in scaling.description
    assert dict(scaling.inputs)["radius_phys_m"] == A_PHYS
    assert scaling.description in model.describe()


def test_scaling_back_and_forth_is_the_identity():
    target = a_target()
    forward = StressScaling.from_particles(A_PHYS, K_PHYS, A_MODEL, K_MODEL)
    back = scaled(scaled(target, forward), forward.inverse())
    np.testing.assert_allclose(back.pressure_Pa, target.pressure_Pa, rtol=1e-14)
    np.testing.assert_allclose(back.shear_stress_sd_Pa, target.shear_stress_sd_Pa, rtol=1e-14)
    inverse = StressScaling.from_particles(A_MODEL, K_MODEL, A_PHYS, K_PHYS)  # the other way round
    assert math.isclose(inverse.factor * forward.factor, 1.0, rel_tol=1e-14)
    twice = scaled(scaled(target, StressScaling.from_factor(4.0)), StressScaling.from_factor(0.25))
    np.testing.assert_allclose(twice.shear_stress_Pa, target.shear_stress_Pa, rtol=1e-15)
    assert len(twice.scalings) == 2
    assert scaled(target, StressScaling.identity()) is target


@pytest.mark.parametrize("bad", [0.0, -1.0, math.inf, math.nan, "x"])
@pytest.mark.parametrize("position", range(4))
def test_bad_scaling_inputs_name_the_parameter(bad, position):
    values = [A_PHYS, K_PHYS, A_MODEL, K_MODEL]
    values[position] = bad
    name = ["radius_phys_m", "stiffness_phys_N_per_m", "radius_model_m", "stiffness_model_N_per_m"][position]
    with pytest.raises(ConfigError, match=f"invalid {name}"):
        StressScaling.from_particles(*values)


@pytest.mark.parametrize("bad", [0.0, -2.0, math.inf])
def test_a_bad_factor_is_refused(bad):
    with pytest.raises(ConfigError, match="stress scale factor"):
        StressScaling.from_factor(bad)
