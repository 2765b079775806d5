"""The calibration loop: damped Gauss–Newton steps in (log kc/k2, logit μ) through windows of the forward map.

The locus part of one **iteration** at parameters z (`calibration.objective.to_unconstrained`):

1. `relaxation_windows` windows of W steps run forward only (`jdem.forward`), so that the packing,
   which carries the previous parameters' structure, relaxes towards the current ones (each
   window continues the state of the last: the simulation never restarts), in float64 or, with
   `forward_precision = "float32"`, in float32 (the state cast in and back);
2. `measured_windows` windows of W steps, each giving the Jacobian J = ∂r/∂z (B, P) of the per-bin
   residual vector r (B,) of its locus against the target (`calibration.objective.residuals`) for
   the P free parameters, by **forward-mode** differentiation
   (`jax.jacfwd`: P tangents carried with the primal through the scan, no stored trajectory, so
   no checkpointing is needed; the contacts' tangents on the native kernels' tangent passes;
   `python -m benchmarks.forward_mode` on the calibration cell, W = 1,000: 0.48–0.59 s against
   0.11–0.16 s for a forward window, docs/performance.md; the reverse-mode gradient of one scalar cost 6–9× a
   forward window);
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

The stopping rule, the estimate and its errors, and the joint iteration over several targets are
`calibration.loop`'s.
"""

from __future__ import annotations

import dataclasses
import time
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax import Array

from jdem.analysis.coarse_graining import BinSums, Kernel, combine
from jdem.analysis.locus import fit_parabolic_locus_weighted, locus_bins
from jdem.contact.law import ContactLaw
from jdem.forward import WindowResult, WindowSpec, make_window_map, redo_until_fits, window_fields
from jdem.pytree import with_floats_as
from jdem.simulate.engine import SimulationState, System, with_float_type
from jdem.simulate.particles import Particles

from calibration.objective import TargetCurve, bin_weights, from_unconstrained, residuals, target_curve
from calibration.settings import CalibrationSettings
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
    forward_type = jnp.dtype(problem.settings.forward_precision)

    def forward(state: SimulationState, z: Array, particles: Particles) -> WindowResult:
        if forward_type == jnp.float64:
            return window(state, problem.law_at(z), particles)
        # as a run of that precision: the state, the law and the particles in it; the result back in float64
        result = window(with_float_type(state, forward_type), with_floats_as(problem.law_at(z), forward_type),
                        with_floats_as(particles, forward_type))
        return with_floats_as(result, jnp.float64)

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
    and whether it has standard deviations (not its values: an argument), the scale, the law's constants, the
    free parameters and the forward windows' precision."""
    target = problem.target
    kernel = (problem.kernel.shape, float(problem.kernel.radial_width_m), float(problem.kernel.height_width_m))
    return (
        system, problem.spec, kernel, target.count, target.shear_stress_sd_Pa is None,
        problem.scale_Pa, repr(problem.law), problem.settings.free_index, problem.settings.forward_precision,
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
