"""A box with plane walls and gravity: the bed-settling scenario of `jdem run`.

The box spans [0, size] (m) along x, y, z. Each axis is periodic or not; any
face of a non-periodic axis may carry a plane wall (`walls`, faces named
"x-", "x+", "y-", "y+", "z-", "z+"; "z-" is the bottom). Free particles with
radii drawn from `[particles]` start on a loose jittered lattice filling the
box from the bottom (`jdem.scenarios.packing.loose_lattice`) and fall under gravity.

A particle has escaped (a runtime fault) when its centre is outside the box
along a non-periodic axis.

Config sections: `[box]` (`BoxConfig`), `[run]`, `[contact_list]`
(`jdem.scenarios.run_config`), `[particles]`, `[contact]` (`jdem.config`).
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np

from jdem.config import ContactConfig, ParticlesConfig, param
from jdem.simulate.engine import System
from jdem.errors import ConfigError
from jdem.scenarios.packing import loose_lattice
from jdem.simulate.particles import make_particles, sample_radii_m
from jdem.scenarios.run_config import ContactListConfig, RunConfig, make_schedule, resolve_time_step
from jdem.scenarios import Scenario
from jdem.simulate.space import PeriodicBox
from jdem.simulate.walls import PlaneWall

FACES = ("x-", "x+", "y-", "y+", "z-", "z+")
AXES = "xyz"


@dataclasses.dataclass(frozen=True)
class BoxConfig:
    """[box]: the box, its periodic axes, its walls and gravity."""

    size_m: tuple[float, ...] = param((0.02, 0.02, 0.04), doc="edge lengths along x, y, z (m)")
    periodic: tuple[bool, ...] = param((True, True, False), doc="periodic along x, y, z")
    walls: tuple[str, ...] = param(("z-",), doc=f"faces with a plane wall, from {', '.join(FACES)}")
    gravity_m_per_s2: tuple[float, ...] = param((0.0, 0.0, -9.81), doc="gravitational acceleration (m/s²)")

    def check(self, prefix: str = "box") -> None:
        for name in ("size_m", "periodic", "gravity_m_per_s2"):
            value = getattr(self, name)
            if len(value) != 3:
                raise ConfigError(f"{prefix}.{name}", list(value), "a list of 3 values (x, y, z)")
        for axis, size in zip(AXES, self.size_m):
            if not size > 0.0:
                raise ConfigError(f"{prefix}.size_m", list(self.size_m), f"> 0 along every axis ({axis} is {size:g})")
        for face in self.walls:
            if face not in FACES:
                raise ConfigError(f"{prefix}.walls", list(self.walls), "faces from " + ", ".join(FACES))
            if self.periodic[AXES.index(face[0])]:
                allowed = f"no wall on a periodic axis ({face} is periodic)"
                raise ConfigError(f"{prefix}.walls", list(self.walls), allowed)
        if len(set(self.walls)) != len(self.walls):
            raise ConfigError(f"{prefix}.walls", list(self.walls), "each face at most once")


@dataclasses.dataclass(frozen=True)
class BoxRunConfig:
    """A complete `jdem run` config for the box scenario."""

    run: RunConfig
    box: BoxConfig
    particles: ParticlesConfig
    contact: ContactConfig
    contact_list: ContactListConfig
    scenario: str = param("box", choices=("box",), doc="which scenario this file configures")


def plane_wall(face: str, size_m: tuple[float, ...]) -> PlaneWall:
    """The plane wall on `face` of the box [0, size], its normal pointing into the box."""
    axis = AXES.index(face[0])
    point = [0.0, 0.0, 0.0]
    normal = [0.0, 0.0, 0.0]
    if face[1] == "-":
        normal[axis] = 1.0
    else:
        point[axis] = size_m[axis]
        normal[axis] = -1.0
    return PlaneWall(point_m=tuple(point), normal=tuple(normal))


def escaped_from_box(position_m: np.ndarray, size_m: tuple[float, ...], periodic: tuple[bool, ...]) -> np.ndarray:
    """Ids of particles whose centre (N, 3) is outside [0, size] along a non-periodic axis."""
    closed = ~np.asarray(periodic)
    outside = (position_m < 0.0) | (position_m > np.asarray(size_m))
    return np.flatnonzero(np.any(outside & closed, axis=-1))


def build(config: BoxRunConfig, show_progress: bool = True) -> Scenario:
    """The box scenario of `config` (`show_progress` is the scenarios' common signature: a box computes nothing first).

    Raises `ConfigError` if the particles do not fit in the box or a periodic axis is too short for the cell list.
    """
    run, box, material = config.run, config.box, config.particles
    radius_seed, placement_seed = (int(s.generate_state(1)[0]) for s in np.random.SeedSequence(run.seed).spawn(2))
    radius = sample_radii_m(run.particle_count, material.mean_radius_m, material.min_over_max_radius, radius_seed)
    time_step, collision_time = resolve_time_step(config.contact, material, run.time_step_s)
    spec = config.contact_list.spec(run.particle_count, run.skin(material), material)
    space = PeriodicBox(lower=(0.0, 0.0, 0.0), upper=tuple(box.size_m), periodic=tuple(box.periodic))
    space.cell_grid(spec.cutoff_m)  # raises ConfigError for a periodic axis shorter than 3 cells
    position = loose_lattice(radius, (0.0, 0.0, 0.0), tuple(box.size_m), placement_seed)
    dtype = jnp.dtype(run.precision)
    system = System(
        space=space,
        walls=tuple(plane_wall(face, box.size_m) for face in box.walls),
        gravity_m_per_s2=tuple(box.gravity_m_per_s2),
        time_step_s=time_step,
        contact_list=spec,
    )
    box_extent = " × ".join(f"{size:g}" for size in box.size_m)
    return Scenario(
        system=system,
        law=config.contact.law(),
        particles=make_particles(radius, material.density_kg_per_m3, dtype=dtype),
        initial_position_m=position,
        dtype=dtype,
        schedule=make_schedule(run, time_step),
        collision_time_s=collision_time,
        escaped=lambda position_m: (
            escaped_from_box(position_m, box.size_m, box.periodic),
            f"the box [0, {box_extent}] m",
        ),
    )
