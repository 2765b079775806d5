"""A run's checkpoint as an in-memory start for the forward map, the calibration and sweeps.

`load_restart(checkpoint)` reads a checkpoint (`jdem.runs.checkpoint`) and rebuilds what the
engine needs to continue from it without the driver: the config it records, the `System` with the
checkpoint's contact-list sizes, the contact law of the config, the particles and the state. The
scenario is rebuilt from the recorded config (a ring cell loads its filling from the cache, as
`jdem run --resume` does); the state and the particles are the checkpoint's, bit for bit.
`load_restart_and_digest` also gives the SHA-256 of the file, from the same one read.
"""

from __future__ import annotations

import dataclasses
import functools
from pathlib import Path

import jax
import jax.numpy as jnp

from jdem.contact.law import ContactLaw
from jdem.errors import ConfigError
from jdem.runs.checkpoint import checkpoint_from_contents, read_checkpoint_image
from jdem.runs.ring_run import recorded_config
from jdem.scenarios import RunnableConfig, Scenario, build_scenario
from jdem.simulate.engine import SimulationState, System, initialize
from jdem.simulate.particles import Particles


@dataclasses.dataclass(frozen=True)
class Restart:
    """A checkpoint ready to continue in memory.

    Attributes:
        config: the config the checkpoint records.
        system: the scenario's `System` with the checkpoint's contact-list sizes.
        law: the contact law of the config (replace it to run other parameters).
        particles: the checkpoint's particles (N,).
        state: the checkpoint's state.
    """

    config: RunnableConfig
    system: System
    law: ContactLaw
    particles: Particles
    state: SimulationState


def state_template(scenario: Scenario) -> SimulationState:
    """The structure and dtypes of the scenario's state (`jax.eval_shape`: nothing is computed)."""
    position = jnp.asarray(scenario.initial_position_m, scenario.dtype)
    build = functools.partial(initialize, scenario.system, dtype=scenario.dtype)
    return jax.eval_shape(build, scenario.law, scenario.particles, position)


def load_restart(checkpoint_file: str | Path) -> Restart:
    """The checkpoint at `checkpoint_file` as a `Restart`; raises `ConfigError` for a missing or corrupt file."""
    return load_restart_and_digest(checkpoint_file)[0]


def load_restart_and_digest(checkpoint_file: str | Path) -> tuple[Restart, str]:
    """`load_restart` and the SHA-256 of the checkpoint file's bytes (hex), both from one read of the file."""
    path = Path(checkpoint_file)
    if not path.is_file():
        raise ConfigError("checkpoint", str(path), "an existing checkpoint file (run.checkpoint.h5 beside a run)")
    arrays, metadata, sha256 = read_checkpoint_image(path)
    config = recorded_config(path, metadata["config_toml"])
    scenario = build_scenario(config)
    checkpoint = checkpoint_from_contents(path, arrays, metadata, state_template(scenario), scenario.particles)
    system = dataclasses.replace(scenario.system, contact_list=checkpoint.contact_list)
    restart = Restart(config=config, system=system, law=scenario.law, particles=checkpoint.particles, state=checkpoint.state)
    return restart, sha256
