"""The calibration's start: a pre-sheared steady state of the calibration cell, made once by `jdem run` and reused.

A calibration continues a sheared packing, never a fresh fill: the locus exists only in steady
shear. The start is the checkpoint of the ordinary run of the cell's config (`jdem.runs.driver`,
fill then `run.duration_s` of shear at the config's contact parameters), kept in a cache folder
under a name made from the config's full TOML (`preshear-<sha256[:16]>.h5` and its
`.checkpoint.h5`): the first calibration of a cell runs it (with its progress bar, its
checkpoints, resumable if interrupted), every later one with the same config loads it at once.
A different config (another cell, another pre-shear duration, other start parameters) is
another file. A run made by hand (`jdem run ... --out run.h5`) can be given instead
(`--start-checkpoint run.checkpoint.h5`).

**A start from a sweep** (`--start-sweep sweep/`, `sweep_start`): a pre-shear at the config's
parameters leaves a packing whose memory of them outlasts the calibration (docs/calibration.md:
at the true parameters the residual of a packing pre-sheared elsewhere still drifts after 0.6 s).
A coarse `jdem sweep` of the cell over a grid of (kc/k2, μ) shears the same packing at each
grid point as one vmapped program; `sweep_start` ranks its completed members by the misfit of
their locus to the target (`calibration.objective.locus_misfit` of the member's fields over
t ≥ `from_s`, as `jdem fields` averages them by default, on the bins with γ̇ ≥ γ̇_c of the
calibration's windows), and the calibration continues the best member's final state at that
member's parameters: a packing already sheared near the target's parameters. Its cost is the
whole sweep's particle-steps (every member's, not the chosen one's).
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
import os
import time
from pathlib import Path
from typing import Callable, TypeVar

import numpy as np

from jdem.analysis.locus import locus_bins, scaled_min_strain_rate_per_s
from jdem.errors import ConfigError, SimulationError
from jdem.runs.driver import OutputPaths, Outcome, canonical_config_toml, resume, start, toml_differences
from jdem.runs.file_safety import OutputLockedError
from jdem.runs.checkpoint import read_checkpoint_file
from jdem.runs.restart import Restart, load_restart_and_digest
from jdem.runs.run_averaging import default_window_fields
from jdem.runs.run_file import open_run
from jdem.runs.sweep import SweepPaths, member_start, read_recorded_sweep
from jdem.scenarios import RunnableConfig
from jdem.scenarios.run_config import make_schedule, resolve_time_step

from calibration.objective import locus_misfit
from calibration.targets import Target

LOCK_POLL_S = 5.0  # how often a calibration looks whether another process has finished the pre-shear it waits for
ConfigWithFilling = TypeVar("ConfigWithFilling")  # a frozen config dataclass with `run.seed` and `filling.file`


def default_cache_folder() -> Path:
    """`$XDG_CACHE_HOME/jdem/calibration_starts` (`~/.cache/...` by default)."""
    return Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "jdem" / "calibration_starts"


def preshear_paths(config: RunnableConfig, cache_folder: Path) -> OutputPaths:
    """The cached pre-shear run of `config` (module doc)."""
    key = hashlib.sha256(canonical_config_toml(config).encode()).hexdigest()[:16]
    return OutputPaths(cache_folder / f"preshear-{key}.h5")


def presheared_start(
    config: RunnableConfig, cache_folder: Path, show_progress: bool, log: Callable[[str], None], poll_s: float = LOCK_POLL_S,
) -> Path:
    """The checkpoint of the pre-sheared start of `config`, running (or finishing) its pre-shear first if needed.
    Where another process is running that pre-shear (it holds its writer's lock), waits for it, looking every
    `poll_s` seconds, then takes its start (or finishes it, if that process stopped first).

    Raises `SimulationError` if the pre-shear was interrupted (its checkpoint is kept: the next call continues it).
    """
    paths = preshear_paths(config, cache_folder)
    waiting = False
    while True:
        if cached_and_complete(config, paths):  # read as it is: calibrations side by side share it without the lock
            log(f"pre-sheared start: {paths.checkpoint} (cached)")
            return paths.checkpoint
        try:
            return _run_preshear(config, paths, show_progress, log)
        except OutputLockedError as error:
            if not waiting:
                log(f"pre-sheared start: waiting for another process to finish it ({error})")
                waiting = True
            time.sleep(poll_s)


def _run_preshear(config: RunnableConfig, paths: OutputPaths, show_progress: bool, log: Callable[[str], None]) -> Path:
    """Run (or finish) the pre-shear of `config` into `paths` under its writer's lock; its checkpoint."""
    if paths.checkpoint.exists():
        outcome = resume(config, paths, show_progress, log)
        if outcome is Outcome.ALREADY_COMPLETE:
            log(f"pre-sheared start: {paths.checkpoint} (cached)")
    else:
        log(f"pre-sheared start: not cached; running the config's run ({config.run.duration_s:g} s of shear) into {paths.run}")
        outcome = start(config, paths, force=False, show_progress=show_progress, log=log)
    if outcome is Outcome.INTERRUPTED:
        raise SimulationError(f"the pre-shear run {paths.run} was interrupted; run the calibration again to continue it")
    return paths.checkpoint


def cached_and_complete(config: RunnableConfig, paths: OutputPaths) -> bool:
    """Whether the run of `config` at `paths` is complete, read without its writer's lock: a complete run is
    written no more, and a checkpoint is replaced atomically, so any number of readers may share it while
    one process finishes another run. Its checkpoint must hold `config` (its canonical TOML) with every
    chunk done; anything else (no checkpoint, another config, an unfinished or unreadable one) is False,
    and the caller resumes it under the lock as usual."""
    if not paths.checkpoint.is_file():
        return False
    try:
        _, metadata = read_checkpoint_file(paths.checkpoint)
    except (ConfigError, OSError):  # unreadable or corrupt (CorruptFileError is a ConfigError)
        return False
    time_step_s, _ = resolve_time_step(config.contact, config.particles, config.run.time_step_s)
    chunk_count = make_schedule(config.run, time_step_s).chunk_count
    return metadata.get("config_toml") == canonical_config_toml(config) and int(metadata.get("chunks_done", -1)) == chunk_count


def other_fill(config: ConfigWithFilling, seed: int) -> ConfigWithFilling:
    """`config` (a ring cell's or a tester's) at `run.seed = seed`, filled into the cache (a `[filling] file` holds
    the config's own seed's packing)."""
    return dataclasses.replace(config, run=dataclasses.replace(config.run, seed=seed), filling=dataclasses.replace(config.filling, file=None))


def file_sha256(path: Path) -> str:
    """The SHA-256 of the file at `path` (hex)."""
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


@dataclasses.dataclass(frozen=True)
class CalibrationStart:
    """Where a calibration starts.

    Attributes:
        restart: the state it continues, with its config (whose `[contact]` gives the default start values).
        source: what it was read from, for the log and result.json (a checkpoint path, or a sweep's member).
        sha256: the SHA-256 of the file it was read from (a resume must find the same).
        particle_steps: what making it cost (counted in the calibration's forward-run equivalents).
        ranking: for a start from a sweep, the members' `RankedMember`s, best first; else empty.
    """

    restart: Restart
    source: str
    sha256: str
    particle_steps: int
    ranking: tuple["RankedMember", ...] = ()


def checkpoint_start(checkpoint: Path) -> CalibrationStart:
    """The start from a run's checkpoint (the cached pre-shear or `--start-checkpoint`); its cost is its steps."""
    restart, sha256 = load_restart_and_digest(checkpoint)  # the state and its file's digest from one read
    steps = round(float(restart.state.time_s) / float(restart.system.time_step_s))
    return CalibrationStart(restart, str(checkpoint), sha256, steps * restart.particles.count)


@dataclasses.dataclass(frozen=True)
class RankedMember:
    """A sweep member as a candidate start: its label, parameters, usable bins and misfit to the target
    (`locus_misfit`; inf where no bin is usable)."""

    label: str
    kc_over_k2: float
    mu: float
    bins: int
    misfit: float


def sweep_start(
    folder: Path, cell: RunnableConfig, target: Target, from_s: float | None, log: Callable[[str], None]
) -> CalibrationStart:
    """The start from the best member of the ring-cell sweep in `folder` (module doc).

    Args:
        folder: a completed `jdem sweep` of the calibration cell.
        cell: the calibration cell's config (`--config`): the sweep's must be the same outside `[contact]` and `[run]`.
        target: the target as the calibration compares it (model units, with its standard deviations).
        from_s: the members' locus is averaged over t ≥ this (s); None: the second half of the sweep's run.
        log: where the ranking is written.

    Raises `ConfigError` for a folder that is not a sweep of a ring cell, a sweep of another cell, a window
    without snapshots, or a sweep none of whose members has a bin inside the target's pressure range.
    """
    sweep = read_recorded_sweep(folder)  # one read: the plan, the members' states and the digest from the same bytes
    plan = sweep.plan
    config = plan.config
    if config.scenario != "ring_cell":
        raise ConfigError("--start-sweep scenario", config.scenario, '"ring_cell" (a calibration needs a locus)')
    differences = [
        line for line in toml_differences(canonical_config_toml(config), canonical_config_toml(cell), stored_as="the sweep")
        if not line.startswith(("contact.", "run."))
    ]
    if differences:
        allowed = "a sweep of the --config cell (the same outside [contact] and [run])"
        message = f"invalid --start-sweep {folder}: its cell is not the --config cell:\n  " + "\n  ".join(differences)
        raise ConfigError("--start-sweep", str(folder), allowed, message)
    window_start_s = 0.5 * config.run.duration_s if from_s is None else from_s
    min_rate = scaled_min_strain_rate_per_s(config.ring.rotation_frequency_per_s, config.ring.split_radius_m)
    paths = SweepPaths(folder)
    ranking = []
    for member in plan.members:
        member_paths = paths.member(member)
        if member_paths.fault.exists():
            log(f"start sweep: {member.label} faulted; left out")
            continue
        with open_run(member_paths.run) as run:
            fields = default_window_fields(run, window_start_s)
        misfit, count = locus_misfit(locus_bins(fields, min_rate), target)
        contact = member.config.contact
        value = float(misfit) if float(count) > 0 else math.inf
        ranking.append(RankedMember(member.label, contact.adhesive_over_elastic, contact.friction_coefficient, int(count), value))
    ranking.sort(key=lambda candidate: candidate.misfit)
    if not ranking or not np.isfinite(ranking[0].misfit):
        allowed = "a sweep with a member whose locus reaches into the target's pressure range"
        raise ConfigError("--start-sweep", str(folder), allowed)
    log(f"start sweep: {len(ranking)} members ranked by their locus over t >= {window_start_s:g} s (bins at >= {min_rate:.3g} 1/s):")
    for candidate in ranking:
        log(f"  {candidate.label}: kc/k2 = {candidate.kc_over_k2:g}, mu = {candidate.mu:g}, misfit {candidate.misfit:.4g} over {candidate.bins} bins")
    best = next(member for member in plan.members if member.label == ranking[0].label)
    chosen = member_start(sweep, best)
    source = f"{paths.checkpoint} member {best.label} (t = {float(chosen.restart.state.time_s):.4g} s)"
    return CalibrationStart(chosen.restart, source, sweep.checkpoint_sha256, chosen.sweep_particle_steps, tuple(ranking))
