"""The general run driver behind `jdem run`: chunks, snapshots, checkpoints, resume, interrupts, faults.

A run is a `Scenario` (`jdem.scenarios`) advanced chunk by chunk with
`jdem.simulate.engine.run_chunk` (which grows the contact list and redoes a chunk on
overflow). Its outputs, beside `--out run.h5`:

- `run.h5`: the trajectory (`jdem.runs.run_file`), snapshot 0 at t = 0, then one after
  every `snapshot_every_chunks` chunks and after the last;
- `run.checkpoint.h5`: the latest checkpoint (`jdem.runs.checkpoint`), written at
  the start, after every `checkpoint_every_chunks` chunks, whenever
  `checkpoint_interval_wall_s` of wall-clock time have passed, on SIGINT or
  SIGTERM, and at the end;
- `run.xdmf`: the XDMF sidecar, rewritten with every checkpoint;
- `run.fault.json`: written only when a runtime fault stops the run.

Bitwise resume: checkpoints are taken only at chunk boundaries and the chunk
size never changes, so a resumed run executes the same compiled chunks on the
same inputs as an uninterrupted one. `resume` truncates the run file to the
checkpoint's snapshots and continues; a killed run loses at most the chunks
since its last checkpoint.

Extending a run (`resume(..., extend=True)`, `jdem run --resume --until T`):
the config may differ from the run's in `run.duration_s` only (`EXTENSIBLE_KEYS`).
The run continues from its checkpoint on the schedule of the new duration, so
that it ends as a run configured with that duration from the start would: the
run file keeps only the snapshots that schedule takes (the old end-of-run
snapshot goes unless it lies on the new snapshot grid), and if the old run ended
inside a chunk of the new schedule (its last chunk was shorter), the first chunk
runs only the rest of it (bitwise the same steps, unless the contact list
overflows within that rest: its regrowth then starts from another step and may
pick other capacities). The checkpoint, then the run file's `config_toml`, are
rewritten for the new duration before the first chunk.

Runtime faults, checked after every chunk: NaN/Inf (`run_chunk`), an overlap
above `[run] max_overlap_over_min_radius` of the smallest radius (an
explosion), and particles leaving the domain. Each stops the run with a
`SimulationError` saying what, where (particle ids), when and the likely
cause; the last good checkpoint is kept and `run.fault.json` records the same.

One writer: `start` and `resume` hold the run's writer lock (`run.h5.lock`,
`jdem.runs.file_safety.writer_lock`) for as long as they run, so a second
writer on the same run refuses at once (`ConfigError`, nothing written).
Failed writes: the first failed write of the run file, checkpoint or sidecar
stops the run with a `FileWriteError` naming the file, the OS error and how to
continue (free space, then `--resume`); no temporary file is left and the run
file keeps its committed snapshots.
"""

from __future__ import annotations

import contextlib
import dataclasses
import enum
import json
import signal
import statistics
import sys
import threading
import time
import tomllib
import uuid
from pathlib import Path
from typing import Any, Callable, Iterator

import h5py
import jax
import jax.numpy as jnp
import numpy as np
import tomli_w
from tqdm import tqdm

import jdem
from jdem.atomic_files import fsync_path, temporary_path, write_bytes_atomically
from jdem.runs.checkpoint import Checkpoint, RunProgress, checkpoint_path, load_checkpoint, save_checkpoint
from jdem.runs.restart import state_template
from jdem.config import to_mapping
from jdem.contact.law import ContactLaw
from jdem.simulate.engine import (
    ChunkDiagnostics,
    ContactNetwork,
    SimulationState,
    System,
    grow_until_fits,
    initialize,
    kinetic_energy_J,
    pair_forces,
    run_chunk,
)
from jdem.errors import ConfigError, FileWriteError, SimulationError, describe
from jdem.runs.file_safety import checked_writes, writer_lock
from jdem.runs.run_file import (
    LIBVER,
    Contacts,
    RunHeader,
    Snapshot,
    append_snapshot,
    create_run_file,
    truncate_run,
    write_xdmf,
    xdmf_path,
)
from jdem.simulate.particles import Particles
from jdem.scenarios.memory import available_memory_bytes, estimate_memory, human_bytes
from jdem.scenarios.run_config import RunSchedule, make_schedule, resolve_time_step
from jdem.scenarios import Preparation, RunnableConfig, Scenario, build_scenario, pending_preparation

Log = Callable[[str], None]


class Outcome(enum.Enum):
    COMPLETED = "completed"
    INTERRUPTED = "interrupted"
    ALREADY_COMPLETE = "already complete"


class RunFault(SimulationError):
    """A runtime fault that stopped a run; `particle_ids` are the particles involved."""

    def __init__(self, message: str, particle_ids: tuple[int, ...] = ()) -> None:
        super().__init__(message)
        self.particle_ids = particle_ids


@dataclasses.dataclass(frozen=True)
class OutputPaths:
    """The files of a run named by its `--out` path."""

    run: Path

    @property
    def checkpoint(self) -> Path:
        return checkpoint_path(self.run)

    @property
    def xdmf(self) -> Path:
        return xdmf_path(self.run)

    @property
    def fault(self) -> Path:
        return self.run.with_suffix(".fault.json")

    def existing(self) -> list[Path]:
        """The outputs (and leftover temporary files) already on disk."""
        outputs = (self.run, self.checkpoint, self.xdmf, self.fault)
        return [path for output in outputs for path in (output, temporary_path(output)) if path.exists()]


@dataclasses.dataclass(frozen=True)
class _Run:
    """The fixed context of a run."""

    scenario: Scenario
    paths: OutputPaths
    run_id: str
    config_toml: str
    seed: int
    max_overlap_over_min_radius: float
    duration_s: float


def canonical_config_toml(config: RunnableConfig) -> str:
    """The full config (every default filled in) as TOML: what run files and checkpoints record."""
    return tomli_w.dumps(to_mapping(config))


_ABSENT = object()


def _flatten(table: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    flat: dict[str, Any] = {}
    for key, value in table.items():
        dotted = f"{prefix}{key}"
        if isinstance(value, dict):
            flat |= _flatten(value, dotted + ".")
        else:
            flat[dotted] = value
    return flat


EXTENSIBLE_KEYS = frozenset({"run.duration_s"})  # what an extension (`resume(..., extend=True)`) may change


def config_differences(stored_toml: str, config: RunnableConfig, ignored: frozenset[str] = frozenset()) -> list[str]:
    """One line per key (dotted, e.g. "run.seed"), other than those `ignored`, whose value differs between the
    run's config and `config`."""
    return toml_differences(stored_toml, canonical_config_toml(config), ignored)


def toml_differences(
    stored_toml: str, given_toml: str, ignored: frozenset[str] = frozenset(), stored_as: str = "the run"
) -> list[str]:
    """One line per key (dotted), other than those `ignored`, whose value differs between two TOML documents:
    the stored one (`stored_as`, the run's by default) and the given one (the config's)."""
    stored = _flatten(tomllib.loads(stored_toml))
    given = _flatten(tomllib.loads(given_toml))

    def shown(value: Any) -> str:
        return "(not set)" if value is _ABSENT else repr(value)

    return [
        f"{key}: {shown(stored.get(key, _ABSENT))} in {stored_as}, {shown(given.get(key, _ABSENT))} in the config"
        for key in sorted((stored.keys() | given.keys()) - ignored)
        if stored.get(key, _ABSENT) != given.get(key, _ABSENT)
    ]


jitted_initialize = jax.jit(initialize, static_argnums=(0,), static_argnames=("dtype",))  # the system static
_pair_forces = jax.jit(pair_forces, static_argnums=(0,))


def _initial_state(scenario: Scenario) -> tuple[System, SimulationState]:
    """The state at t = 0, with the contact list grown until the initial build fits (and the grown system)."""
    position = jnp.asarray(scenario.initial_position_m, scenario.dtype)

    def initialized(system: System) -> SimulationState:
        return jitted_initialize(system, scenario.law, scenario.particles, position, dtype=scenario.dtype)

    return grow_until_fits(scenario.system, initialized)


def snapshot_of(
    state: SimulationState, network: ContactNetwork, kinetic_energy: jax.Array, diagnostics: ChunkDiagnostics | None = None
) -> Snapshot:
    """The snapshot of `state`; the boundary torques are the chunk means of `diagnostics` (NaN without)."""
    motion = state.motion
    torques = (
        {}
        if diagnostics is None
        else {
            "moving_boundary_torque_Nm": float(diagnostics.moving_boundary_torque_Nm),
            "resting_boundary_torque_Nm": float(diagnostics.resting_boundary_torque_Nm),
        }
    )
    return Snapshot(
        time_s=float(state.time_s),
        step=int(state.step),
        position_m=np.asarray(motion.position_m),
        velocity_m_per_s=np.asarray(motion.velocity_m_per_s),
        angular_velocity_rad_per_s=np.asarray(motion.angular_velocity_rad_per_s),
        kinetic_energy_J=float(kinetic_energy),
        contacts=Contacts.touching(network),
        **torques,
    )


def first_snapshot(system: System, law: ContactLaw, particles: Particles, state: SimulationState) -> Snapshot:
    """Snapshot 0 of a run with `law`: the network of the initial state (a force evaluation with dt = 0)."""
    _, _, _, network, _ = _pair_forces(system.space, law, particles, state.motion, state.contacts, 0.0)
    return snapshot_of(state, network, kinetic_energy_J(particles, state.motion))


def _commit(run: _Run, system: System, state: SimulationState, particles: Particles, progress: RunProgress) -> None:
    """Make the run file durable, then write the checkpoint and the XDMF sidecar."""
    fsync_path(run.paths.run)
    checkpoint = Checkpoint(
        state=state,
        particles=particles,
        contact_list=system.contact_list,
        progress=progress,
        run_id=run.run_id,
        config_toml=run.config_toml,
        seed=run.seed,
    )
    save_checkpoint(run.paths.checkpoint, checkpoint)
    write_xdmf(run.paths.run, run.paths.xdmf)


@dataclasses.dataclass(frozen=True)
class FaultLimits:
    """What counts as a runtime fault besides NaN/Inf.

    Attributes:
        max_overlap_over_min_radius: an overlap above this many smallest radii is an explosion
            (`[run] max_overlap_over_min_radius`).
        escaped: positions (N, 3) (m) -> (ids of particles outside the domain, the domain in words)
            (`Scenario.escaped`).
    """

    max_overlap_over_min_radius: float
    escaped: Callable[[np.ndarray], tuple[np.ndarray, str]]


def check_faults(
    limits: FaultLimits, state: SimulationState, network: ContactNetwork, diagnostics: ChunkDiagnostics, start_time_s: float
) -> None:
    """Raise `RunFault` for an explosion or escaped particles in the chunk that ended at `state`."""
    window = f"between t = {start_time_s:.6g} s and t = {float(state.time_s):.6g} s"
    largest = float(diagnostics.max_overlap_over_min_radius)
    if largest > limits.max_overlap_over_min_radius:
        overlap = np.asarray(network.overlap_m)
        worst = int(np.argmax(overlap))
        pair = tuple(int(i) for i in np.asarray(network.pairs)[worst])
        raise RunFault(
            f"explosion: an overlap reached {largest:.3g} times the smallest radius (limit "
            f"[run] max_overlap_over_min_radius = {limits.max_overlap_over_min_radius:g}) {window}; "
            f"the largest overlap at the end of the chunk is between particles {pair[0]} and {pair[1]} "
            f"(δ = {overlap[worst]:.3g} m) "
            "(likely cause: time step too large for the stiffness, or too fast an impact)",
            pair,
        )
    ids, domain = limits.escaped(np.asarray(state.motion.position_m))
    if ids.size:
        shown = ", ".join(str(i) for i in ids[:10]) + (" ..." if ids.size > 10 else "")
        raise RunFault(
            f"{ids.size} particle(s) left {domain} {window}: ids {shown} "
            "(likely cause: a closed face without a wall, or an explosion from too large a time step)",
            tuple(int(i) for i in ids),
        )


def write_fault(path: Path, error: SimulationError, state: SimulationState, checkpoint: Path, **details: Any) -> None:
    """Write the fault record `path` (JSON, atomically): the error, its particles, the start of the chunk in which
    it happened (`state`), the checkpoint kept, and `details` (JSON values)."""
    record = {
        "error": str(error),
        "particle_ids": list(getattr(error, "particle_ids", ())),
        "chunk_start_time_s": float(state.time_s),
        "chunk_start_step": int(state.step),
        "checkpoint": str(checkpoint),
        **details,
    }
    write_bytes_atomically(path, (json.dumps(record, indent=2) + "\n").encode(), "the fault record")


def _resume_advice(paths: OutputPaths, time_s: float) -> str:
    if not paths.checkpoint.exists():
        return (
            f"the run stopped at t = {time_s:.6g} s before its first checkpoint: free space, "
            "then start it again (with --force if files were left)"
        )
    return (
        f"the run stopped at t = {time_s:.6g} s; the last checkpoint {paths.checkpoint} is kept: free space "
        f"(or fix the file), then continue with `jdem run CONFIG --out {paths.run} --resume`"
    )


def _writing(paths: OutputPaths, time_s: float) -> contextlib.AbstractContextManager[None]:
    """`writes_advising` how to continue this run from t = `time_s` (s)."""
    return writes_advising(_resume_advice(paths, time_s), paths.run)


@contextlib.contextmanager
def writes_advising(advice: str, files: Path) -> Iterator[None]:
    """Stop at the first failed write (disk full, file removed, ...) with a `FileWriteError` that gives `advice`
    (how to continue); the run files keep their committed snapshots and the last checkpoint is kept. `files`
    names the files in the message when the OS error names none."""
    try:
        yield
    except FileWriteError as error:
        raise FileWriteError(error.path, error.what, error.problem, advice) from error
    except OSError as error:  # fsync, rename, ...
        path = error.filename or files
        raise FileWriteError(path, "the run's files", describe(error), advice) from error


@contextlib.contextmanager
def interrupt_requests() -> Iterator[threading.Event]:
    """While active, SIGINT and SIGTERM set the event (the run checkpoints and stops after the chunk);
    a second SIGINT raises `KeyboardInterrupt` at once."""
    requested = threading.Event()

    def request(signum: int, frame: Any) -> None:
        if requested.is_set():
            raise KeyboardInterrupt
        requested.set()

    previous = {number: signal.signal(number, request) for number in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield requested
    finally:
        for number, handler in previous.items():
            signal.signal(number, handler)


def progress_bar(total_steps: int, start_step: int, show: bool) -> tqdm:
    """The progress bar of a run's time loop on stderr: steps, steps/s, the ETA (`show_time` adds the time)."""
    return tqdm(
        total=total_steps,
        initial=start_step,
        unit="step",
        unit_scale=True,
        dynamic_ncols=True,
        mininterval=0.5,
        disable=not show,
        file=sys.stderr,
    )


def log_growth(log: Log, growth: str, time_s: float, redone: str = "chunk") -> None:
    """Says that the contact list grew (`growth`: `ContactListSpec.growth_since`; nothing if it is empty):
    the `redone` that started at `time_s` (s) ran again from its start with the larger capacities, for
    which its programs were compiled anew. No contact is lost either way; this says where the time went."""
    if growth:
        log(f"the contact list grew ({growth}): the {redone} from t = {time_s:.6g} s was redone with them (compiled anew)")


def show_time(bar: tqdm, steps: int, time_s: float, duration_s: float) -> None:
    """Advance `bar` by the `steps` of a chunk that ended at `time_s` of `duration_s` (s)."""
    bar.update(steps)
    bar.set_postfix_str(f"t = {time_s:.4g}/{duration_s:.4g} s", refresh=False)


def _advance(
    run: _Run,
    system: System,
    state: SimulationState,
    particles: Particles,
    progress: RunProgress,
    show_progress: bool,
    log: Log,
) -> Outcome:
    """Run the remaining chunks, writing snapshots and checkpoints; returns how the run ended."""
    schedule = run.scenario.schedule
    law = run.scenario.law
    started = time.monotonic()
    start_step = int(state.step)
    last_checkpoint = started
    bar = progress_bar(schedule.total_steps, start_step, show_progress)
    limits = FaultLimits(run.max_overlap_over_min_radius, run.scenario.escaped)
    with bar, interrupt_requests() as interrupted:
        while progress.chunks_done < schedule.chunk_count:
            steps = chunk_end_step(schedule, progress.chunks_done) - int(state.step)  # less after an extension
            try:
                before = system.contact_list
                system, new_state, network, diagnostics = run_chunk(system, state, law, particles, steps)
                check_faults(limits, new_state, network, diagnostics, float(state.time_s))
                log_growth(log, system.contact_list.growth_since(before), float(state.time_s))
            except SimulationError as error:
                try:
                    write_fault(run.paths.fault, error, state, run.paths.checkpoint)
                except OSError as fault_error:
                    raise SimulationError(f"{error} (and {run.paths.fault} could not be written: {describe(fault_error)})") from error
                raise
            state = new_state
            chunks_done = progress.chunks_done + 1
            snapshot_count = progress.snapshot_count
            wall_clock_due = time.monotonic() - last_checkpoint >= schedule.checkpoint_interval_wall_s
            with _writing(run.paths, float(state.time_s)):
                if schedule.snapshot_after(chunks_done):
                    append_snapshot(run.paths.run, snapshot_of(state, network, diagnostics.kinetic_energy_J, diagnostics))
                    snapshot_count += 1
                progress = RunProgress(chunks_done=chunks_done, snapshot_count=snapshot_count)
                if schedule.checkpoint_after(chunks_done) or wall_clock_due or interrupted.is_set():
                    _commit(run, system, state, particles, progress)
                    last_checkpoint = time.monotonic()
            show_time(bar, steps, float(state.time_s), run.duration_s)
            if interrupted.is_set() and chunks_done < schedule.chunk_count:
                log(
                    f"interrupted at t = {float(state.time_s):.6g} s (step {int(state.step)}); checkpoint written to "
                    f"{run.paths.checkpoint}; continue with --resume"
                )
                return Outcome.INTERRUPTED
    wall = time.monotonic() - started
    particle_steps = (int(state.step) - start_step) * particles.count
    log(
        f"completed t = {float(state.time_s):.6g} s in {wall:.1f} s of wall-clock time "
        f"({particle_steps / max(wall, 1e-9):.3g} particle-steps/s); trajectory in {run.paths.run}"
    )
    return Outcome.COMPLETED


def _describe(scenario: Scenario, config: RunnableConfig, paths: OutputPaths) -> str:
    schedule = scenario.schedule
    count = scenario.particles.count
    steps_per_collision = scenario.collision_time_s / schedule.time_step_s
    origin = "configured" if config.run.time_step_s is not None else "default"
    return (
        f"{config.scenario} scenario, N = {count} particles, dt = {schedule.time_step_s:.4g} s ({origin}; "
        f"t_c = {scenario.collision_time_s:.4g} s = {steps_per_collision:.1f} dt), "
        f"{schedule.total_steps * count:.3g} particle-steps, {config.run.precision}\n"
        f"  {schedule.describe()}\n"
        f"  output: {paths.run}, checkpoint {paths.checkpoint}, XDMF {paths.xdmf}"
    )


def _context(scenario: Scenario, config: RunnableConfig, paths: OutputPaths, run_id: str) -> _Run:
    return _Run(
        scenario=scenario,
        paths=paths,
        run_id=run_id,
        config_toml=canonical_config_toml(config),
        seed=config.run.seed,
        max_overlap_over_min_radius=config.run.max_overlap_over_min_radius,
        duration_s=config.run.duration_s,
    )


def run_header(scenario: Scenario, name: str, config_toml: str, run_id: str, collision_time_s: float) -> RunHeader:
    """The header of a run file of `scenario` (registered as `name`) recording `config_toml`."""
    return RunHeader(
        run_id=run_id,
        scenario=name,
        config_toml=config_toml,
        jdem_version=jdem.__version__,
        time_step_s=scenario.schedule.time_step_s,
        collision_time_s=collision_time_s,
        radius_m=np.asarray(scenario.particles.radius_m),
        mass_kg=np.asarray(scenario.particles.mass_kg),
        fixed=np.asarray(scenario.particles.fixed),
    )


def start(config: RunnableConfig, paths: OutputPaths, force: bool, show_progress: bool, log: Log) -> Outcome:
    """Start a new run (creating the output directory if needed).

    Raises `ConfigError` (nothing written) if outputs exist and `force` is False, or for an invalid config.
    """
    with writer_lock(paths.run, create_folder=True):
        return _start(config, paths, force, show_progress, log)


def _start(config: RunnableConfig, paths: OutputPaths, force: bool, show_progress: bool, log: Log) -> Outcome:
    existing = paths.existing()
    if existing and not force:
        listed = ", ".join(str(path) for path in existing)
        message = f"output exists: {listed} (use --force to overwrite or --resume to continue)"
        raise ConfigError("--out", str(paths.run), "a new output", message)
    scenario = build_scenario(config, show_progress)
    log(_describe(scenario, config, paths))
    system, state = _initial_state(scenario)
    with _writing(paths, 0.0):
        for path in existing:
            path.unlink()
    run = _context(scenario, config, paths, uuid.uuid4().hex)
    header = run_header(scenario, config.scenario, run.config_toml, run.run_id, scenario.collision_time_s)
    progress = RunProgress(chunks_done=0, snapshot_count=1)
    with _writing(paths, 0.0):
        create_run_file(paths.run, header, first_snapshot(system, scenario.law, scenario.particles, state))
        _commit(run, system, state, scenario.particles, progress)
    return _advance(run, system, state, scenario.particles, progress, show_progress, log)


ESTIMATE_STEPS = 200  # the timed chunk of `estimate`
ESTIMATE_TIMINGS = 3  # how many times `estimate` times it: the median is its rate (one timing varied by 1.7x)


@dataclasses.dataclass(frozen=True)
class Estimate:
    """What a run will cost, from a measured rate.

    Attributes:
        particle_count: N, free and fixed.
        fixed_count: particles fixed to walls.
        total_steps: steps of the run.
        rate_particle_steps_per_s: the measured rate.
        startup_s: wall time of building the scenario and compiling (s), measured.
        preparation_particle_steps: at most this many particle-steps of what building the scenario would
            compute first (a ring cell's filling; 0 if cached or none, see `jdem.scenarios.Preparation`).
        preparation_name: what that preparation is called ("filling"), "" if none.
    """

    particle_count: int
    fixed_count: int
    total_steps: int
    rate_particle_steps_per_s: float
    startup_s: float
    preparation_particle_steps: int = 0
    preparation_name: str = ""

    @property
    def particle_steps(self) -> int:
        return self.total_steps * self.particle_count

    @property
    def wall_s(self) -> float:
        """Expected wall time of the time loop (s), without start-up, preparation and output."""
        return self.particle_steps / self.rate_particle_steps_per_s

    @property
    def preparation_wall_s(self) -> float:
        """At most this long to prepare the scenario first (s)."""
        return self.preparation_particle_steps / self.rate_particle_steps_per_s


def human_duration(seconds: float) -> str:
    """A wall time in s, min, h or days."""
    for unit, size, up_to in (("s", 1.0, 120.0), ("min", 60.0, 7200.0), ("h", 3600.0, 172800.0)):
        if seconds < up_to:
            return f"{seconds / size:.3g} {unit}"
    return f"{seconds / 86400.0:.3g} days"


def _timed(work: Callable[[], Any]) -> tuple[Any, float]:
    """The result of `work()` and its wall time (s), after the device finished."""
    started = time.monotonic()
    result = jax.block_until_ready(work())
    return result, time.monotonic() - started


def _estimate_with_preparation(
    config: RunnableConfig, preparation: Preparation, started: float, steps: int, log: Log
) -> Estimate:
    """A scenario that building would first prepare (a ring cell's uncached filling): the rate is measured on
    the preparation's first chunks.

    Preparing takes minutes to hours, so it is not done here: one chunk of `steps`, then (timed) one and two
    such chunks of the preparation are run from its start, `ESTIMATE_TIMINGS` times; the median of their
    differences gives the rate.
    """
    preparation.time_chunks(1, steps)  # compiles
    startup = time.monotonic() - started
    chunk_s = []
    for _ in range(ESTIMATE_TIMINGS):
        one, two = preparation.time_chunks(1, steps), preparation.time_chunks(2, steps)
        chunk_s.append(two - one if two > one else two)  # timing noise can hide the difference: then an upper bound
    count = preparation.particle_count
    rate = steps * count / statistics.median(chunk_s)
    time_step, _ = resolve_time_step(config.contact, config.particles, config.run.time_step_s)
    total_steps = make_schedule(config.run, time_step).total_steps
    log(f"  {preparation.description}")
    log(f"  rate: {rate:.3g} particle-steps/s, {_timings(steps, count, chunk_s)} of {preparation.measured_on}")
    return Estimate(
        count, preparation.fixed_count, total_steps, rate, startup, preparation.max_steps * count, preparation.name
    )


def _timings(steps: int, count: int, chunk_s: list[float]) -> str:
    """How a rate was measured: the median of `len(chunk_s)` timed chunks of `steps` steps, and their range."""
    rates = [steps * count / seconds for seconds in chunk_s]
    return f"the median of {len(chunk_s)} timings of {steps} steps ({min(rates):.3g} to {max(rates):.3g})"


def _estimate_scenario(config: RunnableConfig, started: float, steps: int, log: Log) -> Estimate:
    """Build the scenario (what it prepares from its cache), compile, then time a chunk of `steps` steps
    `ESTIMATE_TIMINGS` times (the median)."""
    scenario = build_scenario(config)
    system, state = _initial_state(scenario)
    system, state, *_ = run_chunk(system, state, scenario.law, scenario.particles, steps)  # compiles
    startup = time.monotonic() - started
    particles = scenario.particles
    elapsed = [
        _timed(lambda: run_chunk(system, state, scenario.law, particles, steps)[1])[1] for _ in range(ESTIMATE_TIMINGS)
    ]
    rate = steps * particles.count / statistics.median(elapsed)
    for note in scenario.notes:
        log(f"  {note}")
    log(
        f"  rate: {rate:.3g} particle-steps/s, {_timings(steps, particles.count, elapsed)} from t = 0 "
        f"(after {startup:.3g} s of building and compiling)"
    )
    fixed = int(np.sum(np.asarray(particles.fixed)))
    return Estimate(particles.count, fixed, scenario.schedule.total_steps, rate, startup)


def estimate(config: RunnableConfig, log: Log, steps: int = ESTIMATE_STEPS) -> Estimate:
    """Measure what the run of `config` will cost and log it; writes no output (see `Estimate`).

    The rate is measured on the run itself (the median of `ESTIMATE_TIMINGS` timed
    chunks of `steps` steps from t = 0, after compiling), or, for a scenario that building would first prepare
    (`jdem.scenarios.pending_preparation`: a ring cell whose filling is not
    cached yet), on that preparation (`_estimate_with_preparation`), whose cost
    is then added.
    """
    log(f"estimate for the {config.scenario} scenario (nothing is written):")
    started = time.monotonic()
    preparation = pending_preparation(config)
    if preparation is None:
        result = _estimate_scenario(config, started, steps, log)
    else:
        result = _estimate_with_preparation(config, preparation, started, steps, log)
    free = result.particle_count - result.fixed_count
    log(
        f"  N = {result.particle_count} particles ({free} free, {result.fixed_count} fixed); "
        f"{result.total_steps} steps ({config.run.duration_s:g} s); {result.particle_steps:.3g} particle-steps"
    )
    prepared = (
        f"up to {human_duration(result.preparation_wall_s)} of {result.preparation_name}, then "
        if result.preparation_particle_steps
        else ""
    )
    log(
        f"  expected wall time: {prepared}{human_duration(result.wall_s)} in the time loop, after about "
        f"{human_duration(result.startup_s)} of start-up (snapshots and checkpoints add their I/O)"
    )
    memory = estimate_memory(config)
    available, source = available_memory_bytes()
    shown = f"{human_bytes(available)} available ({source})" if available is not None else "available memory unknown"
    log(f"  expected peak memory: {memory.describe()}; {shown}")
    return result


def chunk_end_step(schedule: RunSchedule, index: int) -> int:
    """The step at which chunk `index` (counted from 0) of `schedule` ends."""
    return min((index + 1) * schedule.steps_per_chunk, schedule.total_steps)


def snapshot_count_after(schedule: RunSchedule, chunks_done: int) -> int:
    """The snapshots a run on `schedule` holds after `chunks_done` chunks (snapshot 0 included)."""
    return 1 + sum(1 for done in range(1, chunks_done + 1) if schedule.snapshot_after(done))


def _resume_progress(schedule: RunSchedule, checkpoint: Checkpoint, path: Path, extend: bool) -> RunProgress:
    """Where `checkpoint` lies on `schedule`.

    Resuming, it is the checkpoint's own progress, which must match its step.
    Extending, it is the progress of a run on `schedule` at the checkpoint's
    step: the whole chunks before it, and the snapshots that run would have
    taken (the step may lie inside a chunk if the old run ended there). Raises
    `ConfigError` if the step lies beyond the schedule's end.
    """
    step = int(checkpoint.state.step)
    if step > schedule.total_steps:
        time_s = float(checkpoint.state.time_s)
        end_s = schedule.total_steps * schedule.time_step_s
        message = (
            f"the run is already at t = {time_s:.6g} s (step {step}), beyond the asked end t = {end_s:.6g} s "
            f"({schedule.total_steps} steps): a run can be extended, not shortened"
        )
        raise ConfigError("run.duration_s", end_s, f">= {time_s:.6g} s", message)
    completed = schedule.chunk_count if step == schedule.total_steps else step // schedule.steps_per_chunk
    if extend:
        return RunProgress(chunks_done=completed, snapshot_count=snapshot_count_after(schedule, completed))
    progress = checkpoint.progress
    if progress.chunks_done != completed:
        expected = chunk_end_step(schedule, progress.chunks_done - 1) if progress.chunks_done else 0
        message = f"{path}: step {step} is not the end of chunk {progress.chunks_done} (step {expected})"
        raise ConfigError("--resume", str(path), "a checkpoint at a chunk boundary", message)
    return progress


def _record_config(path: Path, config_toml: str) -> None:
    """Set the run file's `config_toml` attribute (the run was extended to a new duration)."""
    with checked_writes(path, "the run file"), h5py.File(path, "r+", libver=LIBVER, locking=False) as handle:
        if handle.attrs["config_toml"] != config_toml:
            handle.attrs["config_toml"] = config_toml


def resume(config: RunnableConfig, paths: OutputPaths, show_progress: bool, log: Log, extend: bool = False) -> Outcome:
    """Continue a run from its checkpoint; with `extend`, to `config.run.duration_s` (see the module doc).

    Raises `ConfigError` (nothing written) if `config` differs from the run's
    (in more than `EXTENSIBLE_KEYS` with `extend`), or if the checkpoint lies
    beyond the duration asked.
    """
    if not paths.run.parent.is_dir():
        _check_resumable(paths)
    with writer_lock(paths.run):  # a run that another process writes is refused first
        _check_resumable(paths)
        return _resume(config, paths, show_progress, log, extend)


def _check_resumable(paths: OutputPaths) -> None:
    if not paths.checkpoint.is_file():
        message = f"--resume: no checkpoint {paths.checkpoint} to resume from (start the run without --resume)"
        raise ConfigError("--resume", str(paths.checkpoint), "an existing checkpoint", message)


def _resume(config: RunnableConfig, paths: OutputPaths, show_progress: bool, log: Log, extend: bool) -> Outcome:
    scenario = build_scenario(config, show_progress)
    checkpoint = load_checkpoint(paths.checkpoint, state_template(scenario), scenario.particles)
    differences = config_differences(checkpoint.config_toml, config, EXTENSIBLE_KEYS if extend else frozenset())
    if differences:
        only_duration = all(line.split(":", 1)[0] in EXTENSIBLE_KEYS for line in differences)
        hint = "; to continue or extend it to another duration, give --until" if only_duration else ""
        raise ConfigError(
            "config",
            "differs",
            "the run's config",
            f"the config differs from the run's (a resumed run must use the same config{hint}):\n  "
            + "\n  ".join(differences),
        )
    schedule = scenario.schedule
    progress = _resume_progress(schedule, checkpoint, paths.checkpoint, extend)
    run = _context(scenario, config, paths, checkpoint.run_id)
    system = dataclasses.replace(scenario.system, contact_list=checkpoint.contact_list)
    extended = extend and (progress != checkpoint.progress or run.config_toml != checkpoint.config_toml)
    with _writing(paths, float(checkpoint.state.time_s)):
        if extended:  # the new checkpoint first: it claims no snapshot that the truncation below removes
            _commit(run, system, checkpoint.state, checkpoint.particles, progress)
        truncate_run(paths.run, progress.snapshot_count, checkpoint.run_id)
        if extended:
            _record_config(paths.run, run.config_toml)
        write_xdmf(paths.run, paths.xdmf)
    if progress.chunks_done == schedule.chunk_count:
        log(f"{paths.run} is already complete (t = {float(checkpoint.state.time_s):.6g} s)")
        return Outcome.ALREADY_COMPLETE
    log(_describe(scenario, config, paths))
    if extended:
        log(f"extending the run to t = {config.run.duration_s:.6g} s ({schedule.total_steps} steps)")
    log(f"resuming from step {int(checkpoint.state.step)} (t = {float(checkpoint.state.time_s):.6g} s)")
    return _advance(run, system, checkpoint.state, checkpoint.particles, progress, show_progress, log)
