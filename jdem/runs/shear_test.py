"""`jdem shear-test`: a shear tester's load program, run chunk by chunk, resumable, and its yield locus.

The program (`jdem.scenarios.shear_tester.load_program`) is a sequence of phases; each runs whole chunks of
`[run] steps_per_chunk` steps with the trough turning as the phase says and the servo set to its stress,
and ends by its rule (`shear_tester.phase_is_done`: a fixed length, a steady τ(t), or τ ≤ 0). Each chunk
adds one row to the record (`RECORD_COLUMNS`). What a test writes into its folder `--out DIR`
(docs/output_schema.md):

- `shear_test.h5`: the record, the phases, the positions at the end of each phase, the config and the
  servo's constants; rewritten atomically with every checkpoint and at the end;
- `shear_test.checkpoint.h5`: the state, the particles and the record (`jdem.runs.checkpoint`, its
  `/records`), written every `[run] checkpoint_interval_wall_s` of wall-clock time (and every
  `[run] checkpoint_interval_steps`, rounded to whole chunks, where set), on SIGINT or SIGTERM, and at the end;
- `yield_locus.csv`, `yield_locus.json`: the yield points, the fit and the Mohr analysis
  (`jdem.analysis.tester_record`, `jdem.analysis.yield_locus`), written when the program is complete; `start`
  and `resume` then return them (`TestResults`) for `yield_locus.png`, which the command draws
  (`jdem.plots.yield_locus`).

Bitwise resume: every decision (where a phase ends) is taken from the record at a chunk boundary, and the
checkpoint holds the record, so a resumed test runs the same chunks on the same inputs as an uninterrupted
one, and its record and outputs are the same bits. One writer: the test holds the writer's lock of its run
file (`jdem.runs.file_safety.writer_lock`) while it runs. Faults (NaN/Inf, an explosion, particles leaving
the cell) stop it with `shear_test.fault.json` and the last checkpoint kept, as `jdem run` does.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import sys
import time
import uuid
from pathlib import Path
from typing import Any, Callable

import h5py
import jax
import jax.numpy as jnp
import numpy as np
from tqdm import tqdm

import jdem
from jdem.analysis.tester_record import MeasuredPoint, TesterRecord, measured_point
from jdem.analysis.yield_locus import yield_locus_report
from jdem.atomic_files import temporary_path, write_bytes_atomically
from jdem.errors import ConfigError, SimulationError, describe
from jdem.pytree import replace
from jdem.runs.checkpoint import Checkpoint, RunProgress, load_checkpoint, save_checkpoint
from jdem.runs.csv_files import write_yield_locus_csv
from jdem.runs.driver import (
    FaultLimits,
    Outcome,
    canonical_config_toml,
    check_faults,
    config_differences,
    interrupt_requests,
    jitted_initialize,
    log_growth,
    write_fault,
    writes_advising,
)
from jdem.runs.file_safety import writer_lock
from jdem.runs.run_file import write_hdf5_atomically
from jdem.scenarios import ring_cell, shear_tester
from jdem.scenarios.memory import check_memory
from jdem.scenarios.run_config import whole_chunks
from jdem.scenarios.shear_tester import Phase, ShearTester, ShearTesterConfig
from jdem.simulate.engine import SimulationState, System, grow_until_fits, initialize, run_chunk

Log = Callable[[str], None]
FORMAT = "jdem-shear-test"
SCHEMA_VERSION = 1

# (name, unit, meaning) of the record's columns, one row per chunk
RECORD_COLUMNS: tuple[tuple[str, str, str], ...] = (
    ("time_s", "s", "simulated time at the chunk's end"),
    ("phase", "", "index of the program's phase (see /phases)"),
    ("target_stress_Pa", "Pa", "the servo's set normal stress"),
    ("normal_stress_Pa", "Pa", "chunk mean of σ = F_z/A on the lid"),
    ("shear_stress_Pa", "Pa", "chunk mean of τ = T/(Φ (Ro³ − Ri³)/3), T the axial torque on the lid"),
    ("lid_height_m", "m", "height of the lid's grain centres above the bottom's at the chunk's end"),
    ("bulk_density_kg_per_m3", "kg/m³", "ρ_b = (mass of the free particles)/(A h) at the chunk's end"),
    ("kinetic_energy_J", "J", "kinetic energy of the free particles at the chunk's end"),
    ("wall_contacts", "", "free particles touching the analytic walls behind the grains at the chunk's end"),
)
PHASE_END_POSITIONS = "phase_end_position_m"


@dataclasses.dataclass(frozen=True)
class TestPaths:
    """The files of a shear test in its folder."""

    folder: Path

    @property
    def run(self) -> Path:
        return self.folder / "shear_test.h5"

    @property
    def checkpoint(self) -> Path:
        return self.folder / "shear_test.checkpoint.h5"

    @property
    def fault(self) -> Path:
        return self.folder / "shear_test.fault.json"

    @property
    def csv(self) -> Path:
        return self.folder / "yield_locus.csv"

    @property
    def json(self) -> Path:
        return self.folder / "yield_locus.json"

    @property
    def png(self) -> Path:
        return self.folder / "yield_locus.png"

    def existing(self) -> list[Path]:
        """The outputs (and leftover temporary files) already on disk."""
        outputs = (self.run, self.checkpoint, self.fault, self.csv, self.json, self.png)
        return [path for output in outputs for path in (output, temporary_path(output)) if path.exists()]


@dataclasses.dataclass
class _Progress:
    """The record so far (one list per column) and the positions at the end of each completed phase."""

    columns: dict[str, list[float]]
    phase_end_positions: list[np.ndarray]

    @staticmethod
    def from_records(records: dict[str, np.ndarray]) -> "_Progress":
        ends = records.get(PHASE_END_POSITIONS)
        return _Progress(
            columns={name: [float(v) for v in records[name]] for name, _, _ in RECORD_COLUMNS},
            phase_end_positions=[] if ends is None else list(ends),
        )

    def records(self, particle_count: int) -> dict[str, np.ndarray]:
        arrays = {name: np.asarray(self.columns[name], float) for name, _, _ in RECORD_COLUMNS}
        ends = np.asarray(self.phase_end_positions, float).reshape(-1, particle_count, 3)
        return arrays | {PHASE_END_POSITIONS: ends}

    def record(self) -> TesterRecord:
        columns = {name: np.asarray(values, float) for name, values in self.columns.items()}
        return TesterRecord(
            time_s=columns["time_s"],
            phase=columns["phase"].astype(int),
            normal_stress_Pa=columns["normal_stress_Pa"],
            shear_stress_Pa=columns["shear_stress_Pa"],
            bulk_density_kg_per_m3=columns["bulk_density_kg_per_m3"],
        )

    def shear_stress_of(self, phase: int) -> np.ndarray:
        phases, stresses = np.asarray(self.columns["phase"]), np.asarray(self.columns["shear_stress_Pa"])
        return stresses[phases == phase]


@dataclasses.dataclass(frozen=True)
class _Test:
    """The fixed context of a test."""

    tester: ShearTester
    config: ShearTesterConfig
    paths: TestPaths
    run_id: str
    config_toml: str

    @property
    def chunk_s(self) -> float:
        return self.config.run.steps_per_chunk * self.tester.time_step_s


def _current_phase(progress: _Progress) -> int:
    """The index of the phase to run next (len(phases) when the program is complete): one end position is
    recorded for each completed phase."""
    return len(progress.phase_end_positions)


def _run_file(test: _Test, progress: _Progress, particle_count: int) -> Callable[[h5py.File], None]:
    tester, records = test.tester, progress.records(particle_count)

    def fill(handle: h5py.File) -> None:
        lid = tester.lid
        handle.attrs.update({
            "format": FORMAT, "schema_version": SCHEMA_VERSION, "run_id": test.run_id, "config_toml": test.config_toml,
            "jdem_version": jdem.__version__, "time_step_s": tester.time_step_s, "collision_time_s": tester.collision_time_s,
            "steps_per_chunk": test.config.run.steps_per_chunk, "lid_mass_kg": lid.mass_kg,
            "servo_damping_per_s": lid.damping_per_s, "servo_gain_m_per_N_s": lid.gain_m_per_N_s,
            "area_m2": lid.area_m2, "shear_area_moment_m3": tester.shear_area_moment_m3,
            "sample_mass_kg": tester.sample_mass_kg, "complete": _current_phase(progress) == len(tester.phases),
        })
        for name, unit, meaning in RECORD_COLUMNS:
            dataset = handle.create_dataset(f"record/{name}", data=records[name])
            dataset.attrs.update({"unit": unit, "meaning": meaning})
        phases = tester.phases
        handle.create_dataset("phases/kind", data=np.array([p.kind for p in phases], dtype=h5py.string_dtype()))
        for name in ("target_stress_Pa", "rotation_direction", "min_chunks", "max_chunks", "point"):
            handle.create_dataset(f"phases/{name}", data=np.array([getattr(p, name) for p in phases]))
        handle.create_dataset("phase_end/position_m", data=records[PHASE_END_POSITIONS])
        handle.create_dataset("particles/radius_m", data=np.asarray(tester.particles.radius_m))
        handle.create_dataset("particles/fixed", data=np.asarray(tester.particles.fixed))

    return fill


def _commit(test: _Test, system: System, state: SimulationState, particles: Any, progress: _Progress) -> None:
    """Write the checkpoint, then the run file (both atomically)."""
    count = int(particles.count)
    rows = len(progress.columns["time_s"])
    checkpoint = Checkpoint(
        state=state, particles=particles, contact_list=system.contact_list,
        progress=RunProgress(chunks_done=rows, snapshot_count=len(progress.phase_end_positions)),
        run_id=test.run_id, config_toml=test.config_toml, seed=test.config.run.seed, records=progress.records(count),
    )
    save_checkpoint(test.paths.checkpoint, checkpoint)
    write_hdf5_atomically(test.paths.run, "the shear test's run file", _run_file(test, progress, count))


def _advice(paths: TestPaths) -> str:
    if not paths.checkpoint.exists():
        return "the test stopped before its first checkpoint: free space, then start it again (with --force)"
    return (
        f"the last checkpoint {paths.checkpoint} is kept: free space (or fix the file), then continue with "
        f"`jdem shear-test CONFIG --out {paths.folder} --resume`"
    )


def _phase_bar(test: _Test, done: int, show: bool) -> tqdm:
    return tqdm(
        total=len(test.tester.phases), initial=done, unit="phase", dynamic_ncols=True, mininterval=0.5,
        disable=not show, file=sys.stderr, desc="shear test",
    )


def _describe_phase(test: _Test, index: int, rows: int, row: dict[str, float]) -> str:
    phase = test.tester.phases[index]
    point = "" if phase.point < 0 else f" {phase.point + 1}/{len(test.config.program.shear_stresses_Pa)}"
    return (
        f"{phase.kind}{point} t = {row['time_s']:.3f} s ({rows * test.chunk_s:.3f} s in phase) "
        f"σ = {row['normal_stress_Pa']:.4g} Pa τ = {row['shear_stress_Pa']:.4g} Pa"
    )


def _advance(
    test: _Test, system: System, state: SimulationState, progress: _Progress, show_progress: bool, log: Log
) -> Outcome:
    """Run the program's remaining chunks, checkpointing; returns how it ended."""
    tester, config = test.tester, test.config
    steps = config.run.steps_per_chunk
    limits = FaultLimits(config.run.max_overlap_over_min_radius, _escaped(tester))
    started = time.monotonic()
    start_step = int(state.step)
    last_checkpoint = started
    index = _current_phase(progress)
    interval_steps = config.run.checkpoint_interval_steps
    every_chunks = None if interval_steps is None else whole_chunks(interval_steps, steps)
    with _phase_bar(test, index, show_progress) as bar, interrupt_requests() as interrupted:
        while index < len(tester.phases):
            phase = tester.phases[index]
            particles = tester.particles_turning(phase.rotation_direction)
            state = replace(state, lid=tester.lid_state(phase))
            while True:
                before = system.contact_list
                try:
                    system, new_state, network, diagnostics = run_chunk(system, state, tester.law, particles, steps)
                    check_faults(limits, new_state, network, diagnostics, float(state.time_s))
                except SimulationError as error:
                    try:
                        write_fault(test.paths.fault, error, state, test.paths.checkpoint, phase=index, phase_kind=phase.kind)
                    except OSError as fault_error:
                        raise SimulationError(f"{error} (and {test.paths.fault} could not be written: {describe(fault_error)})") from error
                    raise
                log_growth(log, system.contact_list.growth_since(before), float(state.time_s))
                state = new_state
                row = _row(tester, index, phase, state, diagnostics)
                for name, value in row.items():
                    progress.columns[name].append(value)
                phase_rows = progress.shear_stress_of(index)
                done = shear_tester.phase_is_done(phase, phase_rows, config.program, test.chunk_s)
                if done:
                    progress.phase_end_positions.append(np.asarray(state.motion.position_m, float))
                bar.set_postfix_str(_describe_phase(test, index, len(phase_rows), row), refresh=False)
                due = time.monotonic() - last_checkpoint >= config.run.checkpoint_interval_wall_s
                due |= every_chunks is not None and len(progress.columns["time_s"]) % every_chunks == 0
                if due or interrupted.is_set() or (done and index == len(tester.phases) - 1):
                    with writes_advising(_advice(test.paths), test.paths.run):
                        _commit(test, system, state, particles, progress)
                    last_checkpoint = time.monotonic()
                if interrupted.is_set():
                    log(
                        f"interrupted at t = {float(state.time_s):.6g} s ({phase.kind}, phase {index + 1}/"
                        f"{len(tester.phases)}); checkpoint written to {test.paths.checkpoint}; continue with --resume"
                    )
                    return Outcome.INTERRUPTED
                if done:
                    break
            index += 1
            bar.update(1)
    wall = time.monotonic() - started
    particle_steps = (int(state.step) - start_step) * tester.particles.count
    log(
        f"program complete at t = {float(state.time_s):.6g} s: {wall:.1f} s of wall-clock time, "
        f"{particle_steps:.3g} particle-steps ({particle_steps / max(wall, 1e-9):.3g} particle-steps/s)"
    )
    return Outcome.COMPLETED


def _row(tester: ShearTester, index: int, phase: Phase, state: SimulationState, diagnostics: Any) -> dict[str, float]:
    position = np.asarray(state.motion.position_m)
    height = tester.lid_height_m(position)
    return {
        "time_s": float(state.time_s),
        "phase": float(index),
        "target_stress_Pa": phase.target_stress_Pa,
        "normal_stress_Pa": tester.normal_stress_Pa(np.asarray(diagnostics.lid_force_N)),
        "shear_stress_Pa": tester.shear_stress_Pa(float(diagnostics.lid_axial_torque_Nm)),
        "lid_height_m": height,
        "bulk_density_kg_per_m3": tester.bulk_density_kg_per_m3(height),
        "kinetic_energy_J": float(diagnostics.kinetic_energy_J),
        "wall_contacts": float(diagnostics.wall_contact_count),
    }


def _escaped(tester: ShearTester) -> Callable[[np.ndarray], tuple[np.ndarray, str]]:
    geometry, tolerance = tester.geometry, float(np.max(np.asarray(tester.particles.radius_m)))

    def escaped(position_m: np.ndarray) -> tuple[np.ndarray, str]:
        ids = ring_cell.escaped_from_cell(position_m, geometry, tolerance)
        return ids, f"the tester's cell {geometry.inner_radius_m:g} m <= r <= {geometry.outer_radius_m:g} m, z >= 0"

    return escaped


def _initial_state(tester: ShearTester) -> tuple[System, SimulationState]:
    """The state at t = 0 (servo at the first phase's stress), the contact list grown until it fits."""
    position = jnp.asarray(tester.initial_position_m, tester.dtype)
    lid = tester.lid_state(tester.phases[0])

    def initialized(system: System) -> SimulationState:
        return jitted_initialize(system, tester.law, tester.particles, position, dtype=tester.dtype, lid=lid)

    return grow_until_fits(tester.system, initialized)


def state_template(tester: ShearTester) -> SimulationState:
    """The structure and dtypes of the tester's state (`jax.eval_shape`: nothing is computed)."""
    position = jnp.asarray(tester.initial_position_m, tester.dtype)
    lid = tester.lid_state(tester.phases[0])
    build = functools.partial(initialize, tester.system, dtype=tester.dtype, lid=lid)
    return jax.eval_shape(build, tester.law, tester.particles, position)


def _built(config: ShearTesterConfig, show_progress: bool, log: Log) -> ShearTester:
    check_memory(config)
    tester = shear_tester.build(config, show_progress)
    lid = tester.lid
    log(
        f"shear_tester scenario, N = {tester.particles.count} particles ({lid.particle_count} in the lid), "
        f"dt = {tester.time_step_s:.4g} s (t_c = {tester.collision_time_s:.4g} s), {len(tester.phases)} phases, "
        f"lid mass {lid.mass_kg:.4g} kg, servo damping {lid.damping_per_s:g} 1/s (gain {lid.gain_m_per_N_s:.4g} m/(N s)), "
        f"{config.run.precision}; " + "; ".join(tester.notes)
    )
    return tester


@dataclasses.dataclass(frozen=True)
class TestResults:
    """A complete test's record, its phases' kinds, its yield points and their `yield_locus_report`."""

    record: TesterRecord
    phase_kinds: tuple[str, ...]
    points: tuple[MeasuredPoint, ...]
    report: dict[str, Any]


def start(
    config: ShearTesterConfig, paths: TestPaths, force: bool, show_progress: bool, log: Log
) -> tuple[Outcome, TestResults | None]:
    """Start a new test in `paths.folder` (created if needed); once complete, write its results and return them.

    Raises `ConfigError` (nothing written) if outputs exist and `force` is False, or for an invalid config.
    """
    with writer_lock(paths.run, create_folder=True):
        existing = paths.existing()
        if existing and not force:
            listed = ", ".join(str(path) for path in existing)
            message = f"output exists: {listed} (use --force to overwrite or --resume to continue)"
            raise ConfigError("--out", str(paths.folder), "a folder without a shear test", message)
        tester = _built(config, show_progress, log)
        system, state = _initial_state(tester)
        with writes_advising(_advice(paths), paths.run):
            for path in existing:
                path.unlink()
        test = _Test(tester, config, paths, uuid.uuid4().hex, canonical_config_toml(config))
        progress = _Progress(columns={name: [] for name, _, _ in RECORD_COLUMNS}, phase_end_positions=[])
        with writes_advising(_advice(paths), paths.run):
            _commit(test, system, state, tester.particles_turning(0), progress)
        outcome = _advance(test, system, state, progress, show_progress, log)
        return outcome, write_results(test, progress, log) if outcome is Outcome.COMPLETED else None


def resume(
    config: ShearTesterConfig, paths: TestPaths, show_progress: bool, log: Log
) -> tuple[Outcome, TestResults | None]:
    """Continue a test from its checkpoint (the same config required); once complete, write its results and
    return them (a complete test's results are written again).

    Raises `ConfigError` (nothing written) without a checkpoint or for a config that differs from the test's.
    """
    if not paths.checkpoint.is_file():
        message = f"--resume: no checkpoint {paths.checkpoint} to resume from (start the test without --resume)"
        raise ConfigError("--resume", str(paths.checkpoint), "an existing checkpoint", message)
    with writer_lock(paths.run):
        tester = _built(config, show_progress, log)
        checkpoint = load_checkpoint(paths.checkpoint, state_template(tester), tester.particles)
        differences = config_differences(checkpoint.config_toml, config)
        if differences:
            raise ConfigError(
                "config", "differs", "the test's config",
                "the config differs from the test's (a resumed test must use the same config):\n  " + "\n  ".join(differences),
            )
        test = _Test(tester, config, paths, checkpoint.run_id, checkpoint.config_toml)
        progress = _Progress.from_records(dict(checkpoint.records))
        system = dataclasses.replace(tester.system, contact_list=checkpoint.contact_list)
        if _current_phase(progress) == len(tester.phases):
            log(f"{paths.run} is already complete (t = {float(checkpoint.state.time_s):.6g} s)")
            return Outcome.ALREADY_COMPLETE, write_results(test, progress, log)
        log(f"resuming from step {int(checkpoint.state.step)} (t = {float(checkpoint.state.time_s):.6g} s)")
        outcome = _advance(test, system, checkpoint.state, progress, show_progress, log)
        return outcome, write_results(test, progress, log) if outcome is Outcome.COMPLETED else None


def measured_points(test_phases: tuple[Phase, ...], record: TesterRecord, config: ShearTesterConfig, chunk_s: float) -> list[MeasuredPoint]:
    """The yield points of a complete record, one per σ_sh, in the program's order."""
    program = config.program
    steady_rows = shear_tester.chunks_lasting(program.steady_window_s, chunk_s)
    peak_rows = shear_tester.chunks_lasting(program.peak_window_s, chunk_s)
    points = []
    for point in range(len(program.shear_stresses_Pa)):
        preshear = next(i for i, p in enumerate(test_phases) if p.point == point and p.kind == "preshear")
        shear = next(i for i, p in enumerate(test_phases) if p.point == point and p.kind == "shear")
        rows = record.shear_stress_Pa[record.rows_of(preshear)]
        steady = shear_tester.preshear_is_steady(rows, steady_rows, program.steady_tolerance)
        points.append(measured_point(record, preshear, shear, steady_rows, peak_rows, steady, chunk_s))
    return points


def write_results(test: _Test, progress: _Progress, log: Log) -> TestResults:
    """Write yield_locus.csv and .json of a complete test; returns them with the record."""
    record = progress.record()
    points = measured_points(test.tester.phases, record, test.config, test.chunk_s)
    report = yield_locus_report([m.point for m in points])
    report["preshear_steady"] = [m.steady for m in points]
    report["preshear_duration_s"] = [m.preshear_duration_s for m in points]
    report["run_id"] = test.run_id
    report["particle_steps"] = int(len(record.time_s) * test.config.run.steps_per_chunk * test.tester.particles.count)
    paths = test.paths
    with writes_advising(f"free space, then write the results again with `jdem shear-test CONFIG --out {paths.folder} --resume`", paths.csv):
        write_yield_locus_csv(paths.csv, points)
        write_bytes_atomically(paths.json, (json.dumps(report, indent=2, allow_nan=True) + "\n").encode(), "the yield locus JSON")
    not_steady = [i + 1 for i, m in enumerate(points) if not m.steady]
    if not_steady:
        log(f"warning: the pre-shear before point(s) {not_steady} reached [program] preshear_max_duration_s without a steady τ(t)")
    log(f"yield locus: {paths.csv}, {paths.json}")
    return TestResults(record, tuple(p.kind for p in test.tester.phases), tuple(points), report)
