"""The tester's part of a calibration: yield loci and bulk densities simulated on the shear tester's cell.

The targets of kind yield locus and bulk density (`calibration.tester_targets`) are simulated on one tester
cell (a `shear_tester` config, e.g. `experiments/shear_tester.toml`), at the targets' own stresses: one
**pre-shear cell** per pre-shear (or consolidation) stress σ_pre,k (stresses within `PRESHEAR_GROUPING` of
each other share one). Each runs, at every iteration, a sample consolidated and pre-sheared at σ_pre,k: a
new one from the fill ("fresh"), or the previous iteration's carried on, as the locus cell's is ("carried").

**The start** (`start_cells`): each cell is consolidated and pre-sheared at the start parameters by the
tester config's own program rules (`jdem.scenarios.shear_tester.phase_is_done`: at least
`preshear_min_duration_s`, until τ(t) is steady or `preshear_max_duration_s`).

**One iteration at z** (`iterate_tester`), for each cell:

1. the sample at z, by the cell's history (`TESTER_HISTORIES`):
   - "fresh" (the default): a new sample from the fill, consolidated and pre-sheared at z by the program's
     rules, as `jdem shear-test` makes the sample of a target; after the window (2.) the tester's whole
     program goes on, as it does for the target: each yield point's relax, unload and shear to failure,
     then the next pre-shear. Every quantity then has the target's own history, whatever z the earlier
     iterations ran at (a sample dilates from one pre-shear to the next: its ρ_b and τ_pre drift over
     the program); τ_pre and ρ_b are the means over the pre-shears (each over its last steady window,
     `[program] steady_window_s`, the first with the window), as the tester's are;
   - "carried": `tester_relaxation_s` more pre-shear of the previous iteration's sample (the trough
     turning, the servo at σ_pre,k), forward, so that it relaxes towards z. Cheaper, but the sample keeps
     a memory of every earlier iteration's parameters, which biases the fixed combination
     (docs/calibration.md);
2. one differentiated window of `tester_measured_steps` steps of the same pre-shear: `jax.jacfwd` of its
   mean τ and its end height h (ρ_b = m/(A h)) with respect to the free z, on the native kernels' tangent
   passes where they apply (`jdem.simulate.pair_pass`; the window's tangents at fixed structure: a prior for the regression, not the steady response,
   docs/shear_tester.md);
3. τ_pre and ρ_b of the model: the means over the iteration's pre-shear chunks and the window ("fresh":
   over the pre-shears, as in 1.);
4. each yield point σ_sh,j of the cell ("carried": a branch off the pre-sheared state; "fresh": in the
   program's order) runs the program's relax (the trough turning back until τ ≤ 0), unload (the servo
   at σ_sh,j, at rest) and shear to failure (until τ is past its peak); τ_sh is the largest running mean
   of τ over `peak_window_s`, as `jdem shear-test` measures it (`jdem.analysis.tester_record.peak_window`). Forward only: a branch has no
   window prior, and its slope comes from the regression over the iterations alone.

The residual of each response is (model − target)/error (`TesterResponse`); each counts as one group of
the regressed Jacobian (`calibration.regression.regressed_jacobian`), the pre-shear's τ and ρ_b pulled
towards their window's tangents, the yield points towards nothing (prior weight 0).
"""

from __future__ import annotations

import dataclasses
import math
import time
from typing import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from jdem.analysis.tester_record import peak_window
from jdem.contact.law import ContactLaw
from jdem.errors import SimulationError
from jdem.forward import LidWindowResult, make_lid_window_map, redo_until_fits
from jdem.pytree import replace
from jdem.runs.shear_test import state_template
from jdem.scenarios import shear_tester
from jdem.scenarios.shear_tester import Phase, ShearTester, ShearTesterConfig, chunks_lasting
from jdem.simulate.engine import SimulationState, System, grow_until_fits, initialize, run_chunk

from calibration.objective import from_unconstrained
from calibration.settings import TESTER_HISTORIES
from calibration.start import other_fill
from calibration.tester_targets import PRESHEAR_GROUPING, DensityTarget, YieldLocusTarget

Log = Callable[[str], None]


@dataclasses.dataclass(frozen=True)
class TesterResponse:
    """One simulated quantity of the tester and its target value.

    Attributes:
        target: the index of its target among the calibration's targets.
        cell: the index of its pre-shear cell.
        quantity: "preshear_shear" (τ_pre), "yield_shear" (τ_sh) or "bulk_density" (ρ_b).
        normal_Pa: the normal stress it is measured at (σ_pre, or σ_sh for a yield point) (Pa).
        value, error: the target's value and its standard error (Pa, or kg/m³ for ρ_b).
        label: for people, e.g. "τ_sh at 120 Pa after 300 Pa".
    """

    target: int
    cell: int
    quantity: str
    normal_Pa: float
    value: float
    error: float
    label: str


def preshear_stresses(stresses_Pa: Sequence[float]) -> tuple[float, ...]:
    """The distinct pre-shear stresses of `stresses_Pa`: ascending, one per run of stresses within
    `PRESHEAR_GROUPING` of the run's smallest (the cell's stress is that smallest)."""
    cells: list[float] = []
    for stress in sorted(stresses_Pa):
        if not cells or stress > (1.0 + PRESHEAR_GROUPING) * cells[-1]:
            cells.append(float(stress))
    return tuple(cells)


def cell_of(cells: Sequence[float], stress_Pa: float) -> int:
    """The index of the pre-shear cell of `stress_Pa` in `cells` (`preshear_stresses`)."""
    return max(index for index, cell in enumerate(cells) if stress_Pa >= cell * (1.0 - 1e-12))


def tester_responses(targets: Sequence[tuple[int, YieldLocusTarget | DensityTarget]]) -> tuple[tuple[float, ...], tuple[TesterResponse, ...]]:
    """The pre-shear cells' stresses and every response of the (index, target) pairs `targets` (with errors)."""
    stresses = []
    for _, target in targets:
        stresses += [p.normal_Pa for p in target.preshears] if isinstance(target, YieldLocusTarget) else list(target.normal_Pa)
    cells = preshear_stresses(stresses)
    responses: list[TesterResponse] = []
    for index, target in targets:
        if isinstance(target, YieldLocusTarget):
            for preshear in target.preshears:
                cell = cell_of(cells, preshear.normal_Pa)
                at = f"{preshear.normal_Pa:.4g} Pa"
                responses.append(TesterResponse(index, cell, "preshear_shear", preshear.normal_Pa, preshear.shear_Pa,
                                                _stated(preshear.shear_error_Pa), f"τ_pre at {at}"))
                for normal, shear, error in zip(preshear.yield_normal_Pa, preshear.yield_shear_Pa, preshear.yield_shear_error_Pa):
                    responses.append(TesterResponse(index, cell, "yield_shear", float(normal), float(shear), float(error),
                                                    f"τ_sh at {normal:.4g} Pa after {at}"))
                if preshear.bulk_density_kg_per_m3 is not None:
                    responses.append(TesterResponse(index, cell, "bulk_density", preshear.normal_Pa, preshear.bulk_density_kg_per_m3,
                                                    _stated(preshear.bulk_density_error_kg_per_m3), f"ρ_b at {at}"))
        else:
            for normal, density, error in zip(target.normal_Pa, target.bulk_density_kg_per_m3, target.bulk_density_error_kg_per_m3):
                responses.append(TesterResponse(index, cell_of(cells, float(normal)), "bulk_density", float(normal), float(density),
                                                float(error), f"ρ_b at {normal:.4g} Pa"))
    return cells, tuple(responses)


def _stated(error: float | None) -> float:
    if error is None:
        raise ValueError("a tester target without errors: give it stated ones first (tester_targets.with_relative_errors)")
    return float(error)


@dataclasses.dataclass(frozen=True)
class TesterProblem:
    """What the tester's part of a calibration holds fixed.

    Attributes:
        tester: the built tester (its system, particles, the law whose kc and μ are replaced): the sample
            this problem runs, one of `samples`.
        config: the tester's config (its program's durations and rules; its stresses are the targets').
        cells: the pre-shear cells' stresses σ_pre,k (Pa).
        responses: the simulated quantities and their targets.
        yield_points: per cell, the σ_sh (Pa) of its yield points, in the order of `responses`.
        relaxation_chunks: pre-shear chunks per iteration before the differentiated window ("carried").
        measured_steps: the differentiated window's steps.
        history: "fresh" or "carried", the samples' history (module doc).
        samples: the testers of the fills a fresh sample is taken from in turn (`sample`): the config's
            `run.seed`, then the next seeds; `(tester,)` for one.
    """

    tester: ShearTester
    config: ShearTesterConfig
    cells: tuple[float, ...]
    responses: tuple[TesterResponse, ...]
    relaxation_chunks: int
    measured_steps: int
    history: str = "fresh"
    samples: tuple[ShearTester, ...] = ()

    def sample(self, iteration: int) -> "TesterProblem":
        """This problem on the fill of iteration `iteration` (the fills in turn; the first without others)."""
        fills = self.samples or (self.tester,)
        return dataclasses.replace(self, tester=fills[iteration % len(fills)])

    @property
    def steps_per_chunk(self) -> int:
        return self.config.run.steps_per_chunk

    @property
    def chunk_s(self) -> float:
        return self.steps_per_chunk * self.tester.time_step_s

    def law_at(self, z: Array) -> ContactLaw:
        """The contact law at z (2,): kc = k2 exp z₀, μ = sigmoid z₁."""
        kc_over_k2, mu = from_unconstrained(z)
        return self.tester.law.with_adhesion_and_friction(kc_over_k2 * self.tester.law.spring.elastic_stiffness_N_per_m, mu)

    @property
    def system_template(self) -> System:
        """The tester's system as built (a resumed cell takes its capacities from the checkpoint)."""
        return self.tester.system

    def state_template(self) -> SimulationState:
        """The structure and dtypes of a cell's state (`jdem.runs.shear_test.state_template`: nothing is computed)."""
        return state_template(self.tester)

    def yield_points(self, cell: int) -> int:
        """The yield points of cell `cell`."""
        return sum(1 for r in self.responses if r.cell == cell and r.quantity == "yield_shear")

    def test_particle_steps(self, start_particle_steps: Sequence[int]) -> int:
        """The forward run of the tester's targets, the unit of their cost: what `jdem shear-test` would take at each
        cell's stress, a consolidation and a pre-shear (the start's, `start_particle_steps` per cell) before every
        yield point (at least one), the short shears to failure left out."""
        return int(sum(steps * max(1, self.yield_points(cell)) for cell, steps in enumerate(start_particle_steps)))

    def program(self, cell: int) -> tuple[Phase, ...]:
        """The phases of cell `cell`'s program: consolidate, then (pre-shear, relax, unload, shear) per yield point
        (a cell without yield points: consolidate and one pre-shear)."""
        points = [r.normal_Pa for r in self.responses if r.cell == cell and r.quantity == "yield_shear"]
        program = dataclasses.replace(self.config.program, preshear_stress_Pa=self.cells[cell], shear_stresses_Pa=tuple(points) or (0.5 * self.cells[cell],))
        phases = shear_tester.load_program(program, self.chunk_s)
        return phases if points else phases[:2]


def tester_problem(
    config: ShearTesterConfig, targets: Sequence[tuple[int, YieldLocusTarget | DensityTarget]], relaxation_s: float,
    measured_steps: int, show_progress: bool, history: str = "fresh", samples: int = 1,
) -> TesterProblem:
    """The tester's part of a calibration of the (index, target) pairs `targets` on the tester of `config`, its
    samples' history `history` (one of `TESTER_HISTORIES`, module doc), fresh samples taken in turn from the
    fills of `samples` seeds (the config's `run.seed` and the next ones; each filled once, then cached)."""
    if history not in TESTER_HISTORIES:
        raise ValueError(f"tester history {history!r}: one of {', '.join(TESTER_HISTORIES)}")
    if samples < 1 or (samples > 1 and history != "fresh"):
        raise ValueError(f"tester samples {samples}: at least 1, and more only with the fresh history")
    fills = (shear_tester.build(config, show_progress),) + tuple(
        shear_tester.build(other_fill(config, config.run.seed + k), show_progress) for k in range(1, samples)
    )
    tester = fills[0]
    cells, responses = tester_responses(targets)
    chunk_s = config.run.steps_per_chunk * tester.time_step_s
    return TesterProblem(tester, config, cells, responses, chunks_lasting(relaxation_s, chunk_s), measured_steps, history, fills)


@dataclasses.dataclass(frozen=True)
class TesterCell:
    """A pre-shear cell between iterations: its (possibly grown) system and its state."""

    system: System
    state: SimulationState


@dataclasses.dataclass(frozen=True)
class TesterProgress:
    """The tester's part of a calibration's progress.

    Attributes:
        cells: the pre-shear cells, in the order of `TesterProblem.cells`.
        model_values: (R,) the model's value of every response in the last iteration (NaN before the first).
    """

    cells: tuple[TesterCell, ...]
    model_values: np.ndarray


@dataclasses.dataclass
class ChunkRows:
    """The rows of the chunks run so far: σ and τ on the lid (Pa), ρ_b at each chunk's end (kg/m³)."""

    normal_Pa: list[float] = dataclasses.field(default_factory=list)
    shear_Pa: list[float] = dataclasses.field(default_factory=list)
    bulk_density_kg_per_m3: list[float] = dataclasses.field(default_factory=list)


def _chunk(tester: ShearTester, system: System, state: SimulationState, law: ContactLaw, phase: Phase, steps: int, rows: ChunkRows):
    particles = tester.particles_turning(phase.rotation_direction)
    state = replace(state, lid=tester.lid_state(phase))
    system, state, _, diagnostics = run_chunk(system, state, law, particles, steps)
    rows.normal_Pa.append(tester.normal_stress_Pa(np.asarray(diagnostics.lid_force_N)))
    rows.shear_Pa.append(tester.shear_stress_Pa(float(diagnostics.lid_axial_torque_Nm)))
    rows.bulk_density_kg_per_m3.append(tester.bulk_density_kg_per_m3(tester.lid_height_m(np.asarray(state.motion.position_m))))
    return system, state


def run_phase(problem: TesterProblem, system: System, state: SimulationState, law: ContactLaw, phase: Phase) -> tuple[System, SimulationState, ChunkRows]:
    """`phase` from `state` to its end by the program's rule (`shear_tester.phase_is_done`)."""
    rows = ChunkRows()
    while True:
        system, state = _chunk(problem.tester, system, state, law, phase, problem.steps_per_chunk, rows)
        if shear_tester.phase_is_done(phase, np.asarray(rows.shear_Pa), problem.config.program, problem.chunk_s):
            return system, state, rows


def fresh_sample(problem: TesterProblem, template: System, law: ContactLaw, cell: int) -> tuple[System, SimulationState, ChunkRows]:
    """A new sample of cell `cell` from the fill of `problem.tester`: consolidated and pre-sheared at `law` by the
    program's rules (`shear_tester.phase_is_done`), its contact lists at least `template`'s sizes; with the
    pre-shear's rows."""
    tester = problem.tester
    consolidate, preshear = problem.program(cell)[:2]
    position = jnp.asarray(tester.initial_position_m, tester.dtype)

    def initialized(system: System) -> SimulationState:
        return initialize(system, law, tester.particles, position, dtype=tester.dtype, lid=tester.lid_state(consolidate))

    sizes = template.contact_list
    own = tester.system.contact_list
    grown = dataclasses.replace(own, pair_capacity=max(own.pair_capacity, sizes.pair_capacity), cell_capacity=max(own.cell_capacity, sizes.cell_capacity))
    system, state = grow_until_fits(dataclasses.replace(tester.system, contact_list=grown), initialized)
    system, state, _ = run_phase(problem, system, state, law, consolidate)
    return run_phase(problem, system, state, law, preshear)


def start_cells(problem: TesterProblem, z: np.ndarray, log: Log) -> tuple[TesterProgress, tuple[int, ...]]:
    """Every cell consolidated and pre-sheared at z (module doc), and the particle-steps each took."""
    law = problem.law_at(jnp.asarray(z))
    cells, steps = [], []
    for index, stress in enumerate(problem.cells):
        system, state, rows = fresh_sample(problem, problem.tester.system, law, index)
        log(f"tester start: pre-shear at {stress:.4g} Pa for {len(rows.shear_Pa) * problem.chunk_s:.3g} s, τ = {np.mean(rows.shear_Pa[-10:]):.4g} Pa")
        cells.append(TesterCell(system, state))
        steps.append(int(state.step) * problem.tester.particles.count)
    return TesterProgress(tuple(cells), np.full(len(problem.responses), math.nan)), tuple(steps)


@dataclasses.dataclass(frozen=True)
class TesterIteration:
    """The tester's part of one iteration.

    Attributes:
        model_values: (R,) each response's simulated value.
        residual: (R,) (model − target)/error.
        window_jacobian: (R, P) the window's tangents of the residuals (0 for a yield point).
        prior_weight: (R,) 1 where the window gives a prior (τ_pre, ρ_b), 0 for a yield point.
        particle_steps: what the iteration ran.
        forward_equivalent_steps: its cost in forward steps of the tester (the window weighted by its cost).
        wall_s: its wall time (s).
    """

    model_values: np.ndarray
    residual: np.ndarray
    window_jacobian: np.ndarray
    prior_weight: np.ndarray
    particle_steps: int
    forward_equivalent_steps: float
    wall_s: float


class TesterWindows:
    """The tester's differentiated window, compiled per system (its capacities) and kept."""

    def __init__(self, problem: TesterProblem, free_index: Sequence[int]) -> None:
        self.problem = problem
        self.free = jnp.asarray(tuple(free_index))
        self.compiled: dict[System, Callable] = {}
        self.compile_s = 0.0

    def window(self, system: System, state: SimulationState, z: Array, particles) -> Callable:
        """(state, z, particles) -> (τ and h (2,), their Jacobian (2, P), the window's result) for `system`, compiled
        ahead of time on first use (its time in `compile_s`, not in the iteration's)."""
        if system not in self.compiled:
            problem = self.problem
            window = make_lid_window_map(system, problem.measured_steps)
            moment = problem.tester.shear_area_moment_m3
            free = self.free

            def measured(state: SimulationState, z: Array, particles) -> tuple[Array, Array, LidWindowResult]:
                def outputs(z_free: Array):
                    result = window(state, problem.law_at(z.at[free].set(z_free)), particles)
                    values = jnp.stack([result.lid_axial_torque_Nm / moment, result.lid_height_m])
                    return values, (values, result)

                jacobian, (values, result) = jax.jacfwd(outputs, has_aux=True)(z[free])
                return values, jacobian, result

            started = time.perf_counter()
            self.compiled[system] = jax.jit(measured).lower(state, z, particles).compile()
            self.compile_s += time.perf_counter() - started
        return self.compiled[system]


def _window_means(tester: ShearTester, rows: ChunkRows, window_values: np.ndarray, weight: float) -> tuple[float, float]:
    """τ (Pa) and ρ_b (kg/m³) over the pre-shear chunks `rows` and the window (its τ and end height
    `window_values`), the window weighted as `weight` chunks."""
    chunks = len(rows.shear_Pa)
    shear = (np.sum(rows.shear_Pa) + weight * window_values[0]) / (chunks + weight)
    density = (np.sum(rows.bulk_density_kg_per_m3) + weight * tester.bulk_density_kg_per_m3(float(window_values[1]))) / (chunks + weight)
    return float(shear), float(density)


def shear_to_failure(
    problem: TesterProblem, system: System, state: SimulationState, law: ContactLaw, branch: Sequence[Phase],
) -> tuple[System, SimulationState, ChunkRows, slice]:
    """A yield point's phases `branch` (relax, unload, shear to failure) from `state`: the end, the shear's rows
    and their peak window (the `peak_window_s` of largest mean τ, `jdem.analysis.tester_record.peak_window`)."""
    for phase in branch:
        system, state, rows = run_phase(problem, system, state, law, phase)
    peak_rows = chunks_lasting(problem.config.program.peak_window_s, problem.chunk_s)
    return system, state, rows, peak_window(np.asarray(rows.shear_Pa), peak_rows)


def _rest_of_program(
    problem: TesterProblem, system: System, state: SimulationState, law: ContactLaw, phases: Sequence[Phase],
) -> tuple[System, SimulationState, list[float], list[tuple[float, float]]]:
    """After the first pre-shear: each yield point's relax, unload and shear to failure, and between them the next
    pre-shear, as `jdem shear-test` runs them; τ_sh of each yield point (its peak window's mean) and (τ, ρ_b) of
    each later pre-shear (over its last steady window)."""
    steady = chunks_lasting(problem.config.program.steady_window_s, problem.chunk_s)
    yield_shears, preshear_means = [], []
    for start in range(2, len(phases), 4):
        system, state, rows, peak = shear_to_failure(problem, system, state, law, phases[start : start + 3])
        yield_shears.append(float(np.mean(np.asarray(rows.shear_Pa)[peak])))
        if start + 3 < len(phases):
            system, state, rows = run_phase(problem, system, state, law, phases[start + 3])
            preshear_means.append((float(np.mean(rows.shear_Pa[-steady:])), float(np.mean(rows.bulk_density_kg_per_m3[-steady:]))))
    return system, state, yield_shears, preshear_means


def iterate_tester(
    problem: TesterProblem, windows: TesterWindows, progress: TesterProgress, z: np.ndarray, with_tangents: bool = True,
    iteration: int = 0,
) -> tuple[TesterIteration, TesterProgress]:
    """The tester's part of iteration `iteration` at the full z (2,) (module doc; a fresh sample from the fill
    `problem.sample(iteration)`); `with_tangents=False` runs the window's steps as a forward chunk instead (its
    Jacobian rows 0: a misfit without derivatives, `calibration.loop.misfit_at`)."""
    started = time.perf_counter()
    if problem.history == "fresh":
        problem = problem.sample(iteration)
    compile_before = windows.compile_s
    tester = problem.tester
    law = problem.law_at(jnp.asarray(z))
    responses = problem.responses
    parameters = int(windows.free.size)
    values = np.full(len(responses), math.nan)
    jacobian = np.zeros((len(responses), parameters))
    steps, window_s, forward_s, forward_chunks = 0, 0.0, 0.0, 0
    cells = []
    for index, cell in enumerate(problem.cells):
        phases = problem.program(index)
        preshear = phases[1]
        system, state = progress.cells[index].system, progress.cells[index].state
        begun = time.perf_counter()
        if problem.history == "fresh":
            start_step = 0
            system, state, preshear_rows = fresh_sample(problem, system, law, index)
            steady = chunks_lasting(problem.config.program.steady_window_s, problem.chunk_s)
            rows = ChunkRows(preshear_rows.normal_Pa[-steady:], preshear_rows.shear_Pa[-steady:], preshear_rows.bulk_density_kg_per_m3[-steady:])
        else:
            start_step = int(state.step)
            rows = ChunkRows()
            for _ in range(problem.relaxation_chunks):
                system, state = _chunk(tester, system, state, law, preshear, problem.steps_per_chunk, rows)
        forward_s += time.perf_counter() - begun
        forward_chunks += (int(state.step) - start_step) // problem.steps_per_chunk
        particles = tester.particles_turning(preshear.rotation_direction)
        state = replace(state, lid=tester.lid_state(preshear))

        def evaluate(grown: System, start: SimulationState):
            nonlocal window_s
            function = windows.window(grown, start, jnp.asarray(z), particles)
            begun = time.perf_counter()
            output = jax.block_until_ready(function(start, jnp.asarray(z), particles))
            window_s += time.perf_counter() - begun
            return output

        if with_tangents:
            system, (window_values, window_jacobian, result) = redo_until_fits(system, state, particles, evaluate, lambda out: out[2], problem.measured_steps)
            state = result.state
            window_values, window_jacobian = np.asarray(window_values), np.asarray(window_jacobian)
        else:
            system, state, _, diagnostics = run_chunk(system, state, law, particles, problem.measured_steps)
            window_values = np.array([tester.shear_stress_Pa(float(diagnostics.lid_axial_torque_Nm)), tester.lid_height_m(np.asarray(state.motion.position_m))])
            window_jacobian = np.zeros((2, parameters))
        weight = problem.measured_steps / problem.steps_per_chunk
        shear, density = _window_means(tester, rows, window_values, weight)
        height = float(window_values[1])
        d_density = -tester.bulk_density_kg_per_m3(height) / height * window_jacobian[1]
        if problem.history == "fresh":  # the program goes on: each yield point, then the next pre-shear
            system, state, yield_shears, preshear_means = _rest_of_program(problem, system, state, law, phases)
            shear = float(np.mean([shear, *(mean[0] for mean in preshear_means)]))
            density = float(np.mean([density, *(mean[1] for mean in preshear_means)]))
        else:  # each yield point a branch off the pre-sheared state
            yield_shears = []
            for start in range(2, len(phases), 4):
                _, branch_state, rows, peak = shear_to_failure(problem, system, state, law, phases[start : start + 3])
                steps += (int(branch_state.step) - int(state.step)) * tester.particles.count
                yield_shears.append(float(np.mean(np.asarray(rows.shear_Pa)[peak])))
        steps += (int(state.step) - start_step) * tester.particles.count
        yield_shears = iter(yield_shears)
        for position, response in enumerate(responses):
            if response.cell != index:
                continue
            if response.quantity == "preshear_shear":
                values[position], jacobian[position] = shear, window_jacobian[0]
            elif response.quantity == "bulk_density":
                values[position], jacobian[position] = density, d_density
            else:
                values[position] = next(yield_shears)
        cells.append(TesterCell(system, state))
    if not np.all(np.isfinite(values)):
        raise SimulationError("a tester response of the calibration is not finite")
    target = np.array([response.value for response in responses])
    error = np.array([response.error for response in responses])
    prior = np.array([0.0 if response.quantity == "yield_shear" else 1.0 for response in responses])
    wall = time.perf_counter() - started - (windows.compile_s - compile_before)
    chunk_cost = forward_s / max(forward_chunks, 1)
    window_cost = window_s / len(problem.cells) / max(chunk_cost * problem.measured_steps / problem.steps_per_chunk, 1e-12)
    forward_equivalent = steps / tester.particles.count - len(problem.cells) * problem.measured_steps * (1.0 - window_cost)
    iteration = TesterIteration(
        model_values=values,
        residual=(values - target) / error,
        window_jacobian=jacobian / error[:, None],
        prior_weight=prior,
        particle_steps=steps,
        forward_equivalent_steps=float(forward_equivalent),
        wall_s=wall,
    )
    return iteration, TesterProgress(tuple(cells), values)
