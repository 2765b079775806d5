"""The shear-band profile: kinematics, slice profiles, the error-function fit, Fenistein–van Hecke, `jdem profile`.

Synthetic data only: the closed forms here (math.erf, the rigid turn of each
particle) are written independently of `jdem.analysis.band_profile`, so a wrong formula
there fails a test.
"""

from __future__ import annotations

import csv
import math

import numpy as np
import pytest
from ring_helpers import (
    BOX_TABLE,
    OMEGA_RAD_PER_S,
    SECTOR_ANGLE_RAD,
    SPLIT_RADIUS_M,
    band_centre_m,
    band_width_m,
    write_ring_run,
)

from jdem.analysis.band_profile import (
    BandFitError,
    fenistein_van_hecke_surface_centre,
    fit_error_function,
    slice_profiles,
    tangential_displacement_rate_m_per_s,
    tangential_velocity_m_per_s,
)
from jdem.cli import main
from jdem.runs.csv_files import PROFILE_CSV_COLUMNS

SNAPSHOT_TIMES_S = np.linspace(0.0, 1.0, 11)


def erf_profile(radius_m: np.ndarray, centre_m: float, width_m: float) -> np.ndarray:
    return np.array([0.5 + 0.5 * math.erf((r - centre_m) / width_m) for r in radius_m])


@pytest.mark.parametrize(("centre_m", "width_m"), [(0.017, 0.002), (0.0125, 0.004), (0.021, 0.0008)])
def test_the_fit_recovers_centre_and_width_from_noisy_profiles(centre_m, width_m):
    rng = np.random.default_rng(7)
    radius = np.linspace(0.0105, 0.0255, 15)
    noise = 0.03
    value = erf_profile(radius, centre_m, width_m) + rng.normal(0.0, noise, radius.size)
    fit = fit_error_function(radius, value, np.full(radius.size, 40))
    assert abs(fit.centre_m - centre_m) < max(3.0 * fit.centre_error_m, 1e-5)
    assert abs(fit.width_m - width_m) < max(3.0 * fit.width_error_m, 1e-5)
    assert 0.0 < fit.centre_error_m < 0.5e-3 and 0.0 < fit.width_error_m < 1e-3
    assert 0.5 * noise < fit.residual_rms < 1.5 * noise
    assert fit.bins_used == 15 and fit.centre_in_data
    assert fit(np.array([centre_m]))[0] == pytest.approx(erf_profile([centre_m], fit.centre_m, fit.width_m)[0])


def test_a_noiseless_profile_is_fitted_exactly_and_empty_bins_are_left_out():
    radius = np.linspace(0.0105, 0.0255, 15)
    value = erf_profile(radius, 0.018, 0.0025)
    counts = np.full(radius.size, 10)
    value[[0, 7]], counts[[0, 7]] = np.nan, 0
    fit = fit_error_function(radius, value, counts)
    assert fit.centre_m == pytest.approx(0.018, abs=1e-9) and fit.width_m == pytest.approx(0.0025, rel=1e-6)
    assert fit.residual_rms < 1e-8 and fit.bins_used == 13


def test_a_width_taken_as_a_standard_deviation_is_not_what_is_fitted():
    # v = ½ + ½ erf((r − R_c)/W); a profile with W' = √2 W (the other common convention) must give W', not W
    radius = np.linspace(0.0105, 0.0255, 30)
    fit = fit_error_function(radius, erf_profile(radius, 0.018, math.sqrt(2.0) * 0.002), np.full(radius.size, 10))
    assert fit.width_m == pytest.approx(math.sqrt(2.0) * 0.002, rel=1e-5)


def test_too_few_bins_or_a_profile_without_band_cannot_be_fitted():
    with pytest.raises(BandFitError, match="2 populated radial bins; at least 3"):
        fit_error_function(np.array([0.01, 0.02, 0.03]), np.array([0.0, np.nan, 1.0]), np.array([5, 0, 5]))
    radius = np.linspace(0.0105, 0.0255, 15)
    for flat in (0.0, 1.0):  # all at rest or all turning: a band beyond the bins would fit, but is not there
        with pytest.raises(BandFitError, match="no band in the range"):
            fit_error_function(radius, np.full(radius.size, flat), np.full(radius.size, 10))


def test_tangential_velocity_and_displacement_rate_of_a_rigid_turn_across_the_seam():
    radius = np.array([0.011, 0.015, 0.024])
    angle = np.array([0.1, SECTOR_ANGLE_RAD - 0.05, 0.01])
    omega = np.array([0.0, 0.4, -0.3])
    interval = 0.2
    before = np.stack([radius * np.cos(angle), radius * np.sin(angle), np.full(3, 0.005)], axis=-1)
    turned = np.mod(angle + omega * interval, SECTOR_ANGLE_RAD)  # the second crosses the seam forwards, the third back
    assert turned[1] < angle[1] and turned[2] > angle[2]
    after = np.stack([radius * np.cos(turned), radius * np.sin(turned), np.full(3, 0.005)], axis=-1)
    velocity = omega[:, None] * np.stack([-before[:, 1], before[:, 0], np.zeros(3)], axis=-1)
    assert np.allclose(tangential_velocity_m_per_s(before, velocity), omega * radius, rtol=1e-12, atol=0.0)
    rate = tangential_displacement_rate_m_per_s(before, after, interval, SECTOR_ANGLE_RAD)
    assert np.allclose(rate, omega * radius, rtol=1e-9, atol=1e-15)


def test_slice_profiles_average_each_particles_normalised_velocity_over_free_particles_in_the_slice():
    # one particle per bin and height, turning at a known ω; a fixed one and one outside the slice are left out
    radius = np.array([0.012, 0.016, 0.024, 0.016, 0.016, 0.020])
    height = np.array([0.005, 0.005, 0.0055, 0.0064, 0.009, 0.005])
    omega = np.array([0.1, 0.3, 0.5, 0.5, 0.6, 0.6]) * OMEGA_RAD_PER_S
    free = np.array([True, True, True, True, True, False])
    angle = np.linspace(0.1, 0.9, radius.size)
    position = np.stack([radius * np.cos(angle), radius * np.sin(angle), height], axis=-1)
    velocity = omega[:, None] * np.stack([-position[:, 1], position[:, 0], np.zeros(radius.size)], axis=-1)
    edges = np.array([0.010, 0.014, 0.018, 0.022, 0.026])
    profiles = slice_profiles(position, velocity, free, edges, np.array([0.005]), 0.003, OMEGA_RAD_PER_S)
    assert profiles.sample_count.tolist() == [[1, 2, 0, 1]]
    assert np.allclose(profiles.normalised_velocity[0, [0, 1, 3]], [0.1, 0.4, 0.5], rtol=1e-12)
    assert np.isnan(profiles.normalised_velocity[0, 2])
    assert np.allclose(profiles.tangential_velocity_m_per_s[0, 1], np.mean(omega[[1, 3]] * 0.016), rtol=1e-12)
    assert profiles.normalised_standard_error[0, 1] == pytest.approx(math.sqrt(2 * 0.1**2 / 1) / math.sqrt(2), rel=1e-9)
    twice = profiles + slice_profiles(position[None], velocity[None], free, edges, np.array([0.005]), 0.003, OMEGA_RAD_PER_S)
    assert twice.sample_count.tolist() == [[2, 4, 0, 2]]
    assert np.allclose(twice.normalised_velocity, profiles.normalised_velocity, equal_nan=True)


def test_fenistein_van_hecke_surface_centre():
    assert fenistein_van_hecke_surface_centre(0.085, 0.0) == 0.085
    assert fenistein_van_hecke_surface_centre(0.085, 0.5 * 0.085) == pytest.approx(0.085 * (1.0 - 0.5**2.5), rel=1e-12)
    assert fenistein_van_hecke_surface_centre(0.085, 0.038) == pytest.approx(0.085 - 0.085 * (0.038 / 0.085) ** 2.5)
    with pytest.raises(ValueError, match="need Rs > 0 and H >= 0"):
        fenistein_van_hecke_surface_centre(0.085, -0.01)


@pytest.fixture(scope="module")
def synthetic_run(tmp_path_factory):
    path = tmp_path_factory.mktemp("ring") / "run.h5"
    write_ring_run(path, SNAPSHOT_TIMES_S)
    return path


def read_fits(path) -> dict[float, dict[str, float]]:
    with path.open() as stream:
        return {float(row["height_m"]): row for row in csv.DictReader(stream)}


def test_profile_recovers_the_band_of_a_synthetic_run_and_writes_csv_and_plot(synthetic_run, tmp_path, capsys):
    out, plot = tmp_path / "profile.csv", tmp_path / "profile.png"
    heights = (0.002, 0.006, 0.010)
    code = main(["profile", str(synthetic_run), "--heights", ",".join(map(str, heights)), "--out", str(out), "--plot", str(plot)])
    printed = capsys.readouterr().out
    assert code == 0, printed
    with out.open() as stream:
        rows = list(csv.DictReader(stream))
    assert len(rows) == 3 * 15 and list(rows[0]) == list(PROFILE_CSV_COLUMNS)
    fits = read_fits(out)
    for height in heights:
        fit = fits[height]
        assert float(fit["fit_centre_m"]) == pytest.approx(band_centre_m(height), abs=0.2e-3)
        assert float(fit["fit_width_m"]) == pytest.approx(band_width_m(height), rel=0.15)
        assert float(fit["fit_residual_rms"]) < 0.03
    assert "6 snapshots from t = 0.5 s to 1 s" in printed  # --from defaults to half the last time
    filling_height_mm = float(printed.split("filling height H = ")[1].split(" mm")[0])
    assert 12.0 < filling_height_mm < 13.5  # the bed's top (12 mm) plus up to a radius
    predicted_mm = 1e3 * SPLIT_RADIUS_M * (1.0 - (filling_height_mm / 1e3 / SPLIT_RADIUS_M) ** 2.5)
    comparison = printed.split("Fenistein-van Hecke (Rs - R_c)/Rs = (H/Rs)^(5/2) for H = ")[1]
    assert float(comparison.split("R_c = ")[1].split(" mm")[0]) == pytest.approx(predicted_mm, abs=0.02)
    assert f"surface: R_c = {1e3 * float(fits[0.010]['fit_centre_m']):.2f}" in printed
    assert plot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_profile_to_ends_the_window(synthetic_run, capsys):
    assert main(["profile", str(synthetic_run), "--from", "0.2", "--to", "0.6"]) == 0
    assert "5 snapshots from t = 0.2 s to 0.6 s" in capsys.readouterr().out


def test_profile_default_heights_span_the_bed(synthetic_run, capsys):
    assert main(["profile", str(synthetic_run), "--from", "0"]) == 0
    table = capsys.readouterr().out.split("rms\n")[1].splitlines()[:5]
    heights_mm = [float(line.split()[0]) for line in table]
    assert heights_mm[0] == pytest.approx(2.2) and len(heights_mm) == 5 and heights_mm[-1] < 12.0


@pytest.mark.parametrize(
    ("options", "message"),
    [
        (["--heights", "0.05"], "invalid --heights = '0.05': allowed heights (m) in (0, H]"),
        (["--heights=-0.001,0.004"], "allowed heights (m) in (0, H]"),
        (["--heights", "two"], "invalid --heights = 'two': allowed comma-separated numbers"),
        (["--from", "7"], "invalid --from = 7.0: allowed a time within the run, 0 to 1 s (11 snapshots)"),
        (["--from", "0.5", "--to", "0.2"], "invalid --to = 0.2: allowed >= --from (0.5 s)"),
        (["--bin-width", "0"], "invalid --bin-width = 0.0: allowed > 0 and < 0.016 m"),
        (["--slice-thickness", "1"], "invalid --slice-thickness = 1.0: allowed > 0 and <"),
        (["--out", "profile.txt"], "allowed a file name ending in .csv"),
    ],
)
def test_profile_bad_options_exit_2_with_one_line(synthetic_run, capsys, options, message):
    assert main(["profile", str(synthetic_run), *options]) == 2
    error = capsys.readouterr().err
    assert error.startswith("jdem profile: error: ") and message in error and error.count("\n") == 1, error


def test_profile_of_a_missing_file_or_a_box_run_exits_2(tmp_path, capsys):
    assert main(["profile", str(tmp_path / "absent.h5")]) == 2
    assert "absent.h5: no such file" in capsys.readouterr().err
    box = tmp_path / "box.h5"
    write_ring_run(box, SNAPSHOT_TIMES_S[:2], free_count=8, table=BOX_TABLE)
    assert main(["profile", str(box)]) == 2
    assert "is a 'box' run, not a ring-cell run" in capsys.readouterr().err

