"""One calibration from files to files: what `jdem calibrate` runs (docs/calibration.md).

`calibrate(job, ...)`:

1. reads the target (`calibration.targets.read_target`), refuses a normal-stress target unless
   told to take σ_n as p, converts its units (`calibration.units.scaled`), averages it in pressure
   bins if it has many points (`calibration.targets.binned`), and prints what it did;
2. loads the start (`calibration.start`: the cached pre-shear, a given checkpoint, or the best
   member of a sweep) and sets up the window of the cell (`jdem.forward.ring_window_spec`);
3. iterates (`calibration.optimizer.iterate`) with a progress bar (iteration, loss, parameters,
   ETA), writing the checkpoint and history.csv after every iteration, until the stopping rule
   or the iteration limit;
4. profiles the misfit along the worst-fixed direction (`calibration.identifiability`: 7 points of
   `profile_windows` forward windows branching off the last state), corrects the errors by it, and writes
   result.json with the identifiability report and calibration.png with the confidence regions
   (`calibration.report`).

Resume (`resume=True`): the checkpoint must be of the same calibration (its identity: target
file digest, scaling, binning, config, start, settings except `max_iterations`, which a resume
may raise to go on); the loop continues from its iteration
bit for bit (the iteration depends only on the checkpoint's state, z and capacities). An
interrupt (Ctrl-C) loses at most the iteration in progress. One writer: the output folder's
`result.json` holds the writer lock for the whole calibration.
"""

from __future__ import annotations

import dataclasses
import sys
import time
from pathlib import Path
from typing import Any, Callable

import jax.numpy as jnp
import numpy as np
from tqdm import tqdm

from jdem.atomic_files import write_bytes_atomically
from jdem.errors import ConfigError
from jdem.forward import ring_window_spec
from jdem.runs.driver import canonical_config_toml, log_growth
from jdem.runs.file_safety import writer_lock
from jdem.scenarios import RunnableConfig

from calibration.checkpoint import check_resumable, load_calibration, save_calibration
from calibration.identifiability import (
    PROFILE_STEPS,
    Information,
    corrected_joint,
    from_matrix,
    parameter_errors,
    profile,
    region_boundary,
    report,
)
from calibration.objective import from_unconstrained, with_relative_uncertainty
from calibration.optimizer import (
    CalibrationEstimate,
    Problem,
    Progress,
    Windows,
    estimate,
    finished,
    iterate,
    make_optimizer,
    profile_misfit,
    to_z,
    with_profile_errors,
)
from calibration.report import (
    CHECKPOINT_FILE,
    HISTORY_FILE,
    PLOT_FILE,
    RESULT_FILE,
    ForwardRun,
    calibration_png,
    cost,
    history_csv,
    result_document,
    write_result,
)
from calibration.settings import CalibrationSettings
from calibration.start import CalibrationStart, checkpoint_start, file_sha256, presheared_start, sweep_start
from calibration.targets import Target, binned, read_target
from calibration.units import StressScaling, scaled

Log = Callable[[str], None]


@dataclasses.dataclass(frozen=True)
class CalibrationJob:
    """A calibration as the command line states it.

    Attributes:
        target_path: the target CSV.
        config: the calibration cell's run config (validated; a ring cell).
        out: the output folder.
        settings: the loop's settings.
        start_kc_over_k2, start_mu: the start parameters (None: the config's contact values).
        scaling: the target's stresses to the model's (`StressScaling.identity()` for model units).
        normal_stress_as_pressure: take a target's normal stress σ_n as the mean stress p.
        drop_tensile: leave out the target's rows with a negative pressure (else they are an error).
        target_bins: average a target of more than 2 × this many points into this many pressure bins
            of equal counts (0: never).
        start_checkpoint: a pre-sheared checkpoint to start from (None: the cached pre-shear of `config`).
        cache_folder: where the pre-shear is cached.
        start_sweep: a `jdem sweep` folder of the cell whose best member is the start (`calibration.start.sweep_start`;
            None: the checkpoint start). Not with `start_checkpoint`.
        sweep_from_s: the members' locus is averaged over t ≥ this (s; None: the second half of their run).
    """

    target_path: Path
    config: RunnableConfig
    out: Path
    settings: CalibrationSettings
    start_kc_over_k2: float | None
    start_mu: float | None
    scaling: StressScaling
    normal_stress_as_pressure: bool
    drop_tensile: bool
    target_bins: int
    start_checkpoint: Path | None
    cache_folder: Path
    start_sweep: Path | None = None
    sweep_from_s: float | None = None

    def __post_init__(self) -> None:
        if self.config.scenario != "ring_cell":
            raise ConfigError("--config scenario", self.config.scenario, '"ring_cell" (a calibration needs a locus)')
        if self.start_kc_over_k2 is not None and not (np.isfinite(self.start_kc_over_k2) and self.start_kc_over_k2 >= 0.0):
            raise ConfigError("--start kc_over_k2", self.start_kc_over_k2, "a finite number >= 0")
        if self.start_mu is not None and not (np.isfinite(self.start_mu) and 0.0 < self.start_mu < 1.0):
            raise ConfigError("--start mu", self.start_mu, "a number in (0, 1)")
        if self.target_bins < 0:
            raise ConfigError("--target-bins", self.target_bins, "an integer >= 0")
        if self.start_sweep is not None and self.start_checkpoint is not None:
            raise ConfigError("--start-sweep", str(self.start_sweep), "not given with --start-checkpoint (one start)")
        if self.sweep_from_s is not None and not (np.isfinite(self.sweep_from_s) and self.sweep_from_s >= 0.0):
            raise ConfigError("--sweep-from", self.sweep_from_s, "a finite time >= 0 (s)")
        if self.sweep_from_s is not None and self.start_sweep is None:
            raise ConfigError("--sweep-from", self.sweep_from_s, "given only with --start-sweep")


def prepared_target(job: CalibrationJob, log: Log) -> Target:
    """The target in the model's units, as the objective compares it (module doc, step 1)."""
    target = read_target(job.target_path, min_points=len(job.settings.free_parameters) + 1, drop_tensile=job.drop_tensile)
    log(f"target: {target.describe()}")
    if target.pressure_kind == "normal":
        if not job.normal_stress_as_pressure:
            message = (
                f"{job.target_path} states the normal stress σ_n, and the model's locus is |τ| against the mean stress p: "
                "give --normal-stress-as-pressure to compare σ_n with p as they stand, or convert the file"
            )
            raise ConfigError("--normal-stress-as-pressure", "not given", "given for a normal-stress target", message)
        log("target: its normal stress σ_n is taken as the mean stress p (--normal-stress-as-pressure)")
    target = scaled(target, job.scaling)
    if job.target_bins and target.count > 2 * job.target_bins:
        target = binned(target, job.target_bins)
    for step in target.scalings:
        log(f"target: {step}")
    return target


def forward_run(target: Target, config: RunnableConfig, particle_count: int, time_step_s: float) -> ForwardRun:
    """The unit of the cost: the target's own run where it states one, else the config's run on the cell."""
    if target.run_particle_steps is not None:
        return ForwardRun(target.run_particle_steps, "target")
    return ForwardRun(particle_count * max(1, round(config.run.duration_s / time_step_s)), "config")


def calibration_start(job: CalibrationJob, target: Target, show_progress: bool, log: Log) -> CalibrationStart:
    """The start of `job`: the best member of its sweep, its checkpoint, or the config's cached pre-shear."""
    if job.start_sweep is not None:
        return sweep_start(job.start_sweep, job.config, target, job.sweep_from_s, log)
    return checkpoint_start(job.start_checkpoint or presheared_start(job.config, job.cache_folder, show_progress, log))


def calibrate(job: CalibrationJob, resume: bool, force: bool, show_progress: bool, log: Log) -> CalibrationEstimate:
    """Run the calibration of `job` (module doc); returns its estimate."""
    result_path = job.out / RESULT_FILE
    with writer_lock(result_path, create_folder=True):
        outputs = [job.out / name for name in (RESULT_FILE, HISTORY_FILE, PLOT_FILE, CHECKPOINT_FILE)]
        if resume:
            check_resumable(job.out / CHECKPOINT_FILE)
        elif not force and any(path.exists() for path in outputs):
            existing = ", ".join(str(path) for path in outputs if path.exists())
            raise ConfigError("--out", str(job.out), "a folder without a calibration (or --resume, or --force)", f"{existing} exist: use --resume to continue or --force to start again")
        return _calibrate(job, resume, show_progress, log)


def _calibrate(job: CalibrationJob, resume: bool, show_progress: bool, log: Log) -> CalibrationEstimate:
    target = prepared_target(job, log)
    measured_sd = target.shear_stress_sd_Pa is not None
    if not measured_sd:
        target = with_relative_uncertainty(target)
        log(f"target: {target.scalings[-1]}")
    start = calibration_start(job, target, show_progress, log)
    restart = start.restart
    settings = job.settings
    spec, kernel = ring_window_spec(
        restart.config, restart.state, restart.particles, settings.window_steps, settings.steps_per_frame,
        pressure_scale_Pa=settings.pressure_scale_Pa,
    )
    problem = Problem(spec, kernel, target, None, restart.law, restart.particles, settings, measured_sd)
    particle_count = int(restart.particles.radius_m.shape[0])
    contact = restart.config.contact
    start_kc = contact.adhesive_over_elastic if job.start_kc_over_k2 is None else job.start_kc_over_k2
    start_mu = contact.friction_coefficient if job.start_mu is None else job.start_mu
    optimizer = make_optimizer(settings)
    z0 = to_z(start_kc, start_mu)
    free = list(settings.free_index)
    identity: dict[str, Any] = {
        "target_sha256": file_sha256(job.target_path),
        "target_scalings": list(target.scalings),
        "target_points": target.count,
        "config_toml": canonical_config_toml(job.config),
        "start_checkpoint_sha256": start.sha256,
        "start": {"kc_over_k2": start_kc, "mu": start_mu},
        "settings": {key: value for key, value in dataclasses.asdict(settings).items() if key not in ("max_iterations", "profile_windows")},
    }  # max_iterations may change on a resume (it extends the calibration), and profile_windows (the loop does not use it)
    if start.ranking:
        identity["start_sweep"] = {"member": start.ranking[0].label, "from_s": job.sweep_from_s}
    context = {
        "target": {"file": str(job.target_path), "description": target.describe(), "scalings": list(target.scalings),
                   "pressure_kind": target.pressure_kind, "normal_stress_as_pressure": job.normal_stress_as_pressure,
                   "drop_tensile": job.drop_tensile,
                   "measured_sd": measured_sd, "run_particle_steps": target.run_particle_steps},
        "start": {"kc_over_k2": start_kc, "mu": start_mu, "checkpoint": start.source,
                  "time_s": float(restart.state.time_s), "particle_steps": start.particle_steps,
                  "sweep_ranking": [dataclasses.asdict(candidate) for candidate in start.ranking]},
        "cell": {"particles": particle_count, "time_step_s": float(restart.system.time_step_s),
                 "window": {"steps": spec.steps, "steps_per_frame": spec.steps_per_frame,
                            "min_strain_rate_per_s": spec.min_strain_rate_per_s,
                            "radial_bins": spec.grid.radial_bins, "height_bins": spec.grid.height_bins}},
    }
    checkpoint_file = job.out / CHECKPOINT_FILE
    if resume:
        saved = load_calibration(checkpoint_file, identity, restart.system, restart.state, optimizer.init(z0[free]))
        progress, compile_before = saved.progress, saved.compile_s
        log(f"resuming after iteration {progress.iteration}")
    else:
        progress = Progress(z0, restart.system, restart.state, optimizer.init(z0[free]), ())
        compile_before = 0.0
    unit = forward_run(target, restart.config, particle_count, float(restart.system.time_step_s))
    log(
        f"cost unit: one forward run = {unit.particle_steps:.4g} particle-steps ("
        + ("the target's run, from its run_particle_steps column" if unit.source == "target" else
           "the config's run: the target does not say what made it")
        + f"); the start ({start.source}) took {start.particle_steps:.4g}"
    )
    log(
        f"calibrating {', '.join(settings.free_parameters)} from kc/k2 = {start_kc:g}, mu = {start_mu:g}: windows of "
        f"{settings.window_steps} steps ({settings.window_steps * float(restart.system.time_step_s):.3g} s), "
        f"{settings.relaxation_windows} forward + {settings.measured_windows} differentiated per iteration, "
        f"at most {settings.max_iterations} iterations"
    )
    windows = Windows(problem)
    with tqdm(total=settings.max_iterations, initial=progress.iteration, desc="calibrating", unit="iteration",
              disable=not show_progress, file=sys.stderr) as bar:
        while not finished(settings, progress):
            before, started_s = progress.system.contact_list, float(progress.state.time_s)
            progress = iterate(problem, windows, progress, optimizer)
            log_growth(log, progress.system.contact_list.growth_since(before), started_s, "window that overflowed in the iteration")
            save_calibration(checkpoint_file, identity, progress, compile_before + windows.compile_s)
            write_bytes_atomically(job.out / HISTORY_FILE, history_csv(progress.history), "the calibration history")
            record = progress.history[-1]
            bar.update(1)
            bar.set_postfix(loss=f"{record.loss:.3g}", kc_over_k2=f"{record.estimate_kc_over_k2:.3g}",
                            mu=f"{record.estimate_mu:.3g}", quiet=progress.quiet_run)
            if not show_progress:
                log(
                    f"iteration {record.iteration}: kc/k2 = {record.kc_over_k2:.4g}, mu = {record.mu:.4g}, loss = {record.loss:.4g} "
                    f"over {record.bins:g} bins -> estimate kc/k2 = {record.estimate_kc_over_k2:.4g}, mu = {record.estimate_mu:.4g}"
                    f"{' (quiet)' if record.quiet else ''}; {record.wall_s:.1f} s"
                )
    result = estimate(settings, progress.history, measured_sd)
    parts = [information_of(result, f"termination locus ({job.target_path.name})")]
    log(f"profiling the misfit along the worst-fixed direction: {len(PROFILE_STEPS)} points of {settings.profile_windows} windows")
    profile_started = time.perf_counter()
    points = profile(
        result.centre_z, free, parts[0].worst_direction, parts[0].worst_error_z,
        lambda z: profile_misfit(problem, windows, progress, z, settings.profile_windows, result.variance),
        lambda z: tuple(float(value) for value in from_unconstrained(jnp.asarray(z))),
    )
    profile_wall_s = time.perf_counter() - profile_started
    result = with_profile_errors(result, parameter_errors(
        corrected_joint(parts, points), settings.free_parameters, result.parameters["kc"].value, result.parameters["mu"].value,
    ))
    identifiability = report(parts, settings.free_parameters, result.parameters["mu"].value, profile_points=points)
    log(f"identifiability: {identifiability['verdict']}")
    profile_steps = len(points) * settings.profile_windows * settings.window_steps * particle_count
    run_cost = cost(progress.history, particle_count, start.particle_steps, unit, profile_steps, profile_wall_s)
    document = result_document(result, settings, progress, run_cost, compile_before + windows.compile_s, context)
    document["identifiability"] = identifiability
    write_result(job.out / RESULT_FILE, document)
    regions = [(part.label, *region_boundary(result.centre_z, free, part)) for part in (*parts, corrected_joint(parts, points))]
    plot = calibration_png(target, progress, result, settings, regions, points, identifiability["verdict"])
    write_bytes_atomically(job.out / PLOT_FILE, plot, "the calibration plot")
    return result


def information_of(result: CalibrationEstimate, label: str) -> Information:
    """The information of a calibration's pooled iterations (`CalibrationEstimate.information_z`), labelled."""
    return from_matrix(label, result.information_z)
