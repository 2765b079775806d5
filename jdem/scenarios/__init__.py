"""Scenarios: what `jdem run` can simulate, each built from its typed config.

A scenario module provides a top-level config dataclass (with the sections
`[run]`, `[contact_list]`, `[particles]`, `[contact]` and its own geometry) and
a `build(config) -> Scenario`. The top-level key `scenario` of a config file
picks one (default ``"box"``); `parse_config` validates the file against that
scenario's schema and `build_scenario` builds it. The general driver
(`jdem.runs.driver`) only sees a `Scenario`.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable, Mapping, Protocol

import jax.numpy as jnp
import numpy as np

from jdem.config import ContactConfig, ParticlesConfig, from_mapping
from jdem.contact.law import ContactLaw
from jdem.simulate.engine import System
from jdem.errors import ConfigError
from jdem.simulate.particles import Particles
from jdem.scenarios.run_config import ContactListConfig, RunConfig, RunSchedule


class RunnableConfig(Protocol):
    """What every scenario's top-level config has."""

    scenario: str
    run: RunConfig
    contact_list: ContactListConfig
    particles: ParticlesConfig
    contact: ContactConfig


@dataclasses.dataclass(frozen=True)
class Scenario:
    """A built scenario: everything the driver needs to start (or resume) a run.

    Attributes:
        system: the static `System` with the initial contact-list sizes.
        law: the contact law.
        particles: per-particle properties (N,).
        initial_position_m: (N, 3) positions at t = 0 (m).
        dtype: float type of the motion and the contact history.
        schedule: chunks, snapshots and checkpoints.
        collision_time_s: t_c of the lightest pair (s).
        escaped: positions (N, 3) -> (ids of particles outside the domain, a description of the domain).
    """

    system: System
    law: ContactLaw
    particles: Particles
    initial_position_m: np.ndarray
    dtype: jnp.dtype
    schedule: RunSchedule
    collision_time_s: float
    escaped: Callable[[np.ndarray], tuple[np.ndarray, str]]


@dataclasses.dataclass(frozen=True)
class ScenarioType:
    config_class: type
    build: Callable[[Any], Scenario]


def _registry() -> dict[str, ScenarioType]:
    from jdem.scenarios import box, ring_cell

    return {
        "box": ScenarioType(box.BoxRunConfig, box.build),
        "ring_cell": ScenarioType(ring_cell.RingRunConfig, ring_cell.build),
    }


def parse_config(table: Mapping[str, Any]) -> RunnableConfig:
    """Validate a config table against the schema of its `scenario` (default "box"); raises `ConfigError`."""
    registry = _registry()
    name = table.get("scenario", "box")
    if not isinstance(name, str) or name not in registry:
        raise ConfigError("scenario", name, "one of " + ", ".join(repr(n) for n in registry))
    return from_mapping(registry[name].config_class, table)


def build_scenario(config: RunnableConfig) -> Scenario:
    """Build the scenario of a validated config; raises `ConfigError` for what only building reveals."""
    return _registry()[config.scenario].build(config)
