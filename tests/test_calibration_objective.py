"""The calibration objective: parameter transforms, the per-bin locus misfit, its gradients and its NaN-freedom.

Fast, no simulation: `LocusBins` are built by hand. float64 (importing jdem enables x64).
"""

from __future__ import annotations

import jdem  # noqa: F401  (x64 before jax)

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from calibration.objective import (
    KC_OVER_K2_FLOOR,
    default_scale_Pa,
    from_unconstrained,
    locus_misfit,
    residuals,
    target_curve,
    target_shear_at,
    to_unconstrained,
)
from calibration.targets import Target
from jdem.analysis.locus import LocusBins
from jdem.errors import ConfigError


def bins_of(pressure, shear, weight) -> LocusBins:
    pressure = jnp.asarray(pressure, dtype=jnp.float64)
    return LocusBins(
        pressure_Pa=pressure,
        shear_stress_Pa=jnp.asarray(shear, dtype=jnp.float64),
        strain_rate_per_s=jnp.ones_like(pressure),
        weight=jnp.asarray(weight, dtype=jnp.float64),
    )


def locus_Pa(pressure):
    return 0.3 * np.asarray(pressure) + 10.0 + 5.0 * np.sqrt(np.asarray(pressure))


# An unsorted target with a curved locus; bins inside, outside and off the locus.
TARGET_PRESSURE = np.array([150.0, 20.0, 60.0, 100.0, 200.0])
TARGET = Target(pressure_Pa=TARGET_PRESSURE, shear_stress_Pa=locus_Pa(TARGET_PRESSURE))
BIN_PRESSURE = np.array([10.0, 20.0, 45.0, 60.0, 80.0, 130.0, 170.0, 200.0, 250.0, 90.0])
BIN_WEIGHT = np.array([1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 0.0])


def interpolated(pressure):
    order = np.argsort(TARGET_PRESSURE)
    return np.interp(pressure, TARGET_PRESSURE[order], locus_Pa(TARGET_PRESSURE)[order])


def test_transforms_round_trip_and_have_finite_gradients():
    for kc, mu in [(0.5, 0.3), (1e-3, 0.01), (1.0, 0.5), (0.1, 0.99)]:
        z = to_unconstrained(kc, mu)
        back = from_unconstrained(z)
        np.testing.assert_allclose([float(back[0]), float(back[1])], [kc, mu], rtol=1e-12)
        jacobian = jax.jacobian(lambda zz: jnp.stack(from_unconstrained(zz)))(z)
        assert np.all(np.isfinite(np.asarray(jacobian)))
        np.testing.assert_allclose(np.diag(np.asarray(jacobian)), [kc, mu * (1 - mu)], rtol=1e-12)
    kc0, mu0 = from_unconstrained(to_unconstrained(0.0, 0.0))
    assert float(kc0) == pytest.approx(KC_OVER_K2_FLOOR) and 0.0 < float(mu0) < 1e-5
    batch = to_unconstrained(jnp.array([0.1, 0.2]), jnp.array([0.1, 0.4]))
    assert batch.shape == (2, 2)
    grad = jax.grad(lambda kc: to_unconstrained(kc, 0.2)[0])(0.0)  # at the floor: finite (zero)
    assert np.isfinite(float(grad))


def test_target_shear_is_interpolated_on_the_sorted_target_with_an_inside_mask():
    shear, inside = target_shear_at(TARGET, jnp.asarray(BIN_PRESSURE))
    np.testing.assert_allclose(np.asarray(shear), interpolated(BIN_PRESSURE), rtol=1e-14)
    np.testing.assert_array_equal(np.asarray(inside), [0, 1, 1, 1, 1, 1, 1, 1, 0, 1])
    _, inside_nan = target_shear_at(TARGET, jnp.array([jnp.nan, 50.0]))
    np.testing.assert_array_equal(np.asarray(inside_nan), [0.0, 1.0])


def test_the_misfit_is_zero_on_the_target_and_positive_when_shifted():
    exact = bins_of(BIN_PRESSURE, interpolated(BIN_PRESSURE), BIN_WEIGHT)
    misfit, count = locus_misfit(exact, TARGET, 10.0)
    assert float(misfit) == pytest.approx(0.0, abs=1e-24) and float(count) == 7.0
    shifted = bins_of(BIN_PRESSURE, interpolated(BIN_PRESSURE) + 2.0, BIN_WEIGHT)
    misfit, _ = locus_misfit(shifted, TARGET, 10.0)
    assert float(misfit) == pytest.approx((2.0 / 10.0) ** 2, rel=1e-12)
    # |τ|: a negative shear stress in the bins or the target counts by its magnitude.
    signed = bins_of(BIN_PRESSURE, -interpolated(BIN_PRESSURE), BIN_WEIGHT)
    assert float(locus_misfit(signed, TARGET, 10.0)[0]) == pytest.approx(0.0, abs=1e-24)
    # Bins outside the range or off the locus do not count, whatever their values.
    wild = np.asarray(interpolated(BIN_PRESSURE) + 2.0)
    wild[[0, 8, 9]] = [1e9, np.nan, np.inf]
    assert float(locus_misfit(bins_of(BIN_PRESSURE, wild, BIN_WEIGHT), TARGET, 10.0)[0]) == pytest.approx(0.04, rel=1e-12)


def test_the_target_sd_replaces_the_scale_and_residuals_sum_to_the_misfit():
    sd = np.array([1.0, 2.0, 2.0, 4.0, 4.0])
    target = Target(pressure_Pa=TARGET_PRESSURE, shear_stress_Pa=locus_Pa(TARGET_PRESSURE), shear_stress_sd_Pa=sd)
    order = np.argsort(TARGET_PRESSURE)
    sigma = np.interp(BIN_PRESSURE, TARGET_PRESSURE[order], sd[order])
    bins = bins_of(BIN_PRESSURE, interpolated(BIN_PRESSURE) + 3.0, BIN_WEIGHT)
    vector = np.asarray(residuals(bins, target, scale_Pa=1e6))  # the scale is ignored
    used = np.array([0, 1, 1, 1, 1, 1, 1, 1, 0, 0], dtype=bool)
    np.testing.assert_allclose(vector[used], 3.0 / sigma[used], rtol=1e-12)
    assert np.all(vector[~used] == 0.0)
    misfit, count = locus_misfit(bins, target)
    assert float(misfit) == pytest.approx(np.sum(vector**2) / float(count), rel=1e-12)
    with pytest.raises(ConfigError, match="scale_Pa"):
        locus_misfit(bins, TARGET)
    with pytest.raises(ConfigError, match="scale_Pa"):
        locus_misfit(bins, TARGET, -1.0)
    assert default_scale_Pa(TARGET) == pytest.approx(np.mean(locus_Pa(TARGET_PRESSURE)))


def test_the_gradient_matches_finite_differences():
    rng = np.random.default_rng(0)
    pressure = BIN_PRESSURE + rng.uniform(-2.0, 2.0, BIN_PRESSURE.size)
    pressure[[0, 8]] = [10.0, 250.0]
    shear = interpolated(pressure) * (1.0 + 0.1 * rng.standard_normal(pressure.size))

    @jax.jit
    def objective(shear_values, pressure_values):
        return locus_misfit(bins_of(pressure_values, shear_values, BIN_WEIGHT), TARGET, 7.0)[0]

    grad_shear, grad_pressure = jax.grad(objective, argnums=(0, 1))(jnp.asarray(shear), jnp.asarray(pressure))
    step = 1e-6
    for values, gradient, which in [(shear, grad_shear, 0), (pressure, grad_pressure, 1)]:
        numeric = np.empty(values.size)
        for index in range(values.size):
            up, down = values.copy(), values.copy()
            up[index] += step
            down[index] -= step
            args_up = (up, pressure) if which == 0 else (shear, up)
            args_down = (down, pressure) if which == 0 else (shear, down)
            numeric[index] = (float(objective(*args_up)) - float(objective(*args_down))) / (2 * step)
        np.testing.assert_allclose(np.asarray(gradient), numeric, rtol=1e-6, atol=1e-10)
    assert np.all(np.asarray(grad_shear)[[0, 8, 9]] == 0.0)  # outside the range, off the locus
    assert np.any(np.asarray(grad_pressure) != 0.0)  # the target's slope enters through p


def test_no_usable_bin_gives_zero_misfit_and_zero_not_nan_gradient():
    pressure = jnp.array([1.0, 5.0, 300.0, jnp.nan, 50.0])
    shear = jnp.array([1.0, 2.0, 3.0, jnp.nan, jnp.nan])
    weight = jnp.array([1.0, 1.0, 1.0, 1.0, 0.0])  # outside the range, NaN, or off the locus

    def objective(shear_values, pressure_values):
        return locus_misfit(bins_of(pressure_values, shear_values, weight), TARGET, 5.0)

    (misfit, count) = objective(shear, pressure)
    assert float(misfit) == 0.0 and float(count) == 0.0
    grads = jax.grad(lambda s, p: objective(s, p)[0], argnums=(0, 1))(shear, pressure)
    for gradient in grads:
        assert np.all(np.asarray(gradient) == 0.0), gradient
    jacobian = jax.jacobian(lambda s: residuals(bins_of(pressure, s, weight), TARGET, 5.0))(shear)
    assert np.all(np.asarray(jacobian) == 0.0)


def test_the_misfit_jits_and_vmaps_over_a_batch_of_windows():
    shear = np.stack([interpolated(BIN_PRESSURE), interpolated(BIN_PRESSURE) + 1.0])
    batched = jax.jit(jax.vmap(lambda s: locus_misfit(bins_of(BIN_PRESSURE, s, BIN_WEIGHT), TARGET, 10.0)[0]))
    np.testing.assert_allclose(np.asarray(batched(jnp.asarray(shear))), [0.0, 0.01], atol=1e-20, rtol=1e-12)


def test_one_compiled_objective_serves_every_target_of_as_many_points():
    """The target as an argument (`TargetCurve`): one trace serves two targets of 5 points (a target with standard
    deviations is another structure), and each target's misfit and residuals are those of the target as a constant."""
    traces = []

    def misfit_and_residuals(bins, curve):
        traces.append(curve.sd_Pa is None)
        return locus_misfit(bins, curve, 10.0), residuals(bins, curve, 10.0)

    compiled = jax.jit(misfit_and_residuals)
    bins = bins_of(BIN_PRESSURE, locus_Pa(BIN_PRESSURE) + 3.0, BIN_WEIGHT)
    other = Target(pressure_Pa=TARGET_PRESSURE[::-1] * 1.2, shear_stress_Pa=0.5 * locus_Pa(TARGET_PRESSURE[::-1]))
    with_sd = Target(TARGET_PRESSURE, locus_Pa(TARGET_PRESSURE), shear_stress_sd_Pa=np.full(5, 4.0))
    for target in (TARGET, other, with_sd):
        curve = target_curve(target)
        assert np.all(np.diff(np.asarray(curve.pressure_Pa)) >= 0.0)
        (misfit, count), vector = compiled(bins, curve)
        expected_misfit, expected_count = locus_misfit(bins, target, 10.0)
        # to round-off: the compiled program fuses the sums differently from the eager calls
        assert float(misfit) == pytest.approx(float(expected_misfit), rel=1e-13) and float(count) == float(expected_count)
        np.testing.assert_allclose(np.asarray(vector), np.asarray(residuals(bins, target, 10.0)), rtol=1e-13, atol=1e-15)
    assert traces == [True, False]  # `other` reused the first trace; the sd is another structure
    assert float(compiled(bins, target_curve(other))[0][0]) != float(compiled(bins, target_curve(TARGET))[0][0])
