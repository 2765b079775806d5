"""A ring-cell run read back: the config its run (or fields) file records, the cell geometry, and time checks.

`recorded_config` parses the config TOML that a run or fields file records
(a `CorruptFileError` if it is not valid TOML or not a config this jdem reads);
`ring_run` gives a ring-cell run's `RingRun` (its `RingRunConfig` and
`RingGeometry`, radii times `[ring] length_scale`) and refuses a
run of another scenario. `run_time_range` and `check_time_in_run` describe and
check times against the run's snapshots, within `TIME_TOLERANCE_S`.

Errors are `ConfigError`s naming the option or file they concern (`jdem`
exits with code 2). Importing this module imports `jdem.scenarios` (and JAX).
"""

from __future__ import annotations

import dataclasses
import tomllib
from pathlib import Path

from jdem.errors import ConfigError
from jdem.runs.run_file import CorruptFileError, RunFile
from jdem.scenarios import RunnableConfig, parse_config
from jdem.scenarios.ring_cell import RingRunConfig, geometry_of
from jdem.scenarios.ring_geometry import RingGeometry

TIME_TOLERANCE_S = 1e-9


@dataclasses.dataclass(frozen=True)
class RingRun:
    """A ring-cell run's config and cell geometry, from the config its run file records."""

    config: RingRunConfig
    geometry: RingGeometry

    @property
    def rotation_rad_per_s(self) -> float:
        """Ω_o = 2π f_o of the outer cylinder and bottom (rad/s)."""
        return self.geometry.rotation_rad_per_s


def recorded_config(path: Path, config_toml: str) -> RunnableConfig:
    """The config that a run or fields file at `path` records; raises `CorruptFileError` (a `ConfigError`) if it is
    not valid TOML or not a config this jdem reads."""
    try:
        return parse_config(tomllib.loads(config_toml))
    except tomllib.TOMLDecodeError as error:
        raise CorruptFileError(path, f"its recorded config (config_toml) is not valid TOML ({error})") from None
    except ConfigError as error:
        raise CorruptFileError(path, f"its recorded config is not one this jdem reads ({error})") from None


def ring_run(run: RunFile) -> RingRun:
    """The ring cell of `run`; raises `ConfigError` for another scenario or an unreadable recorded config."""
    config = recorded_config(run.path, run.config_toml)
    if config.scenario != "ring_cell":
        message = f"{run.path} is a {config.scenario!r} run, not a ring-cell run"
        raise ConfigError("run", str(run.path), "a ring-cell run", message)
    return RingRun(config=config, geometry=geometry_of(config.ring, wall_height_m=0.0))


def run_time_range(run: RunFile) -> str:
    """The run's first and last snapshot times and the snapshot count, for messages."""
    return f"{run.time_s[0]:.6g} to {run.time_s[-1]:.6g} s ({run.snapshot_count} snapshots)"


def check_time_in_run(flag: str, run: RunFile, time_s: float) -> None:
    """Raise `ConfigError` unless `time_s` lies between the run's first and last snapshot."""
    if not (run.time_s[0] - TIME_TOLERANCE_S <= time_s <= run.time_s[-1] + TIME_TOLERANCE_S):
        raise ConfigError(flag, time_s, f"a time within the run, {run_time_range(run)}")
