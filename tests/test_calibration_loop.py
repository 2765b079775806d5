"""The calibration loop (calibration.optimizer, calibration.session, `jdem calibrate`).

Unit tests of the Gauss–Newton step, the estimate and its errors, the settings and the target
binning run in milliseconds. On the small adhesive ring cell of `small_ring` (sheared 600 steps by
`jdem run`): the forward-mode Jacobian of the per-bin residuals against central finite differences
(float64), and `jdem calibrate` end to end: its outputs, a resume that continues bit for bit, and
its errors (exit code 2, nothing overwritten).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import shutil
from pathlib import Path

import h5py
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

import jdem  # noqa: F401  (float64)
from jdem.cli import main
from jdem.config import load_toml
from jdem.scenarios import parse_config
from jdem.errors import ConfigError
from jdem.analysis.locus import locus_bins
from jdem.forward import ring_window_spec
from jdem.runs.restart import load_restart
from jdem.runs.run_file import differing_datasets
from jdem.pytree import with_floats_as
from jdem.simulate.engine import initialize, with_float_type

from calibration.identifiability import POOR_FIT_LOSS
from calibration.objective import residuals, target_curve, with_relative_uncertainty
from calibration.loop import IterationRecord, TargetEntry, is_quiet, to_z
from calibration.loop import estimate as estimate_of
from calibration.optimizer import (
    Measured,
    PooledLocus,
    Problem,
    Windows,
    gauss_newton,
    group_misfit,
    grouped,
    make_optimizer,
    residual_variance,
)
from calibration.regression import ResponseHistory, regressed_jacobian
from calibration.report import ForwardRun, cost
from calibration.session import forward_run
from calibration.settings import FORWARD_PRECISIONS, CalibrationSettings
from calibration.targets import Target, binned, read_target

from small_ring import sheared_small_ring

START_STEPS = 600
WINDOW_STEPS = 500  # notebooks/03_calibration.ipynb's: it finds these tests' compiled windows (tests/small_ring.py)


# --------------------------------------------------------------------------- the step and the estimate


def _linear_problem(seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    generator = np.random.default_rng(seed)
    return generator.normal(size=(30, 2)), generator.normal(size=30)


def test_an_undamped_gauss_newton_step_solves_a_linear_least_squares_problem_in_one_step() -> None:
    jacobian, data = _linear_problem()
    z = jnp.array([0.3, -0.2])
    residual = jacobian @ np.asarray(z) - data
    step, _ = gauss_newton(0.0).update(jnp.asarray(jacobian.T @ residual), None, z, curvature=jnp.asarray(jacobian.T @ jacobian))
    solution = np.linalg.lstsq(jacobian, data, rcond=None)[0]
    np.testing.assert_allclose(np.asarray(z + step), solution, rtol=1e-9)


def test_the_optax_chain_damps_then_clips_the_step() -> None:
    jacobian, data = _linear_problem(1)
    z = jnp.zeros(2)
    curvature = jacobian.T @ jacobian
    gradient = jacobian.T @ (jacobian @ np.asarray(z) - data)
    damped = -np.linalg.solve(curvature + 0.5 * np.diag(np.diag(curvature)), gradient)
    settings = CalibrationSettings(damping=0.5, max_step=10.0)
    optimizer = make_optimizer(settings)
    updates, _ = optimizer.update(jnp.asarray(gradient), optimizer.init(z), z, curvature=jnp.asarray(curvature))
    np.testing.assert_allclose(np.asarray(updates), damped, rtol=1e-9)
    tight = make_optimizer(CalibrationSettings(damping=0.5, max_step=0.01))
    clipped, _ = tight.update(jnp.asarray(gradient), tight.init(z), z, curvature=jnp.asarray(curvature))
    assert float(optax.tree.norm(clipped)) == pytest.approx(0.01, rel=1e-9)
    np.testing.assert_allclose(np.asarray(clipped) / 0.01, damped / np.linalg.norm(damped), rtol=1e-9)


def _record(iteration: int, kc: float, mu: float, curvature: np.ndarray, quiet: bool = True) -> IterationRecord:
    return IterationRecord(
        iteration=iteration, kc_over_k2=kc, mu=mu, loss=1.0, chi_squared=90.0, bins=100.0,
        curvature_z=tuple(curvature.ravel()), estimate_kc_over_k2=kc, estimate_mu=mu, step_z=(0.0, 0.0),
        standard_error_z=(0.1, 0.1), quiet=quiet, friction=0.2, cohesion_Pa=10.0, time_s=0.0, particle_steps=1,
        forward_equivalent_steps=1.0, wall_s=1.0, target_curvatures_z=tuple(curvature.ravel()), target_variances=(1.0,),
        target_chi_squared=(90.0,), target_points=(100.0,),
    )


def estimate(settings: CalibrationSettings, history: tuple[IterationRecord, ...], has_sd: bool):
    """The estimate of a calibration against one termination locus."""
    return estimate_of(settings, (TargetEntry("termination_locus", "locus", 10),), 0, history, has_sd)


def test_the_estimate_is_the_mean_of_the_last_estimates_with_the_larger_error_mapped_to_the_parameters() -> None:
    settings = CalibrationSettings(patience=3)
    curvature = np.array([[400.0, 120.0], [120.0, 100.0]])
    values = [(0.5, 0.3), (0.4, 0.2), (0.2, 0.25), (0.25, 0.22), (0.22, 0.28)]  # the first two are not averaged
    history = tuple(_record(i + 1, kc, mu, curvature) for i, (kc, mu) in enumerate(values))
    result = estimate(settings, history, has_sd=False)
    z = np.array([to_z(kc, mu) for kc, mu in values[2:]])
    mean = z.mean(axis=0)
    kc, mu = math.exp(mean[0]), 1.0 / (1.0 + math.exp(-mean[1]))
    assert result.parameters["kc"].value == pytest.approx(kc, rel=1e-12)
    assert result.parameters["mu"].value == pytest.approx(mu, rel=1e-12)
    pooled = 3.0 * curvature
    variance = 3.0 * 90.0 / (300.0 - 2.0)
    covariance = variance * np.linalg.inv(pooled)
    spread = z.std(axis=0, ddof=1) / math.sqrt(3.0)
    derivative = np.array([kc, mu * (1.0 - mu)])
    for i, name in enumerate(("kc", "mu")):
        parameter = result.parameters[name]
        assert parameter.gauss_newton_error == pytest.approx(derivative[i] * math.sqrt(covariance[i, i]), rel=1e-9)
        assert parameter.spread_error == pytest.approx(derivative[i] * spread[i], rel=1e-9)
        assert parameter.standard_error == max(parameter.gauss_newton_error, parameter.spread_error)
    assert result.correlation == pytest.approx(covariance[0, 1] / math.sqrt(covariance[0, 0] * covariance[1, 1]), rel=1e-9)
    assert result.converged and result.iterations_averaged == 3
    restless = history[:-1] + (_record(5, 0.22, 0.28, curvature, quiet=False),)
    assert not estimate(settings, restless, has_sd=False).converged


def test_the_cost_counts_the_windows_and_the_preshear_in_runs_of_the_targets_run_or_else_the_configs() -> None:
    history = tuple(
        dataclasses.replace(_record(i + 1, 0.2, 0.2, np.eye(2)), particle_steps=12 * 100 * 638, forward_equivalent_steps=steps)
        for i, steps in enumerate((1_500.0, 1_700.0))
    )
    unit = ForwardRun(638 * 276_723, "target")
    document = cost(history, particle_count=638, start_particle_steps=638 * 166_034, unit=unit)
    assert document["particle_steps"] == 2 * 12 * 100 * 638
    assert document["forward_equivalent_particle_steps"] == 3_200.0 * 638
    assert document["window_run_equivalents"] == pytest.approx(3_200.0 / 276_723, rel=1e-12)
    assert document["forward_run_equivalents"] == pytest.approx((3_200.0 + 166_034) / 276_723, rel=1e-12)
    assert document["forward_run"] == {"particle_steps": 638 * 276_723, "source": "target"}
    config = parse_config(load_toml(Path(__file__).parents[1] / "experiments" / "ring_calibration.toml"))
    with_run = Target(np.array([1.0, 2.0, 3.0]), np.ones(3), run_particle_steps=1234)
    assert forward_run(with_run, config, 638, 3.6e-6) == ForwardRun(1234, "target")
    measured = Target(np.array([1.0, 2.0, 3.0]), np.ones(3))
    assert forward_run(measured, config, 638, 3.6e-6) == ForwardRun(638 * round(config.run.duration_s / 3.6e-6), "config")
    with pytest.raises(ValueError):
        ForwardRun(0, "target")


def _window(jacobian: np.ndarray, weight: np.ndarray) -> Measured:
    return Measured(jnp.asarray(jacobian), jnp.asarray(weight), None)


def test_the_groups_hold_the_averages_bins_and_the_measured_windows_jacobians_of_the_same_bins() -> None:
    edges = np.array([10.0, 20.0, 28.0])  # 4 groups
    locus = PooledLocus(
        residuals=jnp.array([0.1, 0.3, -0.2, 0.5, 0.4, 9.0, 7.0]),
        weight=jnp.array([1.0, 1.0, 1.0, 1.0, 1.0, 0.0, 1.0]),  # bin 5: not a candidate
        selected=jnp.array([True, True, True, True, True, True, False]),  # bin 6: below γ̇_c
        pressure_Pa=jnp.array([5.0, 8.0, 15.0, 25.0, 30.0, jnp.nan, 12.0]),
        shear_stress_Pa=jnp.zeros(7), friction=jnp.array(0.5), cohesion_Pa=jnp.array(1.0),
    )
    first = np.arange(14.0).reshape(7, 2)
    second = -np.arange(14.0).reshape(7, 2) + 1.0
    windows = [_window(first, np.array([1, 1, 0, 1, 0, 1, 1.0])), _window(second, np.array([1, 1, 1, 1, 0, 1, 1.0]))]
    groups = grouped(edges, locus, windows)
    # group 3 (bin 4) has no measured derivative: it counts no bins
    np.testing.assert_array_equal(groups.count, [2.0, 1.0, 1.0, 0.0])
    np.testing.assert_allclose(groups.residual[:3], [0.2, -0.2, 0.5], rtol=1e-12)
    expected = np.array([
        (first[0] + first[1] + second[0] + second[1]) / 4,
        second[2],  # the first window does not have bin 2
        (first[3] + second[3]) / 2,
        np.zeros(2),
    ])
    np.testing.assert_allclose(groups.jacobian, expected, rtol=1e-12)
    assert groups.bins == 5.0 and groups.chi_squared == pytest.approx(0.01 + 0.09 + 0.04 + 0.25 + 0.16, rel=1e-12)


def test_the_groups_scatter_is_their_misfit_to_the_linear_model_and_sets_the_variance_where_it_is_larger() -> None:
    count = np.array([4.0, 2.0, 0.0, 5.0, 3.0])
    jacobian = np.array([[1.0, 0.0], [0.5, 1.0], [9.0, 9.0], [0.0, 2.0], [1.0, 1.0]])
    step = np.array([0.1, -0.2])
    exact = -jacobian @ step  # group means the step explains exactly: no scatter
    assert group_misfit(count, exact, jacobian, step) == (pytest.approx(0.0, abs=1e-15), 2.0)
    noise = np.array([0.1, -0.3, 5.0, 0.2, 0.0])
    chi_squared, dof = group_misfit(count, exact + noise, jacobian, step)
    assert chi_squared == pytest.approx(4 * 0.01 + 2 * 0.09 + 5 * 0.04, rel=1e-12) and dof == 2.0  # the empty group ignored
    # the estimate's variance is the groups' scatter where it exceeds the bins' own
    settings = CalibrationSettings(patience=2)
    curvature = np.array([[400.0, 120.0], [120.0, 100.0]])
    history = tuple(
        dataclasses.replace(_record(i + 1, 0.2, 0.2, curvature), group_chi_squared=50.0, group_dof=10.0) for i in range(2)
    )
    result = estimate(settings, history, has_sd=False)
    own = 2 * 90.0 / (200.0 - 2.0)
    assert 5.0 > own
    mu_error = 0.2 * 0.8 * math.sqrt(5.0 * np.linalg.inv(2 * curvature)[1, 1])
    assert result.parameters["mu"].gauss_newton_error == pytest.approx(mu_error, rel=1e-9)
    assert residual_variance(90.0, 100.0, 2, has_sd=True, group_chi_squared=5.0, group_dof=10.0) == 1.0
    assert residual_variance(90.0, 100.0, 2, has_sd=True, group_chi_squared=50.0, group_dof=10.0) == 5.0


def test_a_step_inside_its_errors_is_quiet_once_the_regression_has_more_responses_than_parameters() -> None:
    step, error = np.array([0.1, -0.05]), np.array([0.2, 0.1])
    assert [is_quiet(step, error, 1.0, responses) for responses in (1, 2, 3, 4)] == [False, False, True, True]
    assert not is_quiet(np.array([0.1, -0.15]), error, 1.0, 5)  # one step outside its error
    assert is_quiet(np.array([0.1, -0.15]), error, 2.0, 5)
    assert [is_quiet(np.array([0.1]), np.array([0.2]), 1.0, responses) for responses in (1, 2)] == [False, True]


def test_a_fixed_parameter_has_no_error_and_no_correlation() -> None:
    settings = CalibrationSettings(free_parameters=("kc",), patience=2)
    mu_with_round_off = (0.01, 0.01 * (1.0 + 1e-15))  # a fixed parameter's estimates as a calibration records them
    history = tuple(_record(i + 1, kc, mu, np.array([[50.0]])) for i, (kc, mu) in enumerate(zip((0.1, 0.12), mu_with_round_off)))
    result = estimate(settings, history, has_sd=True)
    assert result.parameters["mu"].standard_error == 0.0 == result.parameters["mu"].spread_error
    assert result.parameters["mu"].value == pytest.approx(0.01, rel=1e-9)
    assert result.parameters["kc"].gauss_newton_error == pytest.approx(result.parameters["kc"].value / math.sqrt(100.0), rel=1e-9)
    assert math.isnan(result.correlation)


def test_a_strong_kc_mu_correlation_is_pointed_out_and_a_weak_or_undefined_one_is_not() -> None:
    from jdem.cli.calibrate import correlation_note

    assert "strongly correlated (-0.93)" in correlation_note(-0.93) and "--params kc" in correlation_note(0.95)
    assert correlation_note(-0.5) == "" == correlation_note(math.nan)


@pytest.mark.parametrize(
    ("options", "name"),
    [
        ({"free_parameters": ("kc", "phi")}, "params"),
        ({"free_parameters": ()}, "params"),
        ({"window_steps": 0}, "window_steps"),
        ({"window_steps": 100, "steps_per_frame": 30}, "steps_per_frame"),
        ({"relaxation_windows": 0}, "relaxation_windows"),
        ({"damping": -1.0}, "damping"),
        ({"learning_rate": 1.5}, "learning_rate"),
        ({"tolerance": 0.0}, "tolerance"),
        ({"selection_memory": 1.0}, "selection_memory"),
        ({"selection_memory": -0.1}, "selection_memory"),
        ({"forward_precision": "float16"}, "forward_precision"),
    ],
)
def test_bad_settings_name_the_setting(options: dict, name: str) -> None:
    with pytest.raises(ConfigError, match=name):
        CalibrationSettings(**options)


def test_binning_a_target_averages_equal_counts_in_pressure_order() -> None:
    pressure = np.array([5.0, 1.0, 3.0, 2.0, 6.0, 4.0])
    target = Target(pressure, -2.0 * pressure, shear_stress_sd_Pa=0.1 * pressure)
    averaged = binned(target, 3)
    np.testing.assert_allclose(averaged.pressure_Pa, [1.5, 3.5, 5.5])
    np.testing.assert_allclose(averaged.shear_stress_Pa, [3.0, 7.0, 11.0])
    np.testing.assert_allclose(averaged.shear_stress_sd_Pa, [0.15, 0.35, 0.55])  # the mean sd: the bound for correlated points
    assert "averaged 6 points into 3 pressure bins" in averaged.scalings[-1] and "correlated" in averaged.scalings[-1]
    assert "standard deviations" not in binned(dataclasses.replace(target, shear_stress_sd_Pa=None), 3).scalings[-1]
    with pytest.raises(ConfigError, match="target bins"):
        binned(target, 7)


def test_a_target_without_standard_deviations_gets_relative_ones_with_a_floor_and_says_so() -> None:
    target = Target(np.array([10.0, 20.0, 40.0]), np.array([-2.0, 6.0, 10.0]))
    weighted = with_relative_uncertainty(target)
    np.testing.assert_allclose(weighted.shear_stress_sd_Pa, np.array([2.0, 6.0, 10.0]) + 0.1 * 6.0)
    assert "relative weights" in weighted.scalings[-1] and "assumed" in weighted.scalings[-1]
    with pytest.raises(ConfigError, match="standard deviations"):
        with_relative_uncertainty(weighted)


# --------------------------------------------------------------------------- on the small cell


def _write_eq5_target(path: Path, friction: float = 0.3, cohesion_Pa: float = 5.0) -> None:
    pressure = np.linspace(10.0, 300.0, 10)
    shear = friction * pressure + cohesion_Pa * (pressure / 200.0) ** 2
    path.write_text("pressure_Pa,shear_stress_Pa\n" + "".join(f"{float(p)!r},{float(s)!r}\n" for p, s in zip(pressure, shear)))


@pytest.fixture(scope="module")
def cell(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    folder = tmp_path_factory.mktemp("calibration")
    config, run = sheared_small_ring(folder, START_STEPS)
    target = folder / "target.csv"
    _write_eq5_target(target)
    return {"folder": folder, "config": config, "checkpoint": run.with_suffix(".checkpoint.h5"), "target": target}


@pytest.mark.slow
@pytest.mark.xdist_group("calibration")
def test_the_forward_mode_jacobian_of_the_residuals_matches_central_finite_differences(cell: dict[str, Path]) -> None:
    restart = load_restart(cell["checkpoint"])
    settings = CalibrationSettings(window_steps=WINDOW_STEPS, steps_per_frame=50)
    spec, kernel = ring_window_spec(restart.config, restart.state, restart.particles, WINDOW_STEPS, 50)  # as `jdem calibrate`'s
    # the target as `jdem calibrate` weighs it (relative uncertainties): the compiled windows are then the ones the
    # end-to-end tests below use, from the compilation cache
    target = with_relative_uncertainty(read_target(cell["target"]))
    problem = Problem(spec, kernel, target, None, restart.law, restart.particles, settings, measured_sd=False)
    z = jnp.asarray(to_z(0.2, 0.01))
    windows = Windows(problem).for_system(restart.system, restart.state, z)  # compiled once for the tests of this module
    # another target of as many points gets the same compiled programs (the target is an argument) and its own Jacobian
    shifted = dataclasses.replace(target, shear_stress_Pa=1.5 * target.shear_stress_Pa, shear_stress_sd_Pa=1.5 * target.shear_stress_sd_Pa)
    other = Windows(dataclasses.replace(problem, target=shifted)).for_system(restart.system, restart.state, z)
    assert other.measured_with_target is windows.measured_with_target and other.forward is windows.forward
    with pytest.raises(ValueError, match="a target of 3 points"):
        windows.for_target(target_curve(Target(np.array([1.0, 2.0, 3.0]), np.ones(3), shear_stress_sd_Pa=np.ones(3))))
    measured = windows.measured(restart.state, z, restart.particles)
    jacobians = {id(target): np.asarray(measured.jacobian), id(shifted): np.asarray(other.measured(restart.state, z, restart.particles).jacobian)}
    assert not np.allclose(jacobians[id(target)], jacobians[id(shifted)])
    used = np.asarray(residuals(locus_bins(measured.result.fields, 0.0), target, problem.scale_Pa)) != 0.0
    assert used.sum() >= 5 and all(np.all(np.isfinite(jacobian)) for jacobian in jacobians.values())
    h = 1e-6
    for i in range(2):
        shift = jnp.zeros(2).at[i].set(h)
        plus, minus = (windows.forward(restart.state, z + sign * shift, restart.particles) for sign in (1.0, -1.0))
        for each in (target, shifted):
            plus_r, minus_r = (np.asarray(residuals(locus_bins(result.fields, 0.0), each, problem.scale_Pa)) for result in (plus, minus))
            both = used & (plus_r != 0.0) & (minus_r != 0.0)  # bins on the locus in all three windows
            expected = (plus_r - minus_r) / (2 * h)
            column = jacobians[id(each)][both, i]
            scale = np.max(np.abs(expected[both]))
            assert scale > 0.0
            np.testing.assert_allclose(column, expected[both], atol=0.05 * scale, rtol=0.0)
            correlation = np.corrcoef(column, expected[both])[0, 1]
            assert correlation > 0.999, f"parameter {i}: AD and FD columns correlate only {correlation}"

    # the locus is selected on the flow of the selection sums; the residuals are those of the average's stresses
    pooled_locus = Windows(problem).pooled_locus
    own = pooled_locus(measured.result.sums, measured.result.sums)
    at_rest = dataclasses.replace(
        measured.result.sums, momentum_kg_m_per_s=0.0 * measured.result.sums.momentum_kg_m_per_s,
        radial_momentum_kg_m2_per_s=0.0 * measured.result.sums.radial_momentum_kg_m2_per_s,
    )
    still = pooled_locus(measured.result.sums, at_rest)
    assert np.asarray(own.selected).sum() >= 5 and not np.asarray(still.selected).any()
    np.testing.assert_array_equal(np.asarray(own.residuals), np.asarray(still.residuals))
    np.testing.assert_allclose(np.asarray(own.residuals), residuals(locus_bins(measured.result.fields, 0.0), target, problem.scale_Pa), rtol=1e-12, atol=1e-15)


@pytest.mark.slow
@pytest.mark.xdist_group("calibration")
def test_a_float32_forward_window_carries_the_state_as_a_float32_run_and_gives_float64_results(cell: dict[str, Path]) -> None:
    restart = load_restart(cell["checkpoint"])
    single = with_float_type(restart.state, jnp.float32)  # as `initialize` makes a float32 run's state
    fresh = initialize(restart.system, restart.law, with_floats_as(restart.particles, jnp.float32),
                       restart.state.motion.position_m.astype(jnp.float32), dtype=jnp.float32)
    dtypes = lambda tree: jax.tree.map(lambda leaf: leaf.dtype, tree)  # noqa: E731
    assert dtypes(single) == dtypes(fresh) and single.time_s.dtype == jnp.float64
    spec, kernel = ring_window_spec(restart.config, restart.state, restart.particles, WINDOW_STEPS, 50)
    target = with_relative_uncertainty(read_target(cell["target"]))
    z = jnp.asarray(to_z(0.2, 0.01))
    results = {}
    for precision in FORWARD_PRECISIONS:
        settings = CalibrationSettings(window_steps=WINDOW_STEPS, steps_per_frame=50, forward_precision=precision)
        problem = Problem(spec, kernel, target, None, restart.law, restart.particles, settings, measured_sd=False)
        results[precision] = Windows(problem).for_system(restart.system, restart.state, z).forward(restart.state, z, restart.particles)
    double, single_result = results["float64"], results["float32"]
    assert dtypes(single_result) == dtypes(double)  # back in float64, leaf for leaf
    moved = np.abs(np.asarray(single_result.state.motion.position_m) - np.asarray(double.state.motion.position_m))
    radius = float(np.mean(np.asarray(restart.particles.radius_m)))
    # float32's round-off (2e-4 of a radius and of the largest stress over these 500 steps), not another law or state
    assert 0.0 < moved.max() < 1e-3 * radius, moved.max() / radius
    stress = lambda result: np.asarray(result.fields.stress_Pa)  # noqa: E731
    np.testing.assert_allclose(stress(single_result), stress(double), rtol=0.0, atol=1e-3 * np.abs(stress(double)).max())


def _calibrate(cell: dict[str, Path], out: Path, *extra: str) -> int:
    return main([
        "calibrate", "--target", str(cell["target"]), "--config", str(cell["config"]), "--out", str(out),
        "--start-checkpoint", str(cell["checkpoint"]), "--window-steps", str(WINDOW_STEPS), "--steps-per-frame", "50",
        "--relaxation-windows", "1", "--measured-windows", "1", "--start", "kc_over_k2=0.3,mu=0.1", "--no-progress",
        "--profile-windows", "1", "--sample-checks", "0", *extra,
    ])


@pytest.mark.slow
@pytest.mark.xdist_group("calibration")
def test_jdem_calibrate_writes_its_results_and_resumes_bit_for_bit(cell: dict[str, Path], tmp_path: Path, capsys) -> None:
    straight, resumed = tmp_path / "straight", tmp_path / "resumed"
    assert _calibrate(cell, straight, "--iterations", "2") == 0
    document = json.loads((straight / "result.json").read_text())
    for key in ("adhesive_over_elastic", "friction_coefficient"):
        assert set(document[key]) >= {"value", "standard_error"}
        assert math.isfinite(document[key]["value"]) and document[key]["standard_error"] >= 0.0
    assert document["iterations"] == 2
    profile_steps = 7 * 1 * WINDOW_STEPS * document["cell"]["particles"]  # the profile: 7 points of one window
    assert document["profile_particle_steps"] == profile_steps
    assert document["particle_steps"] == 2 * (1 + 1) * WINDOW_STEPS * document["cell"]["particles"] + profile_steps
    assert document["forward_run"]["source"] == "config" and "loss" in document  # an Eq. 5 target states no run
    preshear = document["start_particle_steps"]
    assert preshear == document["cell"]["particles"] * round(document["start"]["time_s"] / document["cell"]["time_step_s"]) > 0
    assert document["forward_run_equivalents"] == pytest.approx(
        (document["forward_equivalent_particle_steps"] + preshear + profile_steps) / document["forward_run"]["particle_steps"], rel=1e-12
    )
    report = document["identifiability"]  # the report: eigen decomposition, the profile computed at 7 points, a verdict
    assert len(report["targets"]) == 1 and len(report["joint"]["eigenvalues"]) == 2
    assert [point["steps"] for point in report["profile"]] == [-3.0, -2.0, -1.0, 0.0, 1.0, 2.0, 3.0]
    assert len({point["mu"] for point in report["profile"]}) == 7 and all(math.isfinite(point["chi_squared"]) for point in report["profile"])
    verdict = report["verdict"].removeprefix("NOT CONVERGED (the iteration limit ended the loop: the estimate is where it stopped). ")
    assert (verdict != report["verdict"]) == (not document["converged"])  # 2 iterations: the limit ended it, and it says so
    assert verdict.startswith("POOR FIT") == (document["loss"] > POOR_FIT_LOSS)
    verdict = verdict.split("). ", 1)[1] if verdict.startswith("POOR FIT") else verdict
    assert verdict.startswith("determined" if report["determined"] else "NOT DETERMINED")
    for key in ("adhesive_over_elastic", "friction_coefficient"):
        parts = document[key]
        assert parts["standard_error"] == max(parts["gauss_newton_error"], parts["spread_error"], parts["profile_error"])
    assert (straight / "calibration.png").stat().st_size > 10_000
    rows = (straight / "history.csv").read_text().splitlines()
    assert len(rows) == 3 and rows[0].startswith("iteration,kc_over_k2,mu,loss")

    assert _calibrate(cell, resumed, "--iterations", "1") == 0
    assert _calibrate(cell, resumed, "--iterations", "2", "--resume") == 0
    assert differing_datasets(straight / "calibration.checkpoint.h5", resumed / "calibration.checkpoint.h5") == []
    columns = rows[0].split(",")
    timing = {columns.index("wall_s"), columns.index("forward_equivalent_steps")}
    for first, second in zip(rows, (resumed / "history.csv").read_text().splitlines()):
        keep = lambda row: [value for index, value in enumerate(row.split(",")) if index not in timing]  # noqa: E731
        assert keep(first) == keep(second)
    capsys.readouterr()

    before = (straight / "result.json").read_bytes()
    assert _calibrate(cell, straight, "--iterations", "2") == 2  # exists: --resume or --force
    assert "use --resume to continue or --force" in capsys.readouterr().err
    assert _calibrate(cell, straight, "--iterations", "3", "--resume", "--damping", "0.5") == 2
    assert "damping" in capsys.readouterr().err
    assert (straight / "result.json").read_bytes() == before

    older = tmp_path / "older"  # a checkpoint of the former objective (schema 1) is refused, not continued
    shutil.copytree(straight, older)
    with h5py.File(older / "calibration.checkpoint.h5", "r+") as handle:
        handle.attrs["schema_version"] = 1
    capsys.readouterr()
    assert _calibrate(cell, older, "--iterations", "3", "--resume") == 2
    assert "older jdem" in capsys.readouterr().err


@pytest.mark.slow
@pytest.mark.xdist_group("calibration")
def test_bad_calibration_input_exits_with_2_naming_the_problem(cell: dict[str, Path], tmp_path: Path, capsys) -> None:
    bad = tmp_path / "bad.csv"
    bad.write_text("pressure_Pa,tau_Pa\n1,2\n3,4\n5,6\n")
    assert _calibrate({**cell, "target": bad}, tmp_path / "a") == 2
    assert "shear" in capsys.readouterr().err
    normal = tmp_path / "normal.csv"
    normal.write_text("normal_stress_kPa,shear_stress_kPa\n1,0.5\n2,0.9\n3,1.3\n")
    assert _calibrate({**cell, "target": normal}, tmp_path / "b") == 2
    assert "--normal-stress-as-pressure" in capsys.readouterr().err
    assert _calibrate(cell, tmp_path / "c", "--params", "kc,phi") == 2
    assert "params" in capsys.readouterr().err
    assert _calibrate(cell, tmp_path / "d", "--start", "mu=1.5") == 2
    assert "--start mu" in capsys.readouterr().err
    assert not any((tmp_path / name).exists() for name in "abcd")
    shutil.rmtree(tmp_path, ignore_errors=True)


@pytest.mark.slow
@pytest.mark.xdist_group("calibration")
def test_a_start_sweep_gives_its_member_nearest_the_target_at_that_members_parameters(cell: dict[str, Path], tmp_path: Path, capsys) -> None:
    """The target is member 1's own locus (every bin a target point): its misfit is 0 but for the CSV's rounding, the other's is not, and the
    calibration continues member 1's state at its parameters, costing the whole sweep."""
    sweep = tmp_path / "sweep"
    values = "contact.friction_coefficient=0.05,0.5"
    assert main(["sweep", str(cell["config"]), "--values", values, "--out", str(sweep), "--no-progress"]) == 0
    member = sweep / "member_001_mu0.5.h5"
    assert main(["fields", str(member), "--from", "0", "--out", str(tmp_path / "fields.h5"), "--no-progress"]) == 0
    target = tmp_path / "member_locus.csv"
    assert main(["locus", str(tmp_path / "fields.h5"), "--min-strain-rate", "0", "--out", str(target)]) == 0
    out = tmp_path / "calib"
    arguments = [
        "calibrate", "--target", str(target), "--config", str(cell["config"]), "--out", str(out), "--drop-tensile",
        "--target-bins", "0", "--window-steps", str(WINDOW_STEPS), "--steps-per-frame", "50", "--relaxation-windows", "1",
        "--measured-windows", "1", "--iterations", "1", "--no-progress", "--profile-windows", "1", "--sample-checks", "0",
    ]
    capsys.readouterr()
    assert main([*arguments, "--start-sweep", str(sweep), "--sweep-from", "0"]) == 0
    document = json.loads((out / "result.json").read_text())
    ranking = document["start"]["sweep_ranking"]
    assert [candidate["label"] for candidate in ranking] == ["member_001_mu0.5", "member_000_mu0.05"]
    assert ranking[0]["misfit"] < 1e-8 < 0.01 < ranking[1]["misfit"] and ranking[0]["bins"] >= 3
    assert (document["start"]["kc_over_k2"], document["start"]["mu"]) == (0.2, 0.5)
    assert "member_001_mu0.5" in document["start"]["checkpoint"]
    with h5py.File(sweep / "sweep.checkpoint.h5") as handle:
        member_steps = handle["state/step"][()]
    assert document["start_particle_steps"] == int(member_steps.sum()) * document["cell"]["particles"] > 0
    from calibration.start import sweep_start  # the state continued is the member's at the sweep's end, bit for bit
    from jdem.runs.run_file import open_run
    from jdem.runs.sweep import member_start, read_recorded_sweep
    start = sweep_start(sweep, parse_config(load_toml(cell["config"])), with_relative_uncertainty(read_target(target, drop_tensile=True)), 0.0, print)
    assert start.sha256 == hashlib.sha256((sweep / "sweep.checkpoint.h5").read_bytes()).hexdigest()
    recorded = read_recorded_sweep(sweep)  # a sweep that has not reached its end (here: one asked to run twice as long) is refused
    plan = recorded.plan
    longer = dataclasses.replace(plan, config=dataclasses.replace(plan.config, run=dataclasses.replace(plan.config.run, duration_s=2 * plan.config.run.duration_s)))
    with pytest.raises(ConfigError, match="member_001_mu0.5 is at step 600 of 1200"):
        member_start(dataclasses.replace(recorded, plan=longer), longer.members[1])
    with open_run(member) as run:
        last = run.snapshot(run.snapshot_count - 1)
    assert last.step == int(start.restart.state.step) == int(member_steps[1])
    np.testing.assert_array_equal(np.asarray(start.restart.state.motion.position_m), last.position_m)
    capsys.readouterr()

    other = tmp_path / "other.toml"  # a sweep of another cell is refused, naming the difference
    other.write_text(cell["config"].read_text().replace("sector_angle_deg = 60.0", "sector_angle_deg = 50.0"))
    assert main([*arguments, "--start-sweep", str(sweep), "--config", str(other), "--out", str(tmp_path / "a")]) == 2
    assert "ring.sector_angle_deg: 60.0 in the sweep, 50.0 in the config" in capsys.readouterr().err
    assert main([*arguments, "--start-sweep", str(sweep), "--start-checkpoint", str(cell["checkpoint"]), "--out", str(tmp_path / "b")]) == 2
    assert "--start-checkpoint" in capsys.readouterr().err
    assert main([*arguments, "--start-sweep", str(tmp_path), "--out", str(tmp_path / "c")]) == 2
    assert "sweep.checkpoint.h5" in capsys.readouterr().err
    assert not any((tmp_path / name).exists() for name in "abc")


def _loop(steady: np.ndarray, window: np.ndarray, optimum: np.ndarray, iterations: int, regressed: bool, noise: float = 0.0,
          seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """The Gauss–Newton loop on a linear steady state R(z) = J_ss (z − z*) + noise; returns the last z and Jacobian."""
    generator = np.random.default_rng(seed)
    count = np.full(steady.shape[0], 5.0)
    settings = CalibrationSettings(damping=0.0, max_step=0.5)
    optimizer = make_optimizer(settings)
    z, state, responses = np.array([0.0, 0.0]), optimizer.init(jnp.zeros(2)), None
    jacobian = window
    for _ in range(iterations):
        residual = steady @ (z - optimum) + noise * generator.normal(size=steady.shape[0])
        responses = ResponseHistory.first(z, residual, count) if responses is None else responses.appended(z, residual, count)
        jacobian = regressed_jacobian(window, responses, settings.jacobian_prior_weight) if regressed else window
        gradient = jacobian.T @ (count * residual)
        curvature = jacobian.T @ (count[:, None] * jacobian)
        updates, state = optimizer.update(jnp.asarray(gradient), state, jnp.asarray(z), curvature=jnp.asarray(curvature))
        z = z + np.asarray(updates)
    return z, jacobian


def _steady_and_window() -> tuple[np.ndarray, np.ndarray]:
    generator = np.random.default_rng(3)
    steady = generator.normal(size=(8, 2)) + np.array([1.0, 0.5])
    return steady, steady @ np.diag([1.0 / 3.0, 10.0])  # the window weighs the first 3x too weakly, the second 10x too strongly


def test_the_regressed_jacobian_turns_a_wrong_window_jacobian_into_the_steady_one() -> None:
    """With the iterations' responses the damped Gauss–Newton loop converges to z* on a linear steady state seen
    through a wrong window Jacobian; with the window Jacobian alone its steps point elsewhere."""
    steady, window = _steady_and_window()
    optimum = np.array([-2.0, 0.8])
    z, jacobian = _loop(steady, window, optimum, 40, regressed=True)
    np.testing.assert_allclose(z, optimum, atol=1e-3)
    assert np.linalg.norm(jacobian - steady) < 0.1 * np.linalg.norm(window - steady)  # the prior's pull stays where unexplored
    assert np.linalg.norm(_loop(steady, window, optimum, 40, regressed=False)[0] - optimum) > 0.1  # overshoots 3x
    np.testing.assert_allclose(_loop(steady, window, optimum, 1, regressed=True)[0], _loop(steady, window, optimum, 1, regressed=False)[0])
    # one iteration, or a group no iteration saw: the windows' Jacobian
    one = ResponseHistory.first(np.zeros(2), np.ones(8), np.full(8, 5.0))
    np.testing.assert_allclose(regressed_jacobian(window, one, 0.05), window, rtol=1e-12)
    unseen = ResponseHistory(np.array([[0.0, 0.0], [1.0, 0.5]]), np.ones((2, 8)), np.zeros((2, 8)))
    np.testing.assert_array_equal(regressed_jacobian(window, unseen, 0.05), window)


def test_the_regressed_jacobian_stays_near_the_steady_one_when_the_residuals_are_noisy() -> None:
    """Noisy residuals (sd 0.05 per group, as between the calibration cell's iterations): the slope over the explored
    range keeps the Jacobian within a fraction of the steady one, where a secant update would divide the noise by
    ever smaller steps, and the loop ends within the noise of z*."""
    steady, window = _steady_and_window()
    optimum = np.array([-2.0, 0.8])
    for seed in range(5):
        z, jacobian = _loop(steady, window, optimum, 25, regressed=True, noise=0.05, seed=seed)
        assert np.linalg.norm(jacobian - steady) < 0.5 * np.linalg.norm(steady), seed
        assert np.linalg.norm(z - optimum) < 0.2, seed


@pytest.mark.xdist_group("calibration")
def test_a_complete_cached_start_is_shared_while_another_process_holds_its_lock(cell: dict[str, Path], tmp_path: Path) -> None:
    """Calibrations side by side share the cached pre-shear: a complete one is read without its writer's lock
    (which another calibration may hold while it checks it); an unfinished or other config's is not taken."""
    import shutil

    from calibration.start import cached_and_complete, preshear_paths, presheared_start
    from jdem.runs.file_safety import writer_lock
    from jdem.scenarios import load_config_table, parse_config

    config = parse_config(load_config_table(cell["config"]))
    paths = preshear_paths(config, tmp_path)
    tmp_path.mkdir(exist_ok=True)
    shutil.copy(cell["checkpoint"], paths.checkpoint)
    assert cached_and_complete(config, paths)
    with writer_lock(paths.checkpoint):  # held (flock) by another writer: the complete start is still given
        assert presheared_start(config, tmp_path, show_progress=False, log=print) == paths.checkpoint
    longer = parse_config({**load_config_table(cell["config"]), "run": {**load_config_table(cell["config"])["run"], "duration_s": 2 * config.run.duration_s}})
    assert not cached_and_complete(longer, paths)  # another config (or unfinished): resumed under the lock as before
    paths.checkpoint.write_bytes(b"not a checkpoint")
    assert not cached_and_complete(config, paths)


@pytest.mark.slow
@pytest.mark.xdist_group("calibration")
def test_a_start_another_process_is_making_is_waited_for_not_refused(cell: dict[str, Path], tmp_path: Path) -> None:
    """Two calibrations of one cell side by side: the second waits while the first holds the pre-shear's writer lock,
    then takes (here: makes) the start, instead of stopping with "being written by another process"."""
    import threading

    from calibration.start import preshear_paths, presheared_start
    from jdem.runs.file_safety import writer_lock
    from jdem.scenarios import load_config_table, parse_config

    config = parse_config(load_config_table(cell["config"]))
    paths = preshear_paths(config, tmp_path)
    held, release, lines = threading.Event(), threading.Event(), []

    def other_writer() -> None:
        with writer_lock(paths.run, create_folder=True):
            held.set()
            release.wait(30.0)

    thread = threading.Thread(target=other_writer)
    thread.start()
    held.wait(30.0)
    timer = threading.Timer(1.0, release.set)
    timer.start()
    try:
        assert presheared_start(config, tmp_path, show_progress=False, log=lines.append, poll_s=0.2) == paths.checkpoint
    finally:
        release.set()
        thread.join()
    assert any("waiting for another process" in line for line in lines) and paths.checkpoint.is_file()
