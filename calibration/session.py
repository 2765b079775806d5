"""One calibration from files to files: what `jdem calibrate` runs (docs/calibration.md).

`calibrate(job, ...)`:

1. reads every target (`calibration.tester_targets.read_any_target`: a termination locus, a yield locus or a
   bulk density, by its header), refuses a normal-stress locus unless told to take σ_n as p, converts the
   units (`calibration.units.scaled`: the locus cell's scaling for a locus, the tester's for a tester target),
   averages a locus of many points in pressure bins (`calibration.targets.binned`), gives a target without
   errors the stated relative ones, and prints what it did;
2. sets up the parts (`calibration.loop.Parts`): a termination locus on the locus cell (`--config`), from its
   start (`calibration.start`: the cached pre-shear, a given checkpoint, or the best member of a sweep), with
   the cell's window (`jdem.forward.ring_window_spec`); the tester's targets on the tester (`--tester-config`),
   its pre-shear cells consolidated and pre-sheared at the start parameters (`calibration.tester_block`);
3. iterates (`calibration.loop.iterate`) with a progress bar (iteration, loss, parameters, ETA), writing
   the checkpoint and history.csv after every iteration, until the stopping rule or the iteration limit;
4. profiles the joint misfit along the worst-fixed direction (`calibration.identifiability`: 7 points, the
   parts run forward from their last state), corrects the errors by it, and writes result.json with the
   identifiability report (one entry per target and the joint one) and calibration.png with the confidence
   regions (`calibration.report`); before that, the between-sample check (`sample_check`,
   `calibration.sample_check`) runs the parts at the estimate on their own sample and on `sample_checks`
   others, and adds the spread of the estimate between samples to its errors and to the report.

Resume (`resume=True`): the checkpoint must be of the same calibration (its identity: the targets' file
digests, scalings, binning, configs, start, settings except `max_iterations`, which a resume may raise to go
on, `profile_windows` and `sample_checks`); the loop continues from its iteration bit for bit (an iteration depends only on
the checkpoint's states, z and capacities). An interrupt (Ctrl-C) loses at most the iteration in progress.
One writer: the output folder's `result.json` holds the writer lock for the whole calibration.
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
from jdem.runs.restart import Restart
from jdem.scenarios import RunnableConfig, shear_tester

from calibration.checkpoint import Templates, check_resumable, load_calibration, save_calibration
from calibration.identifiability import (
    PROFILE_STEPS,
    corrected_joint,
    errors_of_parameters,
    from_matrix,
    parameter_errors,
    poor_fit,
    profile,
    region_boundary,
    report,
    with_sample_covariance,
)
from calibration.loop import (
    CalibrationEstimate,
    LocusProgress,
    Parts,
    Progress,
    TargetEntry,
    estimate,
    finished,
    iterate,
    misfit_at,
    residual_rows,
    steady_response,
    to_z,
    with_profile_errors,
    with_sample_errors,
)
from calibration.objective import from_unconstrained, with_relative_uncertainty
from calibration.optimizer import Problem, Windows, forward_windows, make_optimizer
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
from calibration.sample_check import SampleCheck, check, spans_every_parameter
from calibration.start import CalibrationStart, checkpoint_start, file_sha256, other_fill, presheared_start, sweep_start
from calibration.targets import Target, binned
from calibration.tester_block import TesterWindows, start_cells, tester_problem
from calibration.tester_targets import KINDS, AnyTarget, YieldLocusTarget, read_any_target, with_relative_errors
from calibration.units import StressScaling, scaled

Log = Callable[[str], None]


@dataclasses.dataclass(frozen=True)
class CalibrationJob:
    """A calibration as the command line states it.

    Attributes:
        target_paths: the target CSVs (one or more; each one's kind from its header).
        config: the locus cell's run config (validated; a ring cell), needed with a termination-locus target.
        out: the output folder.
        settings: the loop's settings.
        start_kc_over_k2, start_mu: the start parameters (None: the configs' contact values, the locus cell's first).
        scaling: a locus target's stresses to the locus cell's (`StressScaling.identity()` for model units).
        normal_stress_as_pressure: take a locus target's normal stress σ_n as the mean stress p.
        drop_tensile: leave out a locus target's rows with a negative pressure (else they are an error).
        target_bins: average a locus target of more than 2 × this many points into this many pressure bins
            of equal counts (0: never).
        start_checkpoint: a pre-sheared checkpoint of the locus cell to start from (None: the cached pre-shear of `config`).
        cache_folder: where the pre-shear is cached.
        start_sweep: a `jdem sweep` folder of the cell whose best member is the start (`calibration.start.sweep_start`;
            None: the checkpoint start). Not with `start_checkpoint`.
        sweep_from_s: the members' locus is averaged over t ≥ this (s; None: the second half of their run).
        tester_config: the tester's config (a shear_tester), needed with a yield-locus or bulk-density target.
        tester_scaling: a tester target's stresses to the tester's.
    """

    target_paths: tuple[Path, ...]
    config: RunnableConfig | None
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
    tester_config: Any = None
    tester_scaling: StressScaling = StressScaling.identity()

    def __post_init__(self) -> None:
        if not self.target_paths:
            raise ConfigError("--target", "none", "at least one target CSV")
        if self.config is not None and self.config.scenario != "ring_cell":
            raise ConfigError("--config scenario", self.config.scenario, '"ring_cell" (the cell of a termination locus)')
        if self.tester_config is not None and self.tester_config.scenario != "shear_tester":
            raise ConfigError("--tester-config scenario", self.tester_config.scenario, '"shear_tester" (the cell of a yield locus)')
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


def prepared_target(job: CalibrationJob, path: Path, log: Log) -> tuple[AnyTarget, bool]:
    """The target in `path` in the model's units with its errors, as the objective compares it (module doc, step 1),
    and whether its errors were stated in the file (else they are the assumed relative ones)."""
    target = read_any_target(path, min_points=len(job.settings.free_parameters) + 1, drop_tensile=job.drop_tensile)
    log(f"target: {target.describe()}")
    if not isinstance(target, Target):
        if job.tester_config is None:
            raise ConfigError("--tester-config", "not given", f"a shear_tester config for the {target.kind.replace('_', ' ')} target {path}")
        target = scaled(target, job.tester_scaling)
        stated = target.has_errors
        if not stated:
            target = with_relative_errors(target, job.settings.stress_relative_error, job.settings.density_relative_error)
        for step in target.scalings:
            log(f"target: {step}")
        return target, stated
    if job.config is None:
        raise ConfigError("--config", "not given", f"a ring_cell config for the termination locus target {path}")
    if target.pressure_kind == "normal":
        if not job.normal_stress_as_pressure:
            message = (
                f"{path} states the normal stress σ_n, and the model's locus is |τ| against the mean stress p: "
                "give --normal-stress-as-pressure to compare σ_n with p as they stand, or convert the file"
            )
            raise ConfigError("--normal-stress-as-pressure", "not given", "given for a normal-stress target", message)
        log("target: its normal stress σ_n is taken as the mean stress p (--normal-stress-as-pressure)")
    target = scaled(target, job.scaling)
    if job.target_bins and target.count > 2 * job.target_bins:
        target = binned(target, job.target_bins)
    stated = target.shear_stress_sd_Pa is not None
    if not stated:
        target = with_relative_uncertainty(target)
    for step in target.scalings:
        log(f"target: {step}")
    return target, stated


def forward_run(target: Target, config: RunnableConfig, particle_count: int, time_step_s: float) -> ForwardRun:
    """The unit of the cost: the target's own run where it states one, else the config's run on the cell."""
    if target.run_particle_steps is not None:
        return ForwardRun(target.run_particle_steps, "target")
    return ForwardRun(particle_count * max(1, round(config.run.duration_s / time_step_s)), "config")


def calibration_start(job: CalibrationJob, target: Target, show_progress: bool, log: Log) -> CalibrationStart:
    """The start of `job`'s locus cell: the best member of its sweep, its checkpoint, or the config's cached pre-shear."""
    assert job.config is not None
    if job.start_sweep is not None:
        return sweep_start(job.start_sweep, job.config, target, job.sweep_from_s, log)
    return checkpoint_start(job.start_checkpoint or presheared_start(job.config, job.cache_folder, show_progress, log))


def locus_problem(restart: Restart, target: Target, settings: CalibrationSettings, stated: bool) -> Problem:
    """The termination locus's problem on the cell of `restart` (its window: `jdem.forward.ring_window_spec`)."""
    spec, kernel = ring_window_spec(
        restart.config, restart.state, restart.particles, settings.window_steps, settings.steps_per_frame,
        pressure_scale_Pa=settings.pressure_scale_Pa,
    )
    return Problem(spec, kernel, target, None, restart.law, restart.particles, settings, stated)


def sample_check(job: CalibrationJob, parts: Parts, progress: Progress, result: CalibrationEstimate, show_progress: bool, log: Log) -> SampleCheck | None:
    """The between-sample check at the estimate of `result` (`calibration.sample_check`): the parts on their own sample (as the
    loop left them) and on `sample_checks` others. Another sample of the locus cell is the cached pre-shear of its
    config at the next seed (`other_fill`), sheared at z for as many windows as the loop's cell was; another of the
    tester, a fresh sample from the fill of the seed after those the loop used. None without a check, and where the
    loop's iterations did not move every fitted parameter (`spans_every_parameter`: nothing to project on)."""
    settings = parts.settings
    if settings.sample_checks == 0:
        return None
    jacobian = steady_response(parts, progress)
    if not spans_every_parameter(jacobian, np.ones(jacobian.shape[0])):
        log("between-sample check: skipped, the loop's iterations did not move every fitted parameter (no steady response to project on)")
        return None
    z = result.centre_z
    log(f"between-sample check: the cells at the estimate on their own sample and {settings.sample_checks} other(s)")
    started = time.perf_counter()
    labels, rows = ["own sample"], [residual_rows(parts, progress, z)]
    windows_run = progress.iteration * (settings.relaxation_windows + settings.measured_windows)
    for offset in range(1, settings.sample_checks + 1):
        sample_parts, sample_progress, names, steps = parts, progress, [], 0
        if parts.locus is not None:
            assert job.config is not None
            seed = job.config.run.seed + offset
            start = checkpoint_start(presheared_start(other_fill(job.config, seed), job.cache_folder, show_progress, log))
            problem = locus_problem(start.restart, parts.locus.target, settings, parts.locus.measured_sd)
            windows = Windows(problem)
            timings = {"forward": 0.0, "measured": 0.0}
            system, state, _ = forward_windows(windows, start.restart.system, start.restart.state, jnp.asarray(z), windows_run, timings)
            sample_parts = dataclasses.replace(sample_parts, locus=problem, locus_windows=windows)
            sample_progress = dataclasses.replace(sample_progress, locus=LocusProgress(system, state))
            steps += start.particle_steps + windows_run * settings.window_steps * start.restart.particles.count
            names.append(f"ring cell seed {seed}")
        if parts.tester is not None:
            config = parts.tester.config
            seed = config.run.seed + settings.tester_samples + offset - 1
            tester = shear_tester.build(other_fill(config, seed), show_progress)
            sample_parts = dataclasses.replace(sample_parts, tester=dataclasses.replace(parts.tester, tester=tester, samples=(tester,), history="fresh"))
            names.append(f"tester seed {seed}")
        sample = residual_rows(sample_parts, sample_progress, z)
        labels.append(", ".join(names))
        rows.append(dataclasses.replace(sample, particle_steps=sample.particle_steps + steps))
        log(f"sample check {offset}/{settings.sample_checks} ({labels[-1]}) done")
    tester_factor = 1.0 + 1.0 / settings.tester_samples if settings.tester_history == "fresh" else 2.0
    factor = np.where(rows[0].target == parts.locus_target, 2.0, tester_factor) if parts.locus_target is not None else np.full(rows[0].count.size, tester_factor)
    return check(labels, rows, jacobian, result.target_variances, factor, time.perf_counter() - started)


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


def _label(kind: str, path: Path) -> str:
    return f"{kind.replace('_', ' ')} ({path.name})"


def _calibrate(job: CalibrationJob, resume: bool, show_progress: bool, log: Log) -> CalibrationEstimate:
    settings = job.settings
    targets, stated = zip(*(prepared_target(job, path, log) for path in job.target_paths))
    kinds = [target.kind if not isinstance(target, Target) else "termination_locus" for target in targets]
    entries = tuple(TargetEntry(kind, _label(kind, path), target.count) for kind, path, target in zip(kinds, job.target_paths, targets))
    locus_indices = [index for index, kind in enumerate(kinds) if kind == "termination_locus"]
    if len(locus_indices) > 1:
        raise ConfigError("--target", ", ".join(str(job.target_paths[i]) for i in locus_indices), "at most one termination locus per calibration")
    tester_targets = [(index, target) for index, target in enumerate(targets) if not isinstance(target, Target)]
    free = list(settings.free_index)
    optimizer = make_optimizer(settings)
    context: dict[str, Any] = {"targets": [
        {"file": str(path), "kind": kind, "description": target.describe(), "scalings": list(target.scalings)}
        for path, kind, target in zip(job.target_paths, kinds, targets)
    ]}
    identity: dict[str, Any] = {
        "targets_sha256": [file_sha256(path) for path in job.target_paths],
        "target_scalings": [list(target.scalings) for target in targets],
        "settings": {key: value for key, value in dataclasses.asdict(settings).items() if key not in ("max_iterations", "profile_windows", "sample_checks")},
    }  # max_iterations may change on a resume (it extends the calibration), and profile_windows and sample_checks (the loop does not use them)
    parts = Parts(settings, entries)
    start_kc = start_mu = None
    locus_start = None
    unit_steps = 0
    start_steps = 0
    sources: list[str] = []
    if locus_indices:
        index = locus_indices[0]
        target = targets[index]
        assert isinstance(target, Target) and job.config is not None
        start = calibration_start(job, target, show_progress, log)
        restart = start.restart
        problem = locus_problem(restart, target, settings, stated[index])
        spec = problem.spec
        parts = dataclasses.replace(parts, locus=problem, locus_windows=Windows(problem), locus_target=index)
        contact = restart.config.contact
        start_kc, start_mu = contact.adhesive_over_elastic, contact.friction_coefficient
        particle_count = int(restart.particles.radius_m.shape[0])
        unit = forward_run(target, restart.config, particle_count, float(restart.system.time_step_s))
        unit_steps += unit.particle_steps
        sources.append(unit.source)
        start_steps += start.particle_steps
        locus_start = (restart.system, restart.state)
        identity |= {"config_toml": canonical_config_toml(job.config), "start_checkpoint_sha256": start.sha256}
        if start.ranking:
            identity["start_sweep"] = {"member": start.ranking[0].label, "from_s": job.sweep_from_s}
        context["start"] = {"checkpoint": start.source, "time_s": float(restart.state.time_s), "particle_steps": start.particle_steps,
                                       "sweep_ranking": [dataclasses.asdict(candidate) for candidate in start.ranking]}
        context["cell"] = {"particles": particle_count, "time_step_s": float(restart.system.time_step_s),
                           "window": {"steps": spec.steps, "steps_per_frame": spec.steps_per_frame,
                                      "min_strain_rate_per_s": spec.min_strain_rate_per_s,
                                      "radial_bins": spec.grid.radial_bins, "height_bins": spec.grid.height_bins},
                           "normal_stress_as_pressure": job.normal_stress_as_pressure, "drop_tensile": job.drop_tensile}
        log(f"cost unit: the termination locus's forward run = {unit.particle_steps:.4g} particle-steps ("
            + ("the target's run, from its run_particle_steps column" if unit.source == "target" else "the config's run: the target does not say what made it")
            + f"); its start ({start.source}) took {start.particle_steps:.4g}")
    if tester_targets:
        tester_config = job.tester_config
        assert tester_config is not None
        problem = tester_problem(tester_config, tester_targets, settings.tester_relaxation_s, settings.tester_window_steps, show_progress,
                                 settings.tester_history, settings.tester_samples)
        parts = dataclasses.replace(parts, tester=problem, tester_windows=TesterWindows(problem, free))
        if start_kc is None:
            start_kc, start_mu = tester_config.contact.adhesive_over_elastic, tester_config.contact.friction_coefficient
        identity["tester_config_toml"] = canonical_config_toml(tester_config)
        context["tester"] = {"particles": problem.tester.particles.count, "time_step_s": problem.tester.time_step_s,
                             "preshear_cells_Pa": list(problem.cells), "relaxation_chunks": problem.relaxation_chunks,
                             "window_steps": problem.measured_steps,
                             "responses": [dataclasses.asdict(response) for response in problem.responses]}
    start_kc = start_kc if job.start_kc_over_k2 is None else job.start_kc_over_k2
    start_mu = start_mu if job.start_mu is None else job.start_mu
    z0 = to_z(start_kc, start_mu)
    identity["start"] = {"kc_over_k2": start_kc, "mu": start_mu}
    context["start"] = {"kc_over_k2": start_kc, "mu": start_mu, **context.get("start", {})}
    checkpoint_file = job.out / CHECKPOINT_FILE
    if resume:
        tester = parts.tester
        templates = Templates(
            locus_system=None if locus_start is None else locus_start[0],
            locus_state=None if locus_start is None else locus_start[1],
            tester_system=None if tester is None else tester.system_template,
            tester_state=None if tester is None else tester.state_template(),
            optimizer_state=optimizer.init(z0[free]),
        )
        saved = load_calibration(checkpoint_file, identity, templates)
        progress, compile_before, tester_start_steps = saved.progress, saved.compile_s, saved.tester_start_particle_steps
        log(f"resuming after iteration {progress.iteration}")
    else:
        locus_progress = None if locus_start is None else LocusProgress(*locus_start)
        tester_progress, tester_start_steps = (None, ()) if parts.tester is None else start_cells(parts.tester, z0, log)
        progress = Progress(z0, optimizer.init(z0[free]), (), locus_progress, tester_progress)
        compile_before = 0.0
    if parts.tester is not None:
        tester_unit = parts.tester.test_particle_steps(tester_start_steps)
        unit_steps += tester_unit
        start_steps += sum(tester_start_steps)
        log(f"cost unit: the tester's targets' forward run (a shear test at each pre-shear stress) = {tester_unit:.4g} particle-steps; "
            f"its start took {sum(tester_start_steps):.4g}")
        sources.append("tester")
    unit = ForwardRun(unit_steps, "+".join(sources))
    log(
        f"calibrating {', '.join(settings.free_parameters)} from kc/k2 = {start_kc:g}, mu = {start_mu:g} against "
        f"{len(targets)} target(s) ({', '.join(entry.label for entry in entries)}), at most {settings.max_iterations} iterations"
    )
    with tqdm(total=settings.max_iterations, initial=progress.iteration, desc="calibrating", unit="iteration",
              disable=not show_progress, file=sys.stderr) as bar:
        while not finished(settings, progress):
            before = None if progress.locus is None else progress.locus.system.contact_list
            started_s = 0.0 if progress.locus is None else float(progress.locus.state.time_s)
            progress = iterate(parts, progress, optimizer)
            if before is not None and progress.locus is not None:
                log_growth(log, progress.locus.system.contact_list.growth_since(before), started_s, "window that overflowed in the iteration")
            save_calibration(checkpoint_file, identity, progress, tester_start_steps, compile_before + parts.compile_s)
            write_bytes_atomically(job.out / HISTORY_FILE, history_csv(progress.history), "the calibration history")
            record = progress.history[-1]
            bar.update(1)
            bar.set_postfix(loss=f"{record.loss:.3g}", kc_over_k2=f"{record.estimate_kc_over_k2:.3g}",
                            mu=f"{record.estimate_mu:.3g}", quiet=progress.quiet_run)
            if not show_progress:
                log(
                    f"iteration {record.iteration}: kc/k2 = {record.kc_over_k2:.4g}, mu = {record.mu:.4g}, loss = {record.loss:.4g} "
                    f"-> estimate kc/k2 = {record.estimate_kc_over_k2:.4g}, mu = {record.estimate_mu:.4g}"
                    f"{' (design)' if record.design else ''}{' (quiet)' if record.quiet else ''}; {record.wall_s:.1f} s"
                )
    result = estimate(settings, entries, parts.locus_target, progress.history, True if parts.locus is None else parts.locus.measured_sd)
    information = [from_matrix(entry.label, matrix) for entry, matrix in zip(entries, result.target_information_z)]
    log(f"profiling the misfit along the worst-fixed direction: {len(PROFILE_STEPS)} points")
    joint_information = corrected_joint(information, ())
    profile_started = time.perf_counter()
    profile_steps = [0]

    def misfit(z: np.ndarray) -> float:
        value, steps = misfit_at(parts, progress, z, result.target_variances)
        profile_steps[0] += steps
        return value

    points = profile(
        result.centre_z, free, joint_information.worst_direction, joint_information.worst_error_z, misfit,
        lambda z: tuple(float(value) for value in from_unconstrained(jnp.asarray(z))),
    )
    profile_wall_s = time.perf_counter() - profile_started
    corrected = corrected_joint(information, points)
    kc_over_k2, mu = result.parameters["kc"].value, result.parameters["mu"].value
    result = with_profile_errors(result, parameter_errors(corrected, settings.free_parameters, kc_over_k2, mu))
    between = sample_check(job, parts, progress, result, show_progress, log)
    if between is not None:
        result = with_sample_errors(result, errors_of_parameters(settings.free_parameters, between.errors_z, kc_over_k2, mu))
        shown = ", ".join(f"{name} ± {result.parameters[name].sample_error:.3g}" for name in settings.free_parameters)
        log(f"between-sample errors: {shown} (over {len(between.samples)} samples)")
    sample_covariance = None if between is None else between.covariance_z
    given = set(kinds) | {"bulk_density" for target in targets if isinstance(target, YieldLocusTarget)
                          and any(preshear.bulk_density_kg_per_m3 is not None for preshear in target.preshears)}
    missing = [kind.replace("_", " ") for kind in KINDS if kind not in given]
    identifiability = report(information, settings.free_parameters, result.parameters["mu"].value, missing, points, sample_covariance)
    identifiability["sample_check"] = None if between is None else between.as_dict()
    identifiability["verdict"] = poor_fit(progress.history[-1].loss) + identifiability["verdict"]
    if not result.converged:
        identifiability["verdict"] = "NOT CONVERGED (the iteration limit ended the loop: the estimate is where it stopped). " + identifiability["verdict"]
    log(f"identifiability: {identifiability['verdict']}")
    run_cost = cost(progress.history, 0 if parts.locus is None else int(parts.locus.particles.radius_m.shape[0]), start_steps, unit, profile_steps[0], profile_wall_s,
                    0 if between is None else between.particle_steps, 0.0 if between is None else between.wall_s)
    document = result_document(result, settings, progress, run_cost, compile_before + parts.compile_s, context)
    document["identifiability"] = identifiability
    write_result(job.out / RESULT_FILE, document)
    regions = [(part.label, *region_boundary(result.centre_z, free, part)) for part in (*information, with_sample_covariance(corrected, sample_covariance))]
    plot = calibration_png(parts, progress, result, regions, points, identifiability["verdict"])
    write_bytes_atomically(job.out / PLOT_FILE, plot, "the calibration plot")
    return result
