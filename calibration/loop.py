"""One iteration of a calibration over all its targets, the stopping rule, and the estimate with its errors.

A calibration has T targets (docs/calibration.md): at most one termination locus, simulated on the
locus cell (`calibration.optimizer`: relaxation windows, a differentiated window, the pooled locus and
its groups), and any number of yield loci and bulk densities, simulated on the tester
(`calibration.tester_block`: pre-shear cells, a differentiated lid window, the yield points' branches).

**One iteration at z** (`iterate`):

1. each part runs at z and gives its residuals standardised by the targets' errors, R (G,), with counts n
   (G,) (the locus's bins per group; 1 for every tester response), and its regressed Jacobian J (G, P)
   (`calibration.regression.regressed_jacobian`: the steady response over the iterations, the windows'
   tangents as the prior);
2. each target t gets its curvature A_t = J_tᵀ diag(n_t) J_t and the variance σ_t² of one of its
   standardised residuals (`target_variance`: the locus's from its bins and the scatter of its group means,
   `calibration.optimizer.residual_variance`; a tester target's max(1, Σr²/(n_t − P)), the misfit beyond its
   stated errors where the model's own scatter exceeds them);
3. the joint normal equations weigh every target by 1/σ_t² of the previous iteration (the first by its own
   bins' and points'), A = Σ_t A_t/σ_t², g = Σ_t J_tᵀ diag(n_t) R_t/σ_t²
   (the weighted least squares of all targets; with one target the step is the one-target Gauss–Newton
   step, whatever σ²), and go to the optax step (`calibration.optimizer.make_optimizer`).

**The design.** With `design_step` h > 0, iterations 2, …, P + 1 run at z₁ + h e_i (one free parameter
moved at a time) instead of following the step, so that the regression has every direction from the start:
without it the iterations explore only the path the steps take, and the regressed slope across it stays the
windows' (a window's tangents are the response at a fixed structure, not the steady one). The estimate ẑ_k =
z_k + δ_k of a design iteration is recorded as any other's; the loop follows the steps from iteration P + 2 on.

**Stopping rule.** Each iteration has a standard error se_k of z, from A⁻¹ with the targets' variances
(the locus's including the scatter of its group means about the linear model, `group_misfit`). An iteration
is *quiet* when |δ_i| ≤ `tolerance` × se_k,i for every free parameter and the regression has more than P
iterations; the loop stops after `patience` quiet iterations in a row, or at `max_iterations` (then the
result is flagged not converged).

**Estimate and uncertainty.** The result is the mean of ẑ over the last `patience` iterations. Its
Gauss–Newton covariance is F⁻¹, F = Σ_t (Σ_k A_t,k)/σ_t² over those iterations, each target's σ_t² pooled
over them; the standard error per parameter is the larger of that and the spread of the ẑ_k, sd/√K, mapped
to kc/k2 and μ by the delta method (dkc = kc dz₀, dμ = μ(1 − μ) dz₁). The identifiability report and the
misfit profile follow (`calibration.identifiability`, `calibration.session`). Neither error sees the difference
between one sample of a cell and another (a target is one sample, the model another): the between-sample check
after the loop adds it (`calibration.sample_check`, `with_sample_errors`).
"""

from __future__ import annotations

import dataclasses
import math
import time
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np
import optax

from jdem.analysis.coarse_graining import BinSums, combine_all
from jdem.errors import ConfigError
from jdem.forward import redo_until_fits
from jdem.simulate.engine import SimulationState, System

from calibration.objective import from_unconstrained, to_unconstrained
from calibration.optimizer import (
    GaussNewtonState,
    Measured,
    Problem,
    Windows,
    covariance_z,
    forward_windows,
    gauss_newton,
    group_means,
    group_misfit,
    grouped,
    pressure_groups,
    residual_variance,
    selected_sums,
)
from calibration.regression import ResponseHistory, regressed_jacobian
from calibration.sample_check import SampleRows, combined_error, row_weights, steady_jacobian
from calibration.settings import PARAMETERS, CalibrationSettings
from calibration.tester_block import TesterProblem, TesterProgress, TesterWindows, iterate_tester

@dataclasses.dataclass(frozen=True)
class TargetEntry:
    """A target of the calibration: its `kind` (one of `calibration.tester_targets.KINDS`), a `label` for people and its `points`."""

    kind: str
    label: str
    points: int


@dataclasses.dataclass(frozen=True)
class Parts:
    """What a calibration simulates.

    Attributes:
        settings: the loop's settings.
        targets: the T targets, in the order given.
        locus: the termination locus's problem (its target is `targets[locus_target]`), or None.
        locus_windows: its compiled windows (None without a locus target).
        locus_target: the index of the termination locus among `targets` (None without one).
        tester: the tester's problem (its responses name their targets by index), or None.
        tester_windows: its differentiated window (None without tester targets).
    """

    settings: CalibrationSettings
    targets: tuple[TargetEntry, ...]
    locus: Problem | None = None
    locus_windows: Windows | None = None
    locus_target: int | None = None
    tester: TesterProblem | None = None
    tester_windows: TesterWindows | None = None

    @property
    def compile_s(self) -> float:
        """The compile time of the parts' windows so far (s)."""
        return sum(part.compile_s for part in (self.locus_windows, self.tester_windows) if part is not None)


@dataclasses.dataclass(frozen=True)
class IterationRecord:
    """One iteration (a row of history.csv).

    Attributes:
        iteration: 1, 2, ...
        kc_over_k2, mu: the parameters the iteration ran at.
        loss: the mean squared standardised residual over every target's points (the locus's bins count one each).
        chi_squared: Σ r² over the locus's bins (0 without a locus target).
        bins: their number.
        curvature_z: the joint A = Σ_t A_t/σ_t² of the step, (P, P) flattened row by row.
        estimate_kc_over_k2, estimate_mu: the parameters at ẑ = z + δ (module doc).
        step_z, standard_error_z: δ and se of the free parameters in z (lists, in `free_parameters` order).
        quiet: whether |δ| <= tolerance × se for every free parameter (never in the first P iterations).
        friction, cohesion_Pa: μ* and c2 of Eq. 5 at p_f fitted to the locus of the average of its windows (NaN
            without a locus target).
        time_s: the locus cell's simulated time at the iteration's end (s; the tester's first cell's without one).
        particle_steps: particle-steps it ran (every window of every part).
        forward_equivalent_steps: the locus cell's cost in its forward steps (measured windows weighted by their
            measured cost against a forward window).
        wall_s: its wall time (s), compilation excluded.
        group_chi_squared, group_dof: the scatter of the locus's group means about the linear model at ẑ (`group_misfit`).
        target_curvatures_z: A_t of every target, (T, P, P) flattened.
        target_variances: σ_t² of every target (T,).
        target_chi_squared, target_points: Σ r² and the number of points (bins for the locus) of every target (T,).
        tester_forward_equivalent_particle_steps: the tester's cost in its forward particle-steps.
        tester_values: the tester's simulated responses (R,), in `TesterProblem.responses`' order.
        design: whether z was the design's (module doc), not the step's.
    """

    iteration: int
    kc_over_k2: float
    mu: float
    loss: float
    chi_squared: float
    bins: float
    curvature_z: tuple[float, ...]
    estimate_kc_over_k2: float
    estimate_mu: float
    step_z: tuple[float, ...]
    standard_error_z: tuple[float, ...]
    quiet: bool
    friction: float
    cohesion_Pa: float
    time_s: float
    particle_steps: int
    forward_equivalent_steps: float
    wall_s: float
    group_chi_squared: float = 0.0
    group_dof: float = 0.0
    target_curvatures_z: tuple[float, ...] = ()
    target_variances: tuple[float, ...] = ()
    target_chi_squared: tuple[float, ...] = ()
    target_points: tuple[float, ...] = ()
    tester_forward_equivalent_particle_steps: float = 0.0
    tester_values: tuple[float, ...] = ()
    design: bool = False


@dataclasses.dataclass(frozen=True)
class LocusProgress:
    """The locus cell between iterations.

    Attributes:
        system: the cell's system (its contact-list capacities may have grown).
        state: the simulation state to continue from.
        last_locus: (pressure_Pa, shear_stress_Pa), the locus bins of the average of the last iteration's
            windows (Pa; empty before the first iteration).
        responses: the iterations' groups for the regressed Jacobian (None before the first).
        selection_sums: the running sums S_k of the windows that select the locus (`calibration.optimizer`,
            step 3; None before the first iteration).
    """

    system: System
    state: SimulationState
    last_locus: tuple[np.ndarray, np.ndarray] = (np.zeros(0), np.zeros(0))
    responses: ResponseHistory | None = None
    selection_sums: BinSums | None = None


@dataclasses.dataclass(frozen=True)
class Progress:
    """Where a calibration stands between iterations (what its checkpoint holds).

    Attributes:
        z: (2,) the current parameters in z (numpy float64).
        optimizer_state: the optax state.
        history: the iterations so far.
        locus: the locus cell's progress (None without a locus target).
        tester: the tester's cells and last responses (None without tester targets).
        tester_responses: the tester's responses over the iterations, for its regressed Jacobian.
    """

    z: np.ndarray
    optimizer_state: optax.OptState
    history: tuple[IterationRecord, ...]
    locus: LocusProgress | None = None
    tester: TesterProgress | None = None
    tester_responses: ResponseHistory | None = None

    @property
    def iteration(self) -> int:
        return len(self.history)

    @property
    def quiet_run(self) -> int:
        """Quiet iterations in a row at the end of the history."""
        count = 0
        for record in reversed(self.history):
            if not record.quiet:
                break
            count += 1
        return count


class PartOutcome(NamedTuple):
    """One part's residuals in an iteration: counts n (G,), residuals R (G,), regressed Jacobian J (G, P), and the
    target of each group (G,) (an index into `Parts.targets`)."""

    count: np.ndarray
    residual: np.ndarray
    jacobian: np.ndarray
    target: np.ndarray


def _locus_part(parts: Parts, progress: LocusProgress, z: np.ndarray):
    """The locus cell's windows at z (`calibration.optimizer`'s module doc): its outcome, groups, pooled locus,
    timings and next progress."""
    problem, windows, settings = parts.locus, parts.locus_windows, parts.settings
    assert problem is not None and windows is not None and parts.locus_target is not None
    free = list(settings.free_index)
    z_jax = jnp.asarray(z)
    timings = {"forward": 0.0, "measured": 0.0}
    system, state, window_sums = forward_windows(windows, progress.system, progress.state, z_jax, settings.relaxation_windows, timings)
    measured_windows: list[Measured] = []
    for _ in range(settings.measured_windows):
        system, measured = redo_until_fits(system, state, problem.particles, windows.evaluated("measured", z_jax, timings),
                                           lambda m: m.result, settings.window_steps)
        state = measured.result.state
        window_sums.append(measured.result.sums)
        measured_windows.append(measured)
    pooled = combine_all(window_sums)
    selection_sums = selected_sums(settings, progress.selection_sums, pooled)
    locus = windows.pooled_locus(pooled, selection_sums)  # the locus of the iteration's whole average
    groups = grouped(pressure_groups(problem.target), locus, measured_windows)
    count, residual = groups.count, groups.residual
    z_here = z[free]
    responses = ResponseHistory.first(z_here, residual, count) if progress.responses is None else progress.responses.appended(z_here, residual, count)
    jacobian = np.where(count[:, None] > 0.0, regressed_jacobian(groups.jacobian, responses, settings.jacobian_prior_weight), 0.0)
    selected = np.asarray(locus.selected)
    last_locus = (np.asarray(locus.pressure_Pa)[selected], np.abs(np.asarray(locus.shear_stress_Pa)[selected]))
    outcome = PartOutcome(count, residual, jacobian, np.full(count.size, parts.locus_target))
    return outcome, groups, locus, timings, LocusProgress(system, state, last_locus, responses, selection_sums)


def _tester_part(parts: Parts, progress: Progress, z: np.ndarray):
    """The tester's cells at z (`calibration.tester_block`): its outcome, iteration, next progress and responses."""
    problem, windows, settings = parts.tester, parts.tester_windows, parts.settings
    assert problem is not None and windows is not None and progress.tester is not None
    iteration, tester_progress = iterate_tester(problem, windows, progress.tester, z, iteration=len(progress.history))
    count = np.ones(len(problem.responses))
    z_here = z[list(settings.free_index)]
    history = progress.tester_responses
    responses = ResponseHistory.first(z_here, iteration.residual, count) if history is None else history.appended(z_here, iteration.residual, count)
    jacobian = regressed_jacobian(iteration.window_jacobian, responses, settings.jacobian_prior_weight * iteration.prior_weight)
    targets = np.array([response.target for response in problem.responses])
    return PartOutcome(count, iteration.residual, jacobian, targets), iteration, tester_progress, responses


def target_variance(chi_squared: float, points: float, parameters: int) -> float:
    """σ² of a tester target's standardised residuals: max(1, Σr²/(n − P)) (1 with no more points than parameters)."""
    return max(1.0, chi_squared / (points - parameters)) if points > parameters else 1.0


def design_point(settings: CalibrationSettings, first_z: np.ndarray, done: int) -> np.ndarray | None:
    """The z of iteration `done` + 1 where the design sets it (module doc): iterations 2, …, P + 1 run at
    `first_z` + h e_i, the i-th free parameter moved by h = `design_step`; None where the step sets it."""
    if settings.design_step <= 0.0 or not 1 <= done <= len(settings.free_index):
        return None
    point = np.asarray(first_z, np.float64).copy()
    point[settings.free_index[done - 1]] += settings.design_step
    return point


def iterate(parts: Parts, progress: Progress, optimizer: optax.GradientTransformationExtraArgs) -> Progress:
    """One iteration (module doc) from `progress`; returns the progress after it."""
    settings = parts.settings
    free = list(settings.free_index)
    size = len(free)
    started = time.perf_counter()
    compile_before = parts.compile_s
    outcomes: list[PartOutcome] = []
    locus_progress, tester_progress, tester_responses = progress.locus, progress.tester, progress.tester_responses
    groups = locus = None
    timings = {"forward": 0.0, "measured": 0.0}
    tester_iteration = None
    if parts.locus is not None:
        assert progress.locus is not None
        outcome, groups, locus, timings, locus_progress = _locus_part(parts, progress.locus, progress.z)
        outcomes.append(outcome)
    if parts.tester is not None:
        outcome, tester_iteration, tester_progress, tester_responses = _tester_part(parts, progress, progress.z)
        outcomes.append(outcome)

    count = np.concatenate([outcome.count for outcome in outcomes])
    residual = np.concatenate([outcome.residual for outcome in outcomes])
    jacobian = np.concatenate([outcome.jacobian for outcome in outcomes])
    target = np.concatenate([outcome.target for outcome in outcomes])
    measured_sd = parts.locus.measured_sd if parts.locus is not None else True

    def target_statistics(index: int) -> tuple[np.ndarray, float, float]:
        rows = target == index
        curvature = jacobian[rows].T @ (count[rows, None] * jacobian[rows])
        if index == parts.locus_target:
            assert groups is not None
            return curvature, groups.chi_squared, groups.bins
        return curvature, float(np.sum(residual[rows] ** 2)), float(rows.sum())

    statistics = [target_statistics(index) for index in range(len(parts.targets))]
    # the step's weights: each target's own variance (the locus's from its bins; its group scatter needs the step)
    own = [
        residual_variance(chi, points, size, measured_sd) if index == parts.locus_target else target_variance(chi, points, size)
        for index, (_, chi, points) in enumerate(statistics)
    ]
    # the last iteration's variances, the locus's with its groups' scatter (its bins move together); the first its own
    weights = list(progress.history[-1].target_variances) if progress.history else own
    row_weight = np.array([1.0 / weights[index] for index in target])
    curvature = jacobian.T @ ((count * row_weight)[:, None] * jacobian)
    gradient = jacobian.T @ (count * row_weight * residual)
    z_free = jnp.asarray(progress.z[free])
    direction, _ = gauss_newton(settings.damping).update(jnp.asarray(gradient), GaussNewtonState(), z_free, curvature=jnp.asarray(curvature))
    updates, optimizer_state = optimizer.update(jnp.asarray(gradient), progress.optimizer_state, z_free, curvature=jnp.asarray(curvature))
    direction = np.asarray(direction)
    variances = list(own)
    group_chi_squared = group_dof = 0.0
    if parts.locus_target is not None:
        rows = target == parts.locus_target
        group_chi_squared, group_dof = group_misfit(count[rows], residual[rows], jacobian[rows], direction)
        _, chi, points = statistics[parts.locus_target]
        variances[parts.locus_target] = residual_variance(chi, points, size, measured_sd, group_chi_squared, group_dof)
    information = sum(curvature_t / variance for (curvature_t, _, _), variance in zip(statistics, variances))
    standard_error = np.sqrt(np.abs(np.diag(covariance_z(information, 1.0))))
    estimate_z = progress.z.copy()
    estimate_z[free] += direction
    history_length = progress.iteration + 1
    kc_over_k2, mu = (float(value) for value in from_unconstrained(jnp.asarray(progress.z)))
    first = progress.history[0] if progress.history else None
    first_z = to_z(kc_over_k2, mu) if first is None else to_z(first.kc_over_k2, first.mu)
    new_z = design_point(settings, first_z, history_length)
    if new_z is None:
        new_z = progress.z.copy()
        new_z[free] = np.asarray(optax.apply_updates(z_free, updates))
    quiet = is_quiet(direction, standard_error, settings.tolerance, history_length)
    estimate_kc, estimate_mu = (float(value) for value in from_unconstrained(jnp.asarray(estimate_z)))
    steps = settings.window_steps
    particle_steps = 0
    forward_equivalent = 0.0
    if parts.locus is not None:
        forward_per_window = timings["forward"] / settings.relaxation_windows
        measured_cost = timings["measured"] / settings.measured_windows / forward_per_window if forward_per_window > 0 else math.nan
        particle_steps += int(parts.locus.particles.radius_m.shape[0]) * steps * (settings.relaxation_windows + settings.measured_windows)
        forward_equivalent = steps * (settings.relaxation_windows + settings.measured_windows * measured_cost)
    tester_equivalent = 0.0
    if tester_iteration is not None:
        assert parts.tester is not None
        particle_steps += tester_iteration.particle_steps
        tester_equivalent = tester_iteration.forward_equivalent_steps * parts.tester.tester.particles.count
    chi_total = sum(chi for _, chi, _ in statistics)
    points_total = sum(points for _, _, points in statistics)
    if locus_progress is not None:
        time_s = float(locus_progress.state.time_s)
    else:
        assert tester_progress is not None
        time_s = float(tester_progress.cells[0].state.time_s)
    record = IterationRecord(
        iteration=history_length,
        kc_over_k2=kc_over_k2,
        mu=mu,
        loss=chi_total / points_total if points_total > 0 else math.nan,
        chi_squared=groups.chi_squared if groups is not None else 0.0,
        bins=groups.bins if groups is not None else 0.0,
        curvature_z=tuple(float(value) for value in curvature.ravel()),
        estimate_kc_over_k2=estimate_kc,
        estimate_mu=estimate_mu,
        step_z=tuple(float(value) for value in direction),
        standard_error_z=tuple(float(value) for value in standard_error),
        quiet=quiet,
        friction=float(locus.friction) if locus is not None else math.nan,
        cohesion_Pa=float(locus.cohesion_Pa) if locus is not None else math.nan,
        time_s=time_s,
        particle_steps=particle_steps,
        forward_equivalent_steps=forward_equivalent,
        wall_s=time.perf_counter() - started - (parts.compile_s - compile_before),
        group_chi_squared=group_chi_squared,
        group_dof=group_dof,
        target_curvatures_z=tuple(float(value) for curvature_t, _, _ in statistics for value in curvature_t.ravel()),
        target_variances=tuple(float(value) for value in variances),
        target_chi_squared=tuple(float(chi) for _, chi, _ in statistics),
        target_points=tuple(float(points) for _, _, points in statistics),
        tester_forward_equivalent_particle_steps=float(tester_equivalent),
        tester_values=() if tester_iteration is None else tuple(float(value) for value in tester_iteration.model_values),
        design=design_point(settings, first_z, progress.iteration) is not None,
    )
    return Progress(new_z, optimizer_state, progress.history + (record,), locus_progress, tester_progress, tester_responses)


def is_quiet(step: np.ndarray, standard_error: np.ndarray, tolerance: float, responses: int) -> bool:
    """Whether an iteration is quiet (module doc, stopping rule): |δ_i| <= tolerance × se_i for every one of the P free
    parameters, and the regressed Jacobian has more than P `responses` (iterations) to go by."""
    return responses > len(step) and bool(np.all(np.abs(step) <= tolerance * standard_error))


def finished(settings: CalibrationSettings, progress: Progress) -> bool:
    """Whether the loop stops: `patience` quiet iterations in a row, or `max_iterations` done."""
    return progress.quiet_run >= settings.patience or progress.iteration >= settings.max_iterations


# --------------------------------------------------------------------------- the result


@dataclasses.dataclass(frozen=True)
class ParameterEstimate:
    """One fitted parameter: value, standard error and its parts (module doc): the Gauss–Newton error, the
    spread of the estimates, and the marginal error of the information corrected by the computed misfit
    profile (`calibration.identifiability.with_profile`; NaN before the profile is computed), and the
    between-sample error (`calibration.sample_check`; NaN before the check, 0 without one). The standard
    error is the largest of the first three, and once the check is done, that and the between-sample error
    in quadrature."""

    value: float
    standard_error: float
    gauss_newton_error: float
    spread_error: float
    profile_error: float = math.nan
    sample_error: float = math.nan


@dataclasses.dataclass(frozen=True)
class CalibrationEstimate:
    """The result of a calibration (module doc: the mean of the last `patience` estimates ẑ).

    Attributes:
        parameters: {"kc": kc/k2, "mu": μ} for every parameter (a fixed one has zero errors).
        correlation: the kc–μ correlation of the pooled Gauss–Newton covariance (NaN with one free parameter).
        iterations_averaged: K.
        converged: whether the stopping rule was met (else `max_iterations` ended the loop).
        target_information_z: F_t = (Σ_k A_t,k)/σ_t² (P, P) of every target over the pooled iterations, in the
            free z (`calibration.identifiability`); their sum is the inverse of the Gauss–Newton covariance.
        target_variances: σ_t² of every target, pooled over those iterations.
        centre_z: (2,) the mean ẑ, the estimate in z.
    """

    parameters: dict[str, ParameterEstimate]
    correlation: float
    iterations_averaged: int
    converged: bool
    target_information_z: tuple[np.ndarray, ...]
    target_variances: tuple[float, ...]
    centre_z: np.ndarray

    @property
    def information_z(self) -> np.ndarray:
        """F = Σ_t F_t (P, P)."""
        return sum(self.target_information_z)


def pooled_variances(targets: tuple[TargetEntry, ...], locus_target: int | None, last: tuple[IterationRecord, ...], size: int, has_sd: bool) -> list[float]:
    """Every target's σ² over the iterations `last`: the locus's from its pooled bins and group scatter
    (`residual_variance`), a tester target's from its pooled Σr² and points (`target_variance`)."""
    variances = []
    for index in range(len(targets)):
        if index == locus_target:
            variances.append(residual_variance(
                sum(r.chi_squared for r in last), sum(r.bins for r in last), size, has_sd,
                sum(r.group_chi_squared for r in last), sum(r.group_dof for r in last),
            ))
        else:
            chi = sum(r.target_chi_squared[index] for r in last)
            points = sum(r.target_points[index] for r in last)
            variances.append(target_variance(chi, points, size * len(last)))  # P parameters fitted in each iteration
    return variances


def estimate(
    settings: CalibrationSettings, targets: tuple[TargetEntry, ...], locus_target: int | None, history: tuple[IterationRecord, ...], has_sd: bool
) -> CalibrationEstimate:
    """The estimate from the last `patience` iterations of `history` (at least one) for the `targets`, the termination
    locus `targets[locus_target]` (None: none; `has_sd`: whether its standard deviations were measured)."""
    if not history:
        raise ConfigError("history", "empty", "at least one iteration")
    last = history[-settings.patience:]
    free = list(settings.free_index)
    size = len(free)
    z_hat = np.array([np.asarray(to_z(record.estimate_kc_over_k2, record.estimate_mu)) for record in last])
    mean = z_hat.mean(axis=0)
    variances = pooled_variances(targets, locus_target, last, size, has_sd)
    information = tuple(
        sum(np.reshape(record.target_curvatures_z, (-1, size, size))[index] for record in last) / variance
        for index, variance in enumerate(variances)
    )
    covariance = covariance_z(sum(information), 1.0)
    gauss_newton_z = np.zeros(2)
    gauss_newton_z[free] = np.sqrt(np.abs(np.diag(covariance)))
    spread_z = np.zeros(2)  # a fixed parameter's ẑ differs between iterations by round-off only: no error
    if len(last) > 1:
        spread_z[free] = z_hat[:, free].std(axis=0, ddof=1) / math.sqrt(len(last))
    kc_over_k2, mu = (float(value) for value in from_unconstrained(jnp.asarray(mean)))
    jacobian = np.array([kc_over_k2, mu * (1.0 - mu)])  # d(kc/k2, μ)/dz
    parameters = {
        name: ParameterEstimate(
            value=value,
            standard_error=float(jacobian[i] * max(gauss_newton_z[i], spread_z[i])),
            gauss_newton_error=float(jacobian[i] * gauss_newton_z[i]),
            spread_error=float(jacobian[i] * spread_z[i]),
        )
        for i, (name, value) in enumerate(zip(PARAMETERS, (kc_over_k2, mu)))
    }
    correlation = float(covariance[0, 1] / math.sqrt(covariance[0, 0] * covariance[1, 1])) if size == 2 else math.nan
    converged = len(last) >= settings.patience and all(record.quiet for record in last)
    return CalibrationEstimate(parameters, correlation, len(last), converged, information, tuple(variances), mean)


def with_profile_errors(result: CalibrationEstimate, profile_errors: dict[str, float]) -> CalibrationEstimate:
    """`result` with each fitted parameter's `profile_error` from `profile_errors` (name -> error; a fixed parameter
    gets 0) and its standard error the largest of its parts."""
    parameters = {}
    for name, parameter in result.parameters.items():
        error = profile_errors.get(name, 0.0)
        parameters[name] = dataclasses.replace(parameter, profile_error=error, standard_error=max(parameter.standard_error, error))
    return dataclasses.replace(result, parameters=parameters)


def residual_rows(parts: Parts, progress: Progress, z: np.ndarray) -> SampleRows:
    """The standardised residuals of the parts run forward at the full z (2,) from `progress` (which is left as it is:
    the runs branch off it): the locus cell's `profile_windows` forward windows, the locus selected as the next
    iteration would, one row per pressure group; and the tester's iteration without its tangents, one row per
    response (`calibration.sample_check.SampleRows`)."""
    settings = parts.settings
    counts, residuals, targets, steps = [], [], [], 0
    if parts.locus is not None:
        assert parts.locus_windows is not None and progress.locus is not None and parts.locus_target is not None
        windows, locus_progress = parts.locus_windows, progress.locus
        timings = {"forward": 0.0, "measured": 0.0}
        _, _, sums = forward_windows(windows, locus_progress.system, locus_progress.state, jnp.asarray(z), settings.profile_windows, timings)
        pooled = combine_all(sums)
        locus = windows.pooled_locus(pooled, selected_sums(settings, locus_progress.selection_sums, pooled))
        group_count, residual, _ = group_means(pressure_groups(parts.locus.target), locus)
        counts.append(np.asarray(group_count, np.float64))
        residuals.append(np.asarray(residual, np.float64))
        targets.append(np.full(len(group_count), parts.locus_target))
        steps += settings.profile_windows * settings.window_steps * int(parts.locus.particles.radius_m.shape[0])
    if parts.tester is not None:
        assert parts.tester_windows is not None and progress.tester is not None
        iteration, _ = iterate_tester(parts.tester, parts.tester_windows, progress.tester, z, with_tangents=False)
        counts.append(np.ones(len(parts.tester.responses)))
        residuals.append(np.asarray(iteration.residual, np.float64))
        targets.append(np.array([response.target for response in parts.tester.responses]))
        steps += iteration.particle_steps
    return SampleRows(np.concatenate(counts), np.concatenate(residuals), np.concatenate(targets).astype(int), steps)


def misfit_at(parts: Parts, progress: Progress, z: np.ndarray, variances: tuple[float, ...]) -> tuple[float, int]:
    """(χ², particle-steps): the joint χ² = Σ_t χ_t²/σ_t² of the parts run forward at the full z (2,) from `progress`
    (`residual_rows`; `identifiability.profile`)."""
    rows = residual_rows(parts, progress, z)
    return float(np.sum(row_weights(rows.count, rows.target, variances) * rows.residual**2)), rows.particle_steps


def steady_response(parts: Parts, progress: Progress) -> np.ndarray:
    """(G, P) the steady response of `residual_rows`' rows (`calibration.sample_check.steady_jacobian`): the locus's
    groups, then the tester's responses, each regressed over the loop's iterations."""
    histories = [history for history in (None if progress.locus is None else progress.locus.responses, progress.tester_responses) if history is not None]
    return np.concatenate([steady_jacobian(history) for history in histories])


def with_sample_errors(result: CalibrationEstimate, errors: dict[str, float]) -> CalibrationEstimate:
    """`result` with each fitted parameter's `sample_error` from `errors` (name -> error; a fixed parameter gets 0) and
    its standard error √(e² + e_sample²), e the largest of the loop's parts (`calibration.sample_check`)."""
    parameters = {}
    for name, parameter in result.parameters.items():
        error = errors.get(name, 0.0)
        loop_error = max(parameter.gauss_newton_error, parameter.spread_error, 0.0 if math.isnan(parameter.profile_error) else parameter.profile_error)
        parameters[name] = dataclasses.replace(parameter, sample_error=error, standard_error=combined_error(loop_error, error))
    return dataclasses.replace(result, parameters=parameters)


def to_z(kc_over_k2: float, mu: float) -> np.ndarray:
    """`to_unconstrained` on the host, as a numpy (2,) float64 array."""
    return np.asarray(to_unconstrained(kc_over_k2, mu), dtype=np.float64)

