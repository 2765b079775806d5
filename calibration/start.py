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
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path
from typing import Callable

from jdem.runs.driver import OutputPaths, Outcome, canonical_config_toml, resume, start
from jdem.errors import SimulationError
from jdem.scenarios import RunnableConfig


def default_cache_folder() -> Path:
    """`$XDG_CACHE_HOME/jdem/calibration_starts` (`~/.cache/...` by default)."""
    return Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "jdem" / "calibration_starts"


def preshear_paths(config: RunnableConfig, cache_folder: Path) -> OutputPaths:
    """The cached pre-shear run of `config` (module doc)."""
    key = hashlib.sha256(canonical_config_toml(config).encode()).hexdigest()[:16]
    return OutputPaths(cache_folder / f"preshear-{key}.h5")


def presheared_start(config: RunnableConfig, cache_folder: Path, show_progress: bool, log: Callable[[str], None]) -> Path:
    """The checkpoint of the pre-sheared start of `config`, running (or finishing) its pre-shear first if needed.

    Raises `SimulationError` if the pre-shear was interrupted (its checkpoint is kept: the next call continues it).
    """
    paths = preshear_paths(config, cache_folder)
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
