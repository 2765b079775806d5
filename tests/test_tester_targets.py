"""calibration.tester_targets: a tester's yield loci and bulk densities read as calibration targets, their kinds
from the header, their units, the grouping by pre-shear, the assumed errors, and every bad file refused naming its
file, row and column."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from calibration.targets import Target
from calibration.tester_targets import (
    DensityTarget,
    YieldLocusTarget,
    read_any_target,
    target_kind,
    with_relative_errors,
)
from jdem.errors import ConfigError
from jdem.runs.csv_files import YIELD_LOCUS_CSV_COLUMNS

SHEAR_TEST_ROWS = [  # as `jdem shear-test` writes them: σ_pre, its error, τ_pre, its error, σ_sh, ..., ρ_b, its error
    [1, 300.5, 1, 150, 3, 250, 1, 140, 4, 1500, 2, 1, 5],
    [2, 299.1, 1, 152, 3, 150, 1, 110, 4, 1502, 2, 1, 5],
    [3, 301.0, 1, 149, 3, 50, 1, 70, 5, 1498, 2, 1, 5],
]


def _write(folder: Path, name: str, header: list[str], rows: list[list[object]]) -> Path:
    path = folder / name
    path.write_text("\n".join(",".join(str(cell) for cell in row) for row in [header, *rows]) + "\n")
    return path


def test_a_shear_test_csv_is_a_yield_locus_with_its_density_and_errors(tmp_path: Path) -> None:
    path = _write(tmp_path, "yield.csv", list(YIELD_LOCUS_CSV_COLUMNS), SHEAR_TEST_ROWS)
    target = read_any_target(path, min_points=3)
    assert isinstance(target, YieldLocusTarget) and target.has_errors and len(target.preshears) == 1
    preshear = target.preshears[0]
    assert preshear.normal_Pa == pytest.approx((300.5 + 299.1 + 301.0) / 3)
    assert preshear.shear_Pa == pytest.approx((150 + 152 + 149) / 3)
    assert preshear.shear_error_Pa == pytest.approx(np.sqrt(3 * 3.0**2) / 3)  # √Σe²/n: each row its own pre-shear
    np.testing.assert_array_equal(preshear.yield_normal_Pa, [250, 150, 50])
    np.testing.assert_array_equal(preshear.yield_shear_error_Pa, [4, 4, 5])
    assert preshear.bulk_density_kg_per_m3 == pytest.approx(1500.0) and preshear.rows == (1, 2, 3)
    assert target.count == 1 + 3 + 1 and "yield locus and ρ_b" in target.describe()
    assert preshear.bulk_density_error_kg_per_m3 == pytest.approx(np.sqrt(3 * 2.0**2) / 3)  # the rows scatter by less


def test_repeated_preshears_that_scatter_more_than_their_errors_say_widen_the_errors(tmp_path: Path) -> None:
    rows = [list(row) for row in SHEAR_TEST_ROWS]
    for row, tau_pre, density in zip(rows, (120.0, 200.0, 160.0), (1450.0, 1500.0, 1550.0)):
        row[3], row[9] = tau_pre, density
    preshear = read_any_target(_write(tmp_path, "scattered.csv", list(YIELD_LOCUS_CSV_COLUMNS), rows), min_points=3).preshears[0]
    assert preshear.shear_error_Pa == pytest.approx(40.0 / np.sqrt(3))  # sd 40 Pa of three pre-shears, not their 1.7
    assert preshear.bulk_density_error_kg_per_m3 == pytest.approx(50.0 / np.sqrt(3))
    np.testing.assert_allclose(preshear.yield_shear_error_Pa, 0.25 * np.array([140.0, 110.0, 70.0]))  # 40/160 of τ_sh


def test_a_tester_export_in_kpa_groups_its_rows_by_preshear_and_gets_assumed_errors(tmp_path: Path) -> None:
    header = ["sigma_pre_kPa", "tau_pre_kPa", "sigma_sh_kPa", "tau_sh_kPa"]
    rows = [[2.0, 1.5, 1.5, 1.3], [4.1, 2.8, 1.0, 1.2], [2.05, 1.55, 1.0, 1.0], [3.95, 2.9, 3.0, 2.5], [2.0, 1.5, 0.5, 0.7]]
    target = read_any_target(_write(tmp_path, "export.csv", header, rows), min_points=3)
    assert isinstance(target, YieldLocusTarget) and not target.has_errors
    low, high = target.preshears
    assert low.rows == (1, 3, 5) and high.rows == (2, 4)
    assert low.normal_Pa == pytest.approx(2016.6666667) and high.shear_Pa == pytest.approx(2850.0)
    np.testing.assert_allclose(low.yield_shear_Pa, [1300.0, 1000.0, 700.0])
    assumed = with_relative_errors(target, stress_relative=0.05, density_relative=0.01)
    floor = 0.1 * np.mean([1516.6666667, 1300, 1000, 700])
    np.testing.assert_allclose(assumed.preshears[0].yield_shear_error_Pa, 0.05 * (np.array([1300, 1000, 700]) + floor))
    assert assumed.preshears[0].shear_error_Pa == pytest.approx(0.05 * (1516.6666667 + floor))
    assert "assumed" in assumed.scalings[-1] and assumed.has_errors
    scaled = assumed.scaled_by(0.5, "halved")
    assert scaled.preshears[1].normal_Pa == pytest.approx(0.5 * high.normal_Pa) and scaled.scalings[-1] == "halved"
    assert scaled.preshears[1].yield_shear_error_Pa[0] == pytest.approx(0.5 * assumed.preshears[1].yield_shear_error_Pa[0])


def test_a_density_file_and_a_locus_file_are_told_apart_by_their_headers(tmp_path: Path) -> None:
    density = read_any_target(_write(tmp_path, "rho.csv", ["consolidation_stress_kPa", "bulk_density_g_per_cm3"],
                                     [[4.0, 0.61], [1.0, 0.55], [2.0, 0.58]]), min_points=3)
    assert isinstance(density, DensityTarget) and not density.has_errors
    np.testing.assert_allclose(density.normal_Pa, [1000, 2000, 4000])
    np.testing.assert_allclose(density.bulk_density_kg_per_m3, [550, 580, 610])
    assert with_relative_errors(density, 0.1, 0.02).bulk_density_error_kg_per_m3 == pytest.approx([11.0, 11.6, 12.2])
    locus = read_any_target(_write(tmp_path, "locus.csv", ["pressure_Pa", "shear_stress_Pa"], [[1, 2], [3, 4], [5, 6]]), min_points=3)
    assert isinstance(locus, Target)
    assert target_kind(["shear_normal_Pa", "shear_Pa"]) == "yield_locus"
    assert target_kind(["normal_stress_Pa", "bulk_density_kg_per_m3"]) == "bulk_density"
    assert target_kind(["normal_stress_kPa", "shear_stress_kPa"]) == "termination_locus"


@pytest.mark.parametrize(
    ("header", "rows", "expected"),
    [
        (["sigma_pre_kPa", "tau_pre_kPa", "sigma_sh_kPa"], [[2, 1, 1]], r"row header, column 'shear_Pa': no column for shear \(one of shear_<unit>, tau_sh_<unit>\)"),
        (["sigma_pre_kPa", "tau_pre_kPa", "sigma_sh_kPa", "tau_sh_psi"], [[2, 1, 1, 1]], r"column 'tau_sh_psi': unknown unit 'psi'"),
        (["sigma_pre_kPa", "tau_pre_kPa", "sigma_sh_kPa", "tau_sh_kPa"], [[2, 1, 1, 1], [2, 1, "x", 1]], r"row 2 \(line 3\), column 'sigma_sh_kPa': 'x' is not a number"),
        (["sigma_pre_kPa", "tau_pre_kPa", "sigma_sh_kPa", "tau_sh_kPa"], [[2, 1, 1, 1], [2, 1, 2.5, 1]], r"row 2 \(line 3\), column 'sigma_sh_kPa': the yield point's normal stress is not below"),
        (["sigma_pre_kPa", "tau_pre_kPa", "sigma_sh_kPa", "tau_sh_kPa"], [[2, 1, 1, 1], [-2, 1, 1, 1]], r"row 2 \(line 3\), column 'sigma_pre_kPa': -2 is not positive"),
        (["sigma_pre_kPa", "tau_pre_kPa", "sigma_sh_kPa", "tau_sh_kPa"], [[2, 1, 1, 1], [2, 1, 0.5, 1], [4, 2, 1, 1]], r"row 3 \(line 4\), column 'sigma_pre_kPa': the pre-shear at 4000 Pa has 1 yield point"),
        (["sigma_pre_kPa", "tau_pre_kPa", "sigma_sh_kPa", "tau_sh_kPa", "tau_sh_error_kPa"], [[2, 1, 1, 1, 0], [2, 1, 0.5, 1, 0.1]], r"row 1 \(line 2\), column 'tau_sh_error_kPa': 0 is not positive"),
        (["sigma_pre_kPa", "preshear_normal_Pa", "tau_pre_kPa", "sigma_sh_kPa", "tau_sh_kPa"], [[2, 2000, 1, 1, 1]], r"2 columns for one quantity"),
        (["consolidation_stress_kPa", "bulk_density_kg_per_l"], [[1, 2]], r"column 'bulk_density_kg_per_l': unknown unit 'kg_per_l'"),
        (["bulk_density_kg_per_m3"], [[600]], r"no consolidation stress column"),
    ],
)
def test_a_bad_tester_file_names_its_file_row_and_column(tmp_path: Path, header, rows, expected) -> None:
    path = _write(tmp_path, "bad.csv", header, rows)
    with pytest.raises(ConfigError, match=expected) as raised:
        read_any_target(path, min_points=3)
    assert str(path) in str(raised.value)


def test_an_error_column_with_a_nan_cell_counts_as_not_stated_and_says_so(tmp_path: Path) -> None:
    rows = [list(row) for row in SHEAR_TEST_ROWS]
    rows[1][8] = "nan"  # a shear_error_Pa jdem shear-test could not estimate
    target = read_any_target(_write(tmp_path, "nan.csv", list(YIELD_LOCUS_CSV_COLUMNS), rows), min_points=3)
    preshear = target.preshears[0]
    assert preshear.yield_shear_error_Pa is None and preshear.shear_error_Pa is not None
    assert "shear_error_Pa left out" in target.scalings[0] and not target.has_errors
    assumed = with_relative_errors(target, 0.1, 0.01)
    assert assumed.preshears[0].yield_shear_error_Pa is not None and assumed.preshears[0].shear_error_Pa == preshear.shear_error_Pa
