"""Termination-locus selection and fits on synthetic data with known parameters (spec section 9)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from helpers import PAPER_ADHESION_RATIOS, PAPER_LIMIT_ADHESION
from test_coarse_graining import QUARTER, all_free, at_polar, band_angular_velocity, band_fields, motion_frame, one_snapshot

import jdem.analysis.locus as locus_module
from jdem.analysis.coarse_graining import Kernel, ToroidalGrid
from jdem.analysis.locus import (
    PAPER_MIN_STRAIN_RATE_PER_S,
    PAPER_PRESSURE_SCALE_PA,
    LocusPoints,
    block_fit_standard_errors,
    block_standard_error,
    blocking_check,
    fit_cohesive_locus,
    fit_parabolic_locus,
    limit_adhesion_ratio,
    min_strain_rate_for_shear_per_s,
    scaled_min_strain_rate_per_s,
    fit_at_fixed_friction,
    free_surface_height_m,
    parabolic_locus_Pa,
    select_locus_points,
)

FRICTION = 0.15  # the paper's μ*


def synthetic_points(cohesion_Pa, noise_Pa, seed, count=40, scale_Pa=200.0, saturating=False, high_Pa=500.0):
    """Pressures uniform in [20, high] Pa and |τ| from Eq. 5 (or its saturating form) plus Gaussian noise."""
    rng = np.random.default_rng(seed)
    pressure = rng.uniform(20.0, high_Pa, count)
    shear = np.asarray(parabolic_locus_Pa(pressure, FRICTION, cohesion_Pa, scale_Pa, saturating))
    return pressure, shear + rng.normal(0.0, noise_Pa, count)


def test_limit_adhesion_ratio_for_the_paper_parameters():
    for adhesive, expected in zip(PAPER_ADHESION_RATIOS, PAPER_LIMIT_ADHESION, strict=True):
        assert limit_adhesion_ratio(0.2, adhesive) == pytest.approx(expected, rel=1e-12, abs=1e-15)
    assert limit_adhesion_ratio(1.0, 0.5) == 0.0  # no plasticity, no adhesion on the limit branch
    with pytest.raises(ValueError):
        limit_adhesion_ratio(0.0, 0.1)


def test_shear_length_threshold_of_the_paper():
    assert min_strain_rate_for_shear_per_s(10.0, 0.8) == pytest.approx(PAPER_MIN_STRAIN_RATE_PER_S)
    with pytest.raises(ValueError):
        min_strain_rate_for_shear_per_s(0.0, 1.0)


def test_scaled_threshold_is_the_papers_at_the_papers_wall_speed_and_scales_with_it():
    assert scaled_min_strain_rate_per_s(0.01, 0.085) == pytest.approx(PAPER_MIN_STRAIN_RATE_PER_S, rel=1e-12)
    # the study cell: 10x faster, half the split radius: 5x the wall speed at the split
    assert scaled_min_strain_rate_per_s(0.1, 0.0425) == pytest.approx(0.4, rel=1e-12)
    assert scaled_min_strain_rate_per_s(0.2, 0.02) == pytest.approx(0.08 * 0.2 * 0.02 / (0.01 * 0.085), rel=1e-12)
    with pytest.raises(ValueError):
        scaled_min_strain_rate_per_s(0.0, 0.085)


def test_fixed_friction_fit_recovers_both_regimes_and_its_errors_cover_the_truth():
    """|τ| = 0.15 p + c2 (p/p_f)² below p_f, 0.15 p + c above: exact data give c2 and c; noisy data scatter
    about them by their standard errors (coverage of the 1σ intervals near 68 %)."""
    pressure = np.linspace(5.0, 500.0, 80)
    exact = np.where(pressure < 200.0, 0.15 * pressure + 70.0 * (pressure / 200.0) ** 2, 0.15 * pressure + 85.0)
    fit = fit_at_fixed_friction(pressure, exact, 0.15, 2.0 / 3.0)
    assert fit.cohesion_Pa == pytest.approx(70.0, rel=1e-12) and fit.high_cohesion_Pa == pytest.approx(85.0, rel=1e-12)
    assert fit.cohesion_scale_Pa == pytest.approx(85.0 * 1.5, rel=1e-12)
    assert fit.low_count + fit.high_count == 80 and fit.low_count == int(np.sum(pressure < 200.0))
    assert fit.low_rms_residual_Pa < 1e-9 and fit.high_rms_residual_Pa < 1e-9
    rng = np.random.default_rng(5)
    covered = [0, 0]
    for _ in range(400):
        noisy = fit_at_fixed_friction(pressure, exact + rng.normal(0.0, 5.0, pressure.size), 0.15, 2.0 / 3.0)
        covered[0] += abs(noisy.cohesion_Pa - 70.0) <= noisy.cohesion_error_Pa
        covered[1] += abs(noisy.high_cohesion_Pa - 85.0) <= noisy.high_cohesion_error_Pa
    assert all(0.6 < count / 400 < 0.76 for count in covered), covered
    assert math.isnan(fit_at_fixed_friction(pressure, exact, 0.15, 0.0).cohesion_scale_Pa)
    with pytest.raises(ValueError, match="need two in each"):
        fit_at_fixed_friction(pressure[pressure < 200.0], exact[pressure < 200.0], 0.15, 0.5)


def test_parabolic_fit_of_exact_data_recovers_the_parameters():
    pressure, shear = synthetic_points(15.0, 0.0, seed=0)
    fit = fit_parabolic_locus(pressure, shear)
    assert fit.friction == pytest.approx(FRICTION, rel=1e-10)
    assert fit.cohesion_Pa == pytest.approx(15.0, rel=1e-9)
    assert fit.pressure_scale_Pa == PAPER_PRESSURE_SCALE_PA and fit.pressure_scale_error_Pa == 0.0
    assert fit.rms_residual_Pa < 1e-10 and fit.point_count == 40
    np.testing.assert_allclose(fit.predict_Pa(pressure), shear, rtol=1e-10)


def test_parabolic_fit_uncertainties_cover_the_true_values_as_often_as_one_sigma_should():
    noise, realisations = 3.0, 300
    within = np.zeros((realisations, 2), bool)
    rms = np.zeros(realisations)
    for seed in range(realisations):
        fit = fit_parabolic_locus(*synthetic_points(15.0, noise, seed))
        within[seed] = (
            abs(fit.friction - FRICTION) <= fit.friction_error,
            abs(fit.cohesion_Pa - 15.0) <= fit.cohesion_error_Pa,
        )
        rms[seed] = fit.rms_residual_Pa
    coverage = within.mean(axis=0)
    assert np.all((coverage > 0.60) & (coverage < 0.76)), coverage  # 68 % for a correct covariance
    assert np.mean(rms) == pytest.approx(noise * math.sqrt(38 / 40), rel=0.05)


def test_batch_means_errors_cover_the_mean_of_uncorrelated_blocks_and_the_blocking_check_passes_them(monkeypatch) -> None:
    """White-noise block values (B = 16 of 400 points, σ = 2): the standard error is σ/4 on average and the
    true mean lies within one of it in 68 % of the points (a t-distribution with 15 degrees of freedom: 66.7 %)."""
    values = np.random.default_rng(7).normal(10.0, 2.0, (16, 400))
    error = block_standard_error(values)
    np.testing.assert_allclose(error, values.std(axis=0, ddof=1) / 4.0, rtol=1e-12)
    assert np.mean(error) == pytest.approx(0.5, rel=0.05)
    assert 0.62 < np.mean(np.abs(values.mean(axis=0) - 10.0) <= error) < 0.72
    check = blocking_check(values)
    assert check.block_count == 16 and abs(check.growth) < check.white_noise_limit < 0.1 and not check.correlated
    monkeypatch.setattr(locus_module, "BLOCKING_CHUNK_VALUES", 3 * 16 * 400)  # the reference drawn 3 draws at a time
    assert blocking_check(values) == check
    with pytest.raises(ValueError, match="at least 2 blocks"):
        block_standard_error(values[:1])


def test_the_blocking_check_finds_correlated_blocks_and_needs_four() -> None:
    """AR(1) block values with a correlation of 0.8 from block to block (200 points): the error of 16 such blocks
    understates that of their mean, and merging them in pairs raises it by more than 20 %, far above what white
    noise gives; an odd B drops its last block."""
    rng = np.random.default_rng(3)
    values = np.zeros((17, 200))
    values[0] = rng.normal(size=200)
    for block in range(1, 17):
        values[block] = 0.8 * values[block - 1] + 0.6 * rng.normal(size=200)
    check = blocking_check(values)
    assert check.block_count == 16 and check.growth > 0.2 and check.correlated
    with pytest.raises(ValueError, match="at least 4 blocks"):
        blocking_check(values[:3])
    with pytest.raises(ValueError, match="whose blocks differ"):
        blocking_check(np.ones((4, 3)))


def test_batch_means_errors_of_a_fit_are_the_scatter_of_the_blocks_fits() -> None:
    """Blocks whose |τ| are the window's shifted by c·o_b (o = −1.5, −0.5, 0.5, 1.5): the linear Eq. 5 fit of
    block b is the window's plus o_b c (XᵀX)⁻¹Xᵀ1, so the errors are |c (XᵀX)⁻¹Xᵀ1| s(o)/2 (numpy lstsq here)."""
    pressure, shear = synthetic_points(15.0, 0.0, seed=4, count=30)
    offsets, shift = np.array([-1.5, -0.5, 0.5, 1.5]), 2.0
    points = LocusPoints(
        pressure_Pa=pressure, shear_stress_Pa=shear, strain_rate_per_s=np.ones(30), radius_m=np.zeros(30),
        height_m=np.zeros(30), volume_fraction=np.ones(30), coordination_number=np.ones(30), min_strain_rate_per_s=0.0,
        candidate_count=30, block_pressure_Pa=np.tile(pressure, (4, 1)), block_shear_stress_Pa=shear[None] + shift * offsets[:, None],
    )

    def eq5(p, t):
        fit = fit_parabolic_locus(p, t, PAPER_PRESSURE_SCALE_PA)
        return fit.friction, fit.cohesion_Pa

    design = np.stack([pressure, (pressure / PAPER_PRESSURE_SCALE_PA) ** 2], axis=1)
    response = np.linalg.lstsq(design, np.ones(30), rcond=None)[0]  # the fit's change per Pa of shift
    expected = np.abs(shift * response) * offsets.std(ddof=1) / 2.0
    np.testing.assert_allclose(block_fit_standard_errors(points, eq5), expected, rtol=1e-9)
    with pytest.raises(ValueError, match="no blocks"):
        block_fit_standard_errors(dataclasses.replace(points, block_pressure_Pa=None, block_shear_stress_Pa=None), eq5)


def test_eq5_depends_on_c2_and_pf_only_through_c2_over_pf_squared():
    pressure, shear = synthetic_points(68.0, 2.0, seed=1)
    base = fit_parabolic_locus(pressure, shear, 200.0)
    doubled = fit_parabolic_locus(pressure, shear, 400.0)
    assert doubled.friction == pytest.approx(base.friction, rel=1e-10)
    assert doubled.cohesion_Pa == pytest.approx(4.0 * base.cohesion_Pa, rel=1e-10)
    assert doubled.cohesion_error_Pa == pytest.approx(4.0 * base.cohesion_error_Pa, rel=1e-8)
    assert doubled.rms_residual_Pa == pytest.approx(base.rms_residual_Pa, rel=1e-10)


def test_free_pressure_scale_is_recovered_from_data_that_level_off_where_fixed_pf_cannot_follow():
    noise = 1.0
    pressure, shear = synthetic_points(40.0, noise, seed=2, count=80, scale_Pa=250.0, saturating=True, high_Pa=600.0)
    free = fit_parabolic_locus(pressure, shear, pressure_scale_Pa=None)
    assert free.pressure_scale_fitted and free.covariance.shape == (3, 3)
    for value, error, truth in (
        (free.friction, free.friction_error, FRICTION),
        (free.cohesion_Pa, free.cohesion_error_Pa, 40.0),
        (free.pressure_scale_Pa, free.pressure_scale_error_Pa, 250.0),
    ):
        assert 0.0 < error and abs(value - truth) < 3.0 * error, (value, error, truth)
    assert free.rms_residual_Pa == pytest.approx(noise, rel=0.2)
    fixed = fit_parabolic_locus(pressure, shear, 250.0)
    assert not fixed.pressure_scale_fitted and fixed.rms_residual_Pa > 2.0 * free.rms_residual_Pa
    expected = [FRICTION * 100.0 + 40.0 * 0.4**2, FRICTION * 250.0 + 40.0, FRICTION * 500.0 + 40.0]
    np.testing.assert_allclose(free.predict_Pa(np.array([100.0, 250.0, 500.0])), expected, atol=3.0)


def test_cohesive_fit_recovers_the_cohesion_scale_above_the_minimum_pressure():
    rng = np.random.default_rng(3)
    chi = limit_adhesion_ratio(0.2, 0.1)  # 4/11
    pressure = rng.uniform(20.0, 600.0, 120)
    high = pressure >= 200.0
    shear = np.where(high, FRICTION * pressure + chi * 150.0, 0.5 * pressure) + rng.normal(0.0, 1.0, pressure.size)
    fit = fit_cohesive_locus(pressure, shear, chi)
    assert fit.point_count == int(np.sum(high)) and fit.min_pressure_Pa == 200.0
    assert abs(fit.cohesion_scale_Pa - 150.0) < 3.0 * fit.cohesion_scale_error_Pa
    assert abs(fit.friction - FRICTION) < 3.0 * fit.friction_error
    assert fit.cohesion_Pa == pytest.approx(chi * fit.cohesion_scale_Pa, rel=1e-12)
    assert fit.rms_residual_Pa == pytest.approx(1.0, rel=0.2)
    cohesionless = fit_cohesive_locus(pressure, np.where(high, FRICTION * pressure + 12.0, 0.0), 0.0)
    assert math.isnan(cohesionless.cohesion_scale_Pa) and cohesionless.cohesion_Pa == pytest.approx(12.0, rel=1e-9)


def test_fits_refuse_too_few_points():
    with pytest.raises(ValueError):
        fit_parabolic_locus(np.array([100.0, 200.0]), np.array([15.0, 30.0]))
    with pytest.raises(ValueError):
        fit_cohesive_locus(np.array([100.0, 300.0, 400.0]), np.array([15.0, 30.0, 40.0]), 0.5)


def test_locus_points_are_the_valid_bins_at_or_above_the_strain_rate_threshold():
    fields = band_fields(5)
    rate = np.asarray(fields.strain_rate_per_s)
    valid = np.asarray(fields.strain_rate_valid)
    threshold = 0.5 * np.max(rate)
    points = select_locus_points(fields, threshold)
    expected = valid & (rate >= threshold)
    assert 0 < points.count == int(np.sum(expected)) < points.candidate_count == int(np.sum(valid))
    assert np.all(points.strain_rate_per_s >= threshold) and points.min_strain_rate_per_s == threshold
    radius_index, height_index = np.nonzero(expected)
    np.testing.assert_array_equal(points.radius_m, np.asarray(fields.radius_m)[radius_index])
    np.testing.assert_array_equal(points.height_m, np.asarray(fields.height_m)[height_index])
    np.testing.assert_array_equal(points.volume_fraction, np.asarray(fields.volume_fraction)[expected])


SURFACE_HEIGHT_M = 0.0123  # the bed's top: points on an (r, z) lattice of 0.25 mm fill 0 <= z < 12.3 mm


def surface_bed_fields(kernel: Kernel):
    """A uniform bed with a flat free surface at SURFACE_HEIGHT_M, sheared as the band of test_coarse_graining."""
    spacing = 0.25e-3
    r, z = (grid.ravel() for grid in np.meshgrid(np.arange(0.02 + 0.5 * spacing, 0.06, spacing),
                                                  np.arange(0.5 * spacing, SURFACE_HEIGHT_M, spacing), indexing="ij"))
    position = at_polar(r, np.random.default_rng(5).uniform(0.0, QUARTER, r.size), z)
    omega = np.asarray(band_angular_velocity(r, z))
    velocity = omega[:, None] * np.stack([-position[:, 1], position[:, 0], np.zeros(r.size)], -1)
    grid = ToroidalGrid(QUARTER, (0.02, 0.06), (0.0, 0.02), 20, 20)  # 2 mm by 1 mm bins
    return one_snapshot(motion_frame(position, velocity), all_free(np.full(r.size, 5e-4)), grid, kernel)


@pytest.mark.parametrize("kernel", [Kernel.gaussian(1e-3), Kernel.bin()], ids=["gaussian", "bin"])
def test_the_free_surface_is_where_the_volume_fraction_falls_to_half(kernel):
    surface = free_surface_height_m(surface_bed_fields(kernel))
    # the smoothed step is at half height at the edge; the lattice's edge is its last row + half a spacing
    np.testing.assert_allclose(surface, SURFACE_HEIGHT_M, atol=0.15e-3)


def test_a_surface_margin_leaves_out_the_bins_near_the_free_surface_and_counts_them():
    fields = surface_bed_fields(Kernel.gaussian(1e-3))
    every = select_locus_points(fields, 0.0)
    margin_m = 2e-3
    below = select_locus_points(fields, 0.0, surface_margin_m=margin_m)
    assert every.surface_excluded_count == 0 and below.count + below.surface_excluded_count == every.count
    assert below.surface_excluded_count > 0 and np.all(below.height_m <= SURFACE_HEIGHT_M - margin_m + 0.15e-3)
    kept_near_the_edge = every.height_m[(every.height_m <= SURFACE_HEIGHT_M - margin_m - 0.15e-3)]
    assert below.count >= kept_near_the_edge.size  # every bin clearly below the margin stays


# --------------------------------------------------------------------------- the differentiable (weighted) fit


def _weighted_bins(pressure, shear, weight):
    import jax.numpy as jnp

    from jdem.analysis.locus import LocusBins

    return LocusBins(jnp.asarray(pressure), jnp.asarray(shear), jnp.zeros(len(pressure)), jnp.asarray(weight, float))


def test_weighted_fit_equals_the_numpy_fit_on_the_points_of_weight_one():
    from jdem.analysis.locus import fit_parabolic_locus_weighted

    pressure, shear = synthetic_points(68.0, 3.0, seed=11, count=60)
    weight = (np.arange(60) % 3 != 0).astype(float)  # a third of the bins off the locus
    shear_off = np.where(weight == 1.0, shear, 1e3)  # off-locus values must not matter
    fit = fit_parabolic_locus_weighted(_weighted_bins(pressure, shear_off, weight), 200.0)
    chosen = weight == 1.0
    reference = fit_parabolic_locus(pressure[chosen], shear[chosen], 200.0)
    for got, want in ((fit.friction, reference.friction), (fit.cohesion_Pa, reference.cohesion_Pa),
                      (fit.friction_error, reference.friction_error), (fit.cohesion_error_Pa, reference.cohesion_error_Pa),
                      (fit.rms_residual_Pa, reference.rms_residual_Pa)):
        assert float(got) == pytest.approx(want, rel=1e-9)
    assert float(fit.point_count) == chosen.sum()


def test_weighted_fit_gradient_is_the_least_squares_pseudo_inverse_and_safe_without_points():
    import jax
    import jax.numpy as jnp

    import jdem  # noqa: F401  (float64)
    from jdem.analysis.locus import fit_parabolic_locus_weighted

    pressure, shear = synthetic_points(15.0, 1.0, seed=5, count=12)
    weight = np.ones(12)

    def friction(tau):
        return fit_parabolic_locus_weighted(_weighted_bins(pressure, tau, weight), 200.0).friction

    gradient = np.asarray(jax.grad(friction)(jnp.asarray(shear)))
    design = np.stack([pressure, (pressure / 200.0) ** 2], axis=-1)
    np.testing.assert_allclose(gradient, np.linalg.pinv(design)[0], rtol=1e-9, atol=1e-15)
    # one point: the fit is undefined (NaN) and its gradient is zero, not NaN
    one = np.zeros(12)
    one[3] = 1.0

    def undefined(tau):
        fit = fit_parabolic_locus_weighted(_weighted_bins(pressure, tau, one), 200.0)
        return jnp.nan_to_num(fit.friction) + jnp.nan_to_num(fit.cohesion_error_Pa)

    assert math.isnan(float(fit_parabolic_locus_weighted(_weighted_bins(pressure, shear, one), 200.0).friction))
    assert np.all(np.asarray(jax.grad(undefined)(jnp.asarray(shear))) == 0.0)


def test_locus_bins_select_the_same_bins_as_select_locus_points():
    from jdem.analysis.locus import locus_bins

    fields = band_fields(4)
    threshold = float(np.median(np.asarray(fields.strain_rate_per_s)[np.asarray(fields.strain_rate_valid)]))
    points = select_locus_points(fields, threshold)
    bins = locus_bins(fields, threshold)
    chosen = np.asarray(bins.weight) == 1.0
    assert 0 < chosen.sum() == points.count < chosen.size
    np.testing.assert_array_equal(np.asarray(bins.pressure_Pa)[chosen], points.pressure_Pa)
    np.testing.assert_array_equal(np.asarray(bins.shear_stress_Pa)[chosen], points.shear_stress_Pa)
