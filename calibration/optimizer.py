"""The calibration loop: damped Gauss–Newton steps in (log kc/k2, logit μ) through windows of the forward map.

One **iteration** at parameters z (`calibration.objective.to_unconstrained`):

1. `relaxation_windows` windows of W steps run forward only (`jdem.forward`), so that the packing,
   which carries the previous parameters' structure, relaxes towards the current ones (each
   window continues the state of the last: the simulation never restarts);
2. `measured_windows` windows of W steps, each giving the Jacobian J = ∂r/∂z (B, P) of the per-bin
   residual vector r (B,) of its locus against the target (`calibration.objective.residuals`) for
   the P free parameters, by **forward-mode** differentiation
   (`jax.jacfwd`: P tangents carried with the primal through the scan, no stored trajectory, so
   no checkpointing is needed; `python -m benchmarks.forward_mode` on the calibration cell,
   W = 1,000, quiet machine: 4.78 s against 1.63 s for a forward window (2.9×), XLA buffers 12.0
   against 10.9 MiB; the reverse-mode gradient of one scalar cost 6–9× a forward window);
3. the residuals are those of the **average of all the iteration's windows** (forward and measured,
   `relaxation_windows` + `measured_windows` of them: their `BinSums` added, `Windows.pooled_locus`),
   on its locus: the bins occupied in that average with a valid γ̇ ≥ γ̇_c in a longer one, the
   running sums S_k = m S_{k−1} + (the iteration's), m = `selection_memory` (default 0.75: about
   four iterations; the flow, which sets where the band is, changes little with the parameters,
   and γ̇ from a short average is noisy). Like the target's, this
   locus is an average over many frames before |τ| is taken; against the measured windows' own
   loci it uses every window's information. Measured on the calibration cell at the target's own
   parameters (`experiments/locus_noise.py`, 176 windows against a target averaged over 2.6 s):
   the mean standardised residual scatters by 0.083 between blocks of 4 windows and by 0.064
   between blocks of 44 (0.053 and 0.035 with the selection of all 176); single windows with
   their own selection stand at −0.068, their γ̇ passing the threshold in bins that do not shear
   (and stand below yield); the norm of a stress averaged over a single window is biased by
   +0.006 only against the average of the same 44 windows;
4. the bins are pooled into G groups by pressure, one per target point (edges at the midpoints
   of the sorted target pressures, `grouped`): each group's mean residual R_g, weighted by its bin
   count n_g, and the mean of the measured windows' Jacobians J_g over the same bins (the
   derivative of a window stands for that of the average: the windows are the average's parts).
   Groups keep their meaning from one iteration to the next (the same stretch of the locus),
   which the regressed Jacobian needs, and average out the noise of single bins;
5. the Jacobian used is the **regressed Jacobian** (`regressed_jacobian`): per group, the slope of
   the iterations' R_g against their z, by least squares over every iteration so far, pulled
   towards the measured windows' J_g by a ridge of weight `jacobian_prior_weight`;
6. the normal equations A = Σ_g n_g J_gᵀJ_g, g = Σ_g n_g J_gᵀ R_g go to the optax
   transformation `gauss_newton(damping)` (the Levenberg–Marquardt step δ = −(A + λ diag A)⁻¹ g),
   chained with `optax.clip_by_global_norm` (`max_step`, in z) and `optax.scale(learning_rate)`;
   z ← z + δ.

**Why a regressed Jacobian.** A window's Jacobian is the response of the *current packing* to the
parameters: the contact forces change at once (friction limits every sliding contact, so its
instantaneous effect on τ is large; adhesion acts only on the contacts in their attractive
branch). The locus in steady shear responds differently, because the packing's structure
adapts over a strain of order one: friction matters less and adhesion more (the paper's μ* moves
little with μ, its cohesion much with kc). On the calibration cell the window's Jacobian alone
sent μ down where the target needed it up, and it is about ten times weaker in kc than the
steady response (docs/calibration.md). The iterations themselves measure the steady response:
each runs at its own z after relaxing. A secant (Broyden) update learnt it from the last step
alone, ΔR/Δz, and as the steps shrank to the size of the noise it divided the noise of R (0.04–0.06
between iterations) by ever smaller steps: on the calibration cell the Gauss–Newton curvature grew
170-fold in six iterations at the target's own parameters, the steps and standard errors shrank
with it, and the loop froze wherever it stood. The regression's slope is that of the whole
explored range, so its noise falls as the loop explores; the windows' Jacobian is the prior, what
the first steps go by and what stands for the directions not explored. The fixed point of the
loop (the relaxed locus matching the target) does not depend on the Jacobian, only the path to
it and the standard errors.

**Why Gauss–Newton.** The misfit is a sum of squares whose Jacobian the forward-mode pass gives
whole: A is the curvature without second derivatives, each step is scaled per parameter and the
kc–μ coupling (a steeper locus with less cohesion fits almost as well) is undone by A⁻¹ instead
of zig-zagging along the valley; A is also what the uncertainty needs.

**Stopping rule.** Each iteration has a standard error se_k of z from its own groups
(σ² A⁻¹, σ² the larger of the bins' own variance, Σr² / (bins − P) where the target has no
standard deviations, else 1, and the scatter of the group means about the linear model at ẑ,
`group_misfit`: the bins of a group move together, so the groups, not the bins, are the samples).
An iteration is *quiet* when |δ_i| ≤ `tolerance` × se_k,i for every free parameter: the step is
inside the noise; the first P iterations never are (before P + 1 responses the regressed Jacobian
is still mostly the windows' prior, whose weakness in kc makes se_k large and every step look
quiet). The loop stops after `patience` quiet iterations in a row, or at
`max_iterations` (then the result is flagged not converged).

**Estimate and uncertainty.** Each iteration's estimate of the optimum is ẑ_k = z_k + δ_k
(before clipping). The result is the mean of ẑ over the last `patience` iterations; its standard
error per parameter is the larger of (a) the Gauss–Newton error of the pooled iterations,
σ² (Σ A)⁻¹ with σ² as above, pooled, and (b) the spread of the ẑ_k, sd/√K. Both are mapped to
kc/k2 and μ by the delta method (dkc = kc dz₀, dμ = μ(1 − μ) dz₁); the kc–μ correlation is that
of (a). Neither sees the noise of the target itself where it has no standard deviations (a
synthetic target is an average over a finite run of the same noisy cell).
"""

from __future__ import annotations

import dataclasses
import math
import time
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax import Array

from jdem.analysis.coarse_graining import BinSums, Kernel, combine, combine_all
from jdem.analysis.locus import fit_parabolic_locus_weighted, locus_bins
from jdem.contact.law import ContactLaw
from jdem.errors import ConfigError
from jdem.forward import WindowResult, WindowSpec, make_window_map, redo_until_fits, window_fields
from jdem.simulate.engine import SimulationState, System
from jdem.simulate.particles import Particles

from calibration.objective import TargetCurve, bin_weights, from_unconstrained, residuals, target_curve, to_unconstrained
from calibration.settings import PARAMETERS, CalibrationSettings
from calibration.targets import Target

# --------------------------------------------------------------------------- the optax step


class GaussNewtonState(NamedTuple):
    """`gauss_newton` keeps nothing between steps."""


def gauss_newton(damping: float) -> optax.GradientTransformationExtraArgs:
    """The Levenberg–Marquardt step as an optax transformation: the gradient g = Jᵀr becomes
    δ = −(A + λ diag A + ε I)⁻¹ g, with the Gauss–Newton matrix A = JᵀJ passed as the extra
    argument `curvature` (P, P) of `update` (ε = 1e-12 tr A keeps a singular A solvable)."""

    def init(params: Array) -> GaussNewtonState:
        del params
        return GaussNewtonState()

    def update(gradient: Array, state: GaussNewtonState, params: Array | None = None, *, curvature: Array, **extra: object):
        del params, extra
        diagonal = jnp.diag(jnp.diag(curvature))
        regular = 1e-12 * jnp.trace(curvature) * jnp.eye(curvature.shape[0])
        return -jnp.linalg.solve(curvature + damping * diagonal + regular, gradient), state

    return optax.GradientTransformationExtraArgs(init, update)


def make_optimizer(settings: CalibrationSettings) -> optax.GradientTransformationExtraArgs:
    """gauss_newton(λ), then clip to `max_step`, then scale by `learning_rate`."""
    return optax.chain(
        gauss_newton(settings.damping),
        optax.clip_by_global_norm(settings.max_step),
        optax.scale(settings.learning_rate),
    )


# --------------------------------------------------------------------------- the compiled windows


@dataclasses.dataclass(frozen=True)
class Problem:
    """What a calibration holds fixed: the cell, the averaging, the target and the law's other constants.

    Attributes:
        spec, kernel: the window and its kernel (`jdem.forward.ring_window_spec`).
        target: the target in the model's units (Pa).
        scale_Pa: σ_b for a target without standard deviations (Pa; None where it has them).
        measured_sd: whether the target's standard deviations were measured (the covariance is then
            σ² = 1 A⁻¹) or assumed (`calibration.objective.with_relative_uncertainty`: scaled by the misfit).
        law: the contact law whose kc and μ are replaced (its k2 converts kc/k2 to kc).
        particles: the cell's particles (N,).
        settings: the loop's settings.
    """

    spec: WindowSpec
    kernel: Kernel
    target: Target
    scale_Pa: float | None
    law: ContactLaw
    particles: Particles
    settings: CalibrationSettings
    measured_sd: bool

    @property
    def elastic_stiffness_N_per_m(self) -> float:
        """k2 (N/m)."""
        return float(self.law.spring.elastic_stiffness_N_per_m)

    def law_at(self, z: Array) -> ContactLaw:
        """The contact law at z (2,): kc = k2 exp z₀, μ = sigmoid z₁."""
        kc_over_k2, mu = from_unconstrained(z)
        return self.law.with_adhesion_and_friction(kc_over_k2 * self.elastic_stiffness_N_per_m, mu)


@jax.tree_util.register_pytree_node_class
@dataclasses.dataclass(frozen=True)
class Measured:
    """A measured window: the Jacobian J (B, P) in the free z of the residuals of every candidate bin (occupied,
    valid γ̇, inside the target's range: weight w (B,) 1, whatever its γ̇), and the window's result."""

    jacobian: Array
    weight: Array
    result: WindowResult

    def tree_flatten(self):
        return (self.jacobian, self.weight, self.result), None

    @classmethod
    def tree_unflatten(cls, _, children):
        return cls(*children)


@dataclasses.dataclass(frozen=True)
class CompiledWindows:
    """The two window functions for one system, compiled ahead of time (`compile_s`: their compile time, s).

    The differentiated window takes the target as an argument (`measured_with_target`); `measured` passes
    it `target`, and `for_target` gives the same programs against another target of as many points.
    """

    forward: Callable[[SimulationState, Array, Particles], WindowResult]
    measured_with_target: Callable[[SimulationState, Array, Particles, TargetCurve], Measured]
    target: TargetCurve
    compile_s: float

    def measured(self, state: SimulationState, z: Array, particles: Particles) -> Measured:
        """The differentiated window (module doc) against `target`."""
        return self.measured_with_target(state, z, particles, self.target)

    def for_target(self, target: TargetCurve) -> CompiledWindows:
        """The same programs against `target` (as many points, standard deviations or not alike)."""
        if (target.count, target.sd_Pa is None) != (self.target.count, self.target.sd_Pa is None):
            raise ValueError(f"a target of {target.count} points for windows compiled for {self.target.count}")
        return dataclasses.replace(self, target=target)


def compile_windows(problem: Problem, system: System, state: SimulationState, z: Array) -> CompiledWindows:
    """`forward(state, z, particles)` and `measured(state, z, particles)` (module doc) for `system`'s capacities."""
    window = make_window_map(system, problem.spec, problem.kernel)
    free = jnp.asarray(problem.settings.free_index)

    def forward(state: SimulationState, z: Array, particles: Particles) -> WindowResult:
        return window(state, problem.law_at(z), particles)

    def measured(state: SimulationState, z: Array, particles: Particles, target: TargetCurve) -> Measured:
        def residual_of(z_free: Array):
            result = window(state, problem.law_at(z.at[free].set(z_free)), particles)
            candidates = locus_bins(result.fields, 0.0)  # every occupied bin with a valid γ̇: selected on the host
            return residuals(candidates, target, problem.scale_Pa), (candidates, result)

        jacobian, (candidates, result) = jax.jacfwd(residual_of, has_aux=True)(z[free])
        return Measured(jacobian, bin_weights(candidates, target, problem.scale_Pa), result)

    started = time.perf_counter()
    arguments = (state, jnp.asarray(z), problem.particles)
    # the target is an argument, not a constant: the program (and the persistent cache's copy of it) serves
    # every target of as many points on this cell, so a calibration against a new target compiles nothing new
    curve = target_curve(problem.target)
    compiled_forward = jax.jit(forward).lower(*arguments).compile()
    compiled_measured = jax.jit(measured).lower(*arguments, curve).compile()
    return CompiledWindows(compiled_forward, compiled_measured, curve, time.perf_counter() - started)


# --------------------------------------------------------------------------- one iteration


@dataclasses.dataclass(frozen=True)
class IterationRecord:
    """One iteration (a row of history.csv).

    Attributes:
        iteration: 1, 2, ...
        kc_over_k2, mu: the parameters the iteration ran at.
        loss: Σ r² / bins over the bins of the average of its windows (the misfit of
            `calibration.objective.locus_misfit`).
        chi_squared: Σ r² over those bins.
        bins: their number.
        curvature_z: A = Σ_g n_g (J + C)_gᵀ(J + C)_g, (P, P) flattened row by row.
        estimate_kc_over_k2, estimate_mu: the parameters at ẑ = z + δ (module doc).
        step_z, standard_error_z: δ and se of the free parameters in z (lists, in `free_parameters` order).
        quiet: whether |δ| <= tolerance × se for every free parameter (never in the first P iterations).
        friction, cohesion_Pa: μ* and c2 of Eq. 5 at p_f fitted to the average's locus.
        time_s: the simulated time at the iteration's end (s).
        particle_steps: particle-steps it ran (all windows).
        forward_equivalent_steps: its cost in forward steps (measured windows weighted by their measured
            cost against a forward window).
        wall_s: its wall time (s), compilation excluded.
        group_chi_squared, group_dof: the scatter of its group means about the linear model at ẑ (`group_misfit`).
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


@dataclasses.dataclass(frozen=True)
class Progress:
    """Where a calibration stands between iterations (what its checkpoint holds).

    Attributes:
        z: (2,) the current parameters in z (numpy float64).
        system: the cell's system (its contact-list capacities may have grown).
        state: the simulation state to continue from.
        optimizer_state: the optax state.
        history: the iterations so far.
        last_locus: (pressure_Pa, shear_stress_Pa), the locus bins of the average of the last iteration's
            windows (Pa; empty before the first iteration).
        responses: the iterations' groups for the regressed Jacobian (None before the first).
        selection_sums: the running sums S_k of the windows that select the locus (module doc, step 3;
            None before the first iteration).
    """

    z: np.ndarray
    system: System
    state: SimulationState
    optimizer_state: optax.OptState
    history: tuple[IterationRecord, ...]
    last_locus: tuple[np.ndarray, np.ndarray] = (np.zeros(0), np.zeros(0))
    responses: ResponseHistory | None = None
    selection_sums: BinSums | None = None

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


def pressure_groups(target: Target) -> np.ndarray:
    """The edges (G − 1,) between the G = P_target groups of bins: the midpoints of the sorted target pressures (Pa)."""
    pressure = np.sort(target.pressure_Pa)
    return 0.5 * (pressure[1:] + pressure[:-1])


class PooledLocus(NamedTuple):
    """The locus of an iteration's average over all its windows, B bins (`Windows.pooled_locus`).

    Attributes:
        residuals: (B,) √w_b r_b against the target (`calibration.objective.residuals`).
        weight: (B,) 1.0 for a candidate bin (occupied, valid γ̇, inside the target's range), else 0.0.
        selected: (B,) bool, on the locus: occupied in the average, with a valid γ̇ ≥ γ̇_c in the running
            average of the flow (`CalibrationSettings.selection_memory`).
        pressure_Pa, shear_stress_Pa: (B,) p and |τ| of every bin (Pa; meaningless where not a candidate).
        friction, cohesion_Pa: () μ* and c2 of Eq. 5 at p_f fitted to the selected bins.
    """

    residuals: Array
    weight: Array
    selected: Array
    pressure_Pa: Array
    shear_stress_Pa: Array
    friction: Array
    cohesion_Pa: Array

    @property
    def used(self) -> np.ndarray:
        """(B,) bool: the bins the iteration compares with the target (candidates on the locus)."""
        return (np.asarray(self.weight) > 0.0) & np.asarray(self.selected)


@dataclasses.dataclass(frozen=True)
class Groups:
    """An iteration's bins pooled into G groups by pressure, one per target point (module doc, step 4).

    Attributes:
        count: (G,) n_g, the average's bins in each group (0 for a group without a measured derivative).
        residual: (G,) R_g, their mean residual.
        jacobian: (G, P) J_g, the mean over the measured windows of the Jacobian of the group's bins.
        chi_squared: Σ r_b² over the average's bins.
        bins: their number.
    """

    count: np.ndarray
    residual: np.ndarray
    jacobian: np.ndarray
    chi_squared: float
    bins: float


def group_means(edges: np.ndarray, locus: PooledLocus) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(n_g (G,), R_g (G,), group of each bin (B,)): the bins of `locus` on its locus counted and their residuals
    averaged per group, split at the pressures `edges` (G − 1,)."""
    used = locus.used
    pressure = np.nan_to_num(np.asarray(locus.pressure_Pa, dtype=np.float64))
    group = np.searchsorted(edges, pressure)
    vector = np.asarray(locus.residuals, dtype=np.float64)
    size = edges.size + 1
    count = np.bincount(group[used], minlength=size).astype(np.float64)
    residual = np.bincount(group[used], vector[used], minlength=size) / np.maximum(count, 1.0)
    return count, residual, group


def grouped(edges: np.ndarray, locus: PooledLocus, measured: list[Measured]) -> Groups:
    """The groups (`Groups`) of the average's bins `locus`, split at the pressures `edges` (G − 1,), with the
    Jacobians of the same bins in the `measured` windows (a bin counts where the window has it as a candidate)."""
    used = locus.used
    count, residual, group = group_means(edges, locus)
    vector = np.asarray(locus.residuals, dtype=np.float64)
    size = edges.size + 1
    parameters = np.asarray(measured[0].jacobian).shape[1]
    jacobian_sum, pairs = np.zeros((size, parameters)), np.zeros(size)
    for window in measured:
        seen = used & (np.asarray(window.weight) > 0.0)
        np.add.at(jacobian_sum, group[seen], np.asarray(window.jacobian, dtype=np.float64)[seen])
        np.add.at(pairs, group[seen], 1.0)
    return Groups(
        count=np.where(pairs > 0.0, count, 0.0),
        residual=residual,
        jacobian=jacobian_sum / np.maximum(pairs, 1.0)[:, None],
        chi_squared=float(vector[used] @ vector[used]),
        bins=float(used.sum()),
    )


def group_misfit(count: np.ndarray, residual: np.ndarray, jacobian: np.ndarray, step: np.ndarray) -> tuple[float, float]:
    """(χ²_G, dof_G): the scatter of the group means about the linear model at ẑ = z + δ, in bin units.

    χ²_G = Σ_g n_g (R_g + J_g δ)² over the G_seen groups with bins, dof_G = G_seen − P. χ²_G / dof_G is
    the variance of one bin's residual that the groups' scatter implies: σ² / n_g is the variance of a
    group's mean. The bins of a group are not independent (the kernel spreads a particle over
    neighbouring bins; the packing's slow rearrangements move whole stretches of the locus), so this
    exceeds the bins' own Σ r² / (bins − P) where the locus is noisy on scales longer than a bin.
    """
    seen = count > 0.0
    predicted = residual + jacobian @ step
    chi_squared = float(np.sum(np.where(seen, count * predicted**2, 0.0)))
    return chi_squared, float(max(int(seen.sum()) - jacobian.shape[1], 0))


@dataclasses.dataclass(frozen=True)
class ResponseHistory:
    """The iterations' responses so far, for the regressed Jacobian: K iterations, G groups, P free parameters.

    Attributes:
        z_free: (K, P) the free parameters each iteration ran at (z).
        residual: (K, G) its group mean residuals R_g.
        count: (K, G) its bins per group n_g (0: the group was not seen).
    """

    z_free: np.ndarray
    residual: np.ndarray
    count: np.ndarray

    @classmethod
    def first(cls, z_free: np.ndarray, residual: np.ndarray, count: np.ndarray) -> "ResponseHistory":
        return cls(np.asarray(z_free, np.float64)[None], np.asarray(residual, np.float64)[None], np.asarray(count, np.float64)[None])

    def appended(self, z_free: np.ndarray, residual: np.ndarray, count: np.ndarray) -> "ResponseHistory":
        """This history with one more iteration."""
        return ResponseHistory(
            np.concatenate([self.z_free, np.asarray(z_free, np.float64)[None]]),
            np.concatenate([self.residual, np.asarray(residual, np.float64)[None]]),
            np.concatenate([self.count, np.asarray(count, np.float64)[None]]),
        )


def regressed_jacobian(window_jacobian: np.ndarray, history: ResponseHistory, prior_weight: float) -> np.ndarray:
    """The steady response J (G, P): per group, the ridge regression of the iterations' R_g on their z (module doc).

    For group g, with ω_k = n_gk / mean n_g over the iterations that saw it (each iteration weighs about 1),
    z̄ and R̄ their ω-weighted means, S_zz = Σ_k ω_k (z_k − z̄)(z_k − z̄)ᵀ and S_zR = Σ_k ω_k (z_k − z̄)(R_gk − R̄):

        J_g = (S_zz + ρ I)⁻¹ (S_zR + ρ J^w_g),

    the least-squares slope pulled towards the measured windows' Jacobian J^w_g with the weight ρ =
    `prior_weight` (z²: the windows' Jacobian counts as much as one iteration √ρ away in z). With one
    iteration, or along directions the iterations have not explored, J_g = J^w_g; a group no iteration
    saw keeps J^w_g. Unlike a secant (Broyden) update, noise in R does not grow as the steps shrink: the
    slope is that of the whole explored range.
    """
    window_jacobian = np.asarray(window_jacobian, np.float64)
    parameters = window_jacobian.shape[1]
    jacobian = window_jacobian.copy()
    for group in range(window_jacobian.shape[0]):
        seen = history.count[:, group] > 0.0
        if not seen.any():
            continue
        weight = history.count[seen, group] / history.count[seen, group].mean()
        z, residual = history.z_free[seen], history.residual[seen, group]
        z_mean = weight @ z / weight.sum()
        residual_mean = weight @ residual / weight.sum()
        spread = (z - z_mean) * weight[:, None]
        scatter = spread.T @ (z - z_mean) + prior_weight * np.eye(parameters)
        jacobian[group] = np.linalg.solve(scatter, spread.T @ (residual - residual_mean) + prior_weight * window_jacobian[group])
    return jacobian


def residual_variance(
    chi_squared: float, bins: float, parameters: int, has_sd: bool, group_chi_squared: float = 0.0, group_dof: float = 0.0
) -> float:
    """σ² of the Gauss–Newton covariance σ² A⁻¹: the larger of the bins' own (1 with measured standard deviations,
    else Σ r² / (bins − P)) and the groups' scatter χ²_G / dof_G (`group_misfit`; 0 without dof)."""
    own = 1.0 if has_sd else chi_squared / max(bins - parameters, 1.0)
    return max(own, group_chi_squared / group_dof if group_dof > 0.0 else 0.0)


def covariance_z(curvature: np.ndarray, variance: float) -> np.ndarray:
    """σ² A⁻¹ (P, P) (pseudo-inverse where A is singular: a parameter the bins do not see gets inf)."""
    try:
        return variance * np.linalg.inv(curvature)
    except np.linalg.LinAlgError:
        return np.full_like(curvature, np.inf)


_COMPILED: dict[tuple, CompiledWindows] = {}
_COMPILED_SIZE = 8


def _compile_key(problem: Problem, system: System) -> tuple:
    """What the compiled windows depend on: the system, the window, the kernel, the target's number of points
    and whether it has standard deviations (not its values: an argument), the scale, the law's constants."""
    target = problem.target
    kernel = (problem.kernel.shape, float(problem.kernel.radial_width_m), float(problem.kernel.height_width_m))
    return (
        system, problem.spec, kernel, target.count, target.shear_stress_sd_Pa is None,
        problem.scale_Pa, repr(problem.law), problem.settings.free_index,
    )


class Windows:
    """The compiled windows of a calibration, recompiled when the capacities grow (`compile_s`: this
    calibration's compile time, s). Compilations are shared, within a process, by calibrations of the
    same problem but for the target's values (a resume, a test, a second target of as many points: the
    target is an argument of the differentiated window, `compile_windows`), the `_COMPILED_SIZE` most
    recent; across processes the persistent compilation cache holds them."""

    def __init__(self, problem: Problem) -> None:
        self.problem = problem
        self.compile_s = 0.0
        spec, kernel = problem.spec, problem.kernel

        def pooled_locus(sums: BinSums, selection_sums: BinSums) -> PooledLocus:
            fields, flow = window_fields(spec, kernel, sums), window_fields(spec, kernel, selection_sums)
            candidates = locus_bins(fields, 0.0)
            selected = (locus_bins(flow, spec.min_strain_rate_per_s).weight > 0.0) & fields.occupied.reshape(-1)
            fit = fit_parabolic_locus_weighted(dataclasses.replace(candidates, weight=selected * candidates.weight), spec.pressure_scale_Pa)
            return PooledLocus(
                residuals(candidates, problem.target, problem.scale_Pa), bin_weights(candidates, problem.target, problem.scale_Pa),
                selected, candidates.pressure_Pa, candidates.shear_stress_Pa, fit.friction, fit.cohesion_Pa,
            )

        self.pooled_locus = jax.jit(pooled_locus)
        self.target = target_curve(problem.target)

    def for_system(self, system: System, state: SimulationState, z: Array) -> CompiledWindows:
        key = _compile_key(self.problem, system)
        if key not in _COMPILED:
            if len(_COMPILED) >= _COMPILED_SIZE:
                del _COMPILED[next(iter(_COMPILED))]
            _COMPILED[key] = compile_windows(self.problem, system, state, z)
            self.compile_s += _COMPILED[key].compile_s
        return _COMPILED[key].for_target(self.target)

    def evaluated(self, kind: str, z: Array, timings: dict[str, float]) -> Callable[[System, SimulationState], object]:
        """`evaluate(system, state)` for `redo_until_fits`: the `kind` ("forward" or "measured") window at z, its
        wall time (compilation excluded) added to `timings[kind]`."""
        particles = self.problem.particles

        def evaluate(grown: System, start: SimulationState):
            function = getattr(self.for_system(grown, start, z), kind)
            begun = time.perf_counter()
            output = jax.block_until_ready(function(start, z, particles))
            timings[kind] += time.perf_counter() - begun
            return output

        return evaluate


def forward_windows(
    windows: Windows, system: System, state: SimulationState, z: Array, count: int, timings: dict[str, float]
) -> tuple[System, SimulationState, list[BinSums]]:
    """`count` forward windows at z, each continuing the last: the (possibly grown) system, the end state and the
    windows' sums."""
    sums: list[BinSums] = []
    for _ in range(count):
        system, result = redo_until_fits(
            system, state, windows.problem.particles, windows.evaluated("forward", z, timings), lambda r: r,
            windows.problem.settings.window_steps,
        )
        state = result.state
        sums.append(result.sums)
    return system, state, sums


def selected_sums(settings: CalibrationSettings, previous: BinSums | None, pooled: BinSums) -> BinSums:
    """The running sums S_k = m S_{k−1} + (the iteration's) that select the locus (module doc, step 3)."""
    if previous is None:
        return pooled
    memory = settings.selection_memory
    return combine(jax.tree.map(lambda leaf: memory * leaf, previous), pooled)


def profile_misfit(problem: Problem, windows: Windows, progress: Progress, z: np.ndarray, count: int, variance: float) -> float:
    """χ² = Σ_g n_g R_g² / σ² of `count` forward windows at the full z (2,) continuing `progress`'s state (which
    is left as it is: the windows branch off it), the locus selected as the next iteration would
    (`identifiability.profile`)."""
    timings = {"forward": 0.0, "measured": 0.0}
    _, _, sums = forward_windows(windows, progress.system, progress.state, jnp.asarray(z), count, timings)
    pooled = combine_all(sums)
    locus = windows.pooled_locus(pooled, selected_sums(problem.settings, progress.selection_sums, pooled))
    group_count, residual, _ = group_means(pressure_groups(problem.target), locus)
    return float(np.sum(group_count * residual**2)) / variance


def iterate(problem: Problem, windows: Windows, progress: Progress, optimizer: optax.GradientTransformationExtraArgs) -> Progress:
    """One iteration (module doc) from `progress`; returns the progress after it."""
    settings = problem.settings
    particles = problem.particles
    steps = settings.window_steps
    z = jnp.asarray(progress.z)
    system, state = progress.system, progress.state
    free = list(settings.free_index)
    started = time.perf_counter()

    timings = {"forward": 0.0, "measured": 0.0}
    compile_before = windows.compile_s
    system, state, window_sums = forward_windows(windows, system, state, z, settings.relaxation_windows, timings)
    measured_windows: list[Measured] = []
    for _ in range(settings.measured_windows):
        system, measured = redo_until_fits(system, state, particles, windows.evaluated("measured", z, timings), lambda m: m.result, steps)
        state = measured.result.state
        window_sums.append(measured.result.sums)
        measured_windows.append(measured)
    pooled = combine_all(window_sums)
    selection_sums = selected_sums(settings, progress.selection_sums, pooled)
    locus = windows.pooled_locus(pooled, selection_sums)  # the locus of the iteration's whole average (module doc)
    groups = grouped(pressure_groups(problem.target), locus, measured_windows)

    count, residual = groups.count, groups.residual
    z_here = progress.z[free]
    responses = (
        ResponseHistory.first(z_here, residual, count) if progress.responses is None else progress.responses.appended(z_here, residual, count)
    )
    jacobian = np.where(count[:, None] > 0.0, regressed_jacobian(groups.jacobian, responses, settings.jacobian_prior_weight), 0.0)
    curvature = jacobian.T @ (count[:, None] * jacobian)
    gradient = jacobian.T @ (count * residual)
    z_free = jnp.asarray(z_here)
    direction, _ = gauss_newton(settings.damping).update(
        jnp.asarray(gradient), GaussNewtonState(), z_free, curvature=jnp.asarray(curvature)
    )
    updates, optimizer_state = optimizer.update(
        jnp.asarray(gradient), progress.optimizer_state, z_free, curvature=jnp.asarray(curvature)
    )
    direction = np.asarray(direction)
    group_chi_squared, group_dof = group_misfit(count, residual, jacobian, direction)
    variance = residual_variance(groups.chi_squared, groups.bins, len(free), problem.measured_sd, group_chi_squared, group_dof)
    standard_error = np.sqrt(np.abs(np.diag(covariance_z(curvature, variance))))
    estimate = progress.z.copy()
    estimate[free] += direction
    new_z = progress.z.copy()
    new_z[free] = np.asarray(optax.apply_updates(z_free, updates))
    quiet = is_quiet(direction, standard_error, settings.tolerance, len(responses.z_free))
    kc_over_k2, mu = (float(value) for value in from_unconstrained(jnp.asarray(progress.z)))
    estimate_kc, estimate_mu = (float(value) for value in from_unconstrained(jnp.asarray(estimate)))
    forward_per_window = timings["forward"] / settings.relaxation_windows
    measured_cost = timings["measured"] / settings.measured_windows / forward_per_window if forward_per_window > 0 else math.nan
    particle_count = int(particles.radius_m.shape[0])
    record = IterationRecord(
        iteration=progress.iteration + 1,
        kc_over_k2=kc_over_k2,
        mu=mu,
        loss=groups.chi_squared / groups.bins if groups.bins > 0 else math.nan,
        chi_squared=groups.chi_squared,
        bins=groups.bins,
        curvature_z=tuple(float(value) for value in curvature.ravel()),
        estimate_kc_over_k2=estimate_kc,
        estimate_mu=estimate_mu,
        step_z=tuple(float(value) for value in direction),
        standard_error_z=tuple(float(value) for value in standard_error),
        quiet=quiet,
        friction=float(locus.friction),
        cohesion_Pa=float(locus.cohesion_Pa),
        time_s=float(state.time_s),
        particle_steps=particle_count * steps * (settings.relaxation_windows + settings.measured_windows),
        forward_equivalent_steps=steps * (settings.relaxation_windows + settings.measured_windows * measured_cost),
        wall_s=time.perf_counter() - started - (windows.compile_s - compile_before),
        group_chi_squared=group_chi_squared,
        group_dof=group_dof,
    )
    selected = np.asarray(locus.selected)
    last_locus = (np.asarray(locus.pressure_Pa)[selected], np.abs(np.asarray(locus.shear_stress_Pa)[selected]))
    return Progress(new_z, system, state, optimizer_state, progress.history + (record,), last_locus, responses, selection_sums)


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
    profile (`calibration.identifiability.with_profile`; NaN before the profile is computed). The standard
    error is the largest of them."""

    value: float
    standard_error: float
    gauss_newton_error: float
    spread_error: float
    profile_error: float = math.nan


@dataclasses.dataclass(frozen=True)
class CalibrationEstimate:
    """The result of a calibration (module doc: the mean of the last `patience` estimates ẑ).

    Attributes:
        parameters: {"kc": kc/k2, "mu": μ} for every parameter (a fixed one has zero errors).
        correlation: the kc–μ correlation of the pooled Gauss–Newton covariance (NaN with one free parameter).
        iterations_averaged: K.
        converged: whether the stopping rule was met (else `max_iterations` ended the loop).
        information_z: F = (Σ A) / σ² (P, P) of the pooled iterations in the free z: the Gauss–Newton error's
            inverse covariance (`calibration.identifiability`).
        variance: σ², one bin's residual variance of the pooled iterations (`residual_variance`).
        centre_z: (2,) the mean ẑ, the estimate in z.
    """

    parameters: dict[str, ParameterEstimate]
    correlation: float
    iterations_averaged: int
    converged: bool
    information_z: np.ndarray
    variance: float
    centre_z: np.ndarray


def estimate(settings: CalibrationSettings, history: tuple[IterationRecord, ...], has_sd: bool) -> CalibrationEstimate:
    """The estimate from the last `patience` iterations of `history` (at least one)."""
    if not history:
        raise ConfigError("history", "empty", "at least one iteration")
    last = history[-settings.patience:]
    free = list(settings.free_index)
    size = len(free)
    z_hat = np.array([np.asarray(to_z(record.estimate_kc_over_k2, record.estimate_mu)) for record in last])
    mean = z_hat.mean(axis=0)
    curvature = sum(np.reshape(record.curvature_z, (size, size)) for record in last)
    chi_squared = sum(record.chi_squared for record in last)
    bins = sum(record.bins for record in last)
    group_chi_squared = sum(record.group_chi_squared for record in last)
    group_dof = sum(record.group_dof for record in last)
    variance = residual_variance(chi_squared, bins, size, has_sd, group_chi_squared, group_dof)
    covariance = covariance_z(curvature, variance)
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
    return CalibrationEstimate(parameters, correlation, len(last), converged, curvature / variance, variance, mean)


def with_profile_errors(result: CalibrationEstimate, profile_errors: dict[str, float]) -> CalibrationEstimate:
    """`result` with each fitted parameter's `profile_error` from `profile_errors` (name -> error; a fixed parameter
    gets 0) and its standard error the largest of its parts."""
    parameters = {}
    for name, parameter in result.parameters.items():
        error = profile_errors.get(name, 0.0)
        parameters[name] = dataclasses.replace(parameter, profile_error=error, standard_error=max(parameter.standard_error, error))
    return dataclasses.replace(result, parameters=parameters)


def to_z(kc_over_k2: float, mu: float) -> np.ndarray:
    """`to_unconstrained` on the host, as a numpy (2,) float64 array."""
    return np.asarray(to_unconstrained(kc_over_k2, mu), dtype=np.float64)
