"""Analytic walls: planes and cylinders about the z axis, optionally rotating about z.

Each wall is a frozen dataclass (static under `jit`) with
`contact(position) -> (distance_m (N,), normal (N, 3), surface_velocity (N, 3))`:
the distance from a centre to the wall surface, the wall's unit normal at the
closest point pointing towards the particle, and the wall's surface velocity
there. Every wall keeps its own per-particle contact history in the engine.
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
from jax import Array

from jdem.safe_math import safe_norm, safe_unit


def _rotation_velocity(rate_rad_per_s: float, point: Array) -> Array:
    """Velocity Ω ẑ × p of a point rotating about z (m/s), shape (N, 3)."""
    return rate_rad_per_s * jnp.stack([-point[:, 1], point[:, 0], jnp.zeros_like(point[:, 0])], axis=-1)


@dataclasses.dataclass(frozen=True)
class PlaneWall:
    """The plane through `point_m` with unit `normal` (pointing into the domain).

    The plane's surface rotates about the z axis at `rotation_rad_per_s` for
    points with cylindrical radius ≥ `rotating_beyond_radius_m` and is at rest
    inside it: a split bottom (ring cell) when both are set, a plain plane at
    rest by default.
    """

    point_m: tuple[float, float, float]
    normal: tuple[float, float, float]
    rotation_rad_per_s: float = 0.0
    rotating_beyond_radius_m: float = 0.0

    def contact(self, position: Array) -> tuple[Array, Array, Array]:
        normal = jnp.broadcast_to(jnp.asarray(self.normal, position.dtype), position.shape)
        distance = jnp.sum((position - jnp.asarray(self.point_m, position.dtype)) * normal, axis=-1)
        foot = position - distance[:, None] * normal
        radius = jnp.hypot(foot[:, 0], foot[:, 1])
        rotating = (radius >= self.rotating_beyond_radius_m)[:, None]
        velocity = jnp.where(rotating, _rotation_velocity(self.rotation_rad_per_s, foot), 0.0)
        return distance, normal, velocity


@dataclasses.dataclass(frozen=True)
class CylinderWall:
    """A cylinder of `radius_m` about the z axis, rotating about z at `rotation_rad_per_s`.

    `particles_inside = True` for an outer wall (particles at r < R, normal
    pointing inwards), False for an inner wall (particles at r > R).
    """

    radius_m: float
    particles_inside: bool
    rotation_rad_per_s: float = 0.0

    def contact(self, position: Array) -> tuple[Array, Array, Array]:
        radial = position.at[:, 2].set(0.0)
        radius = safe_norm(radial)
        outward = safe_unit(radial)
        if self.particles_inside:
            distance, normal = self.radius_m - radius, -outward
        else:
            distance, normal = radius - self.radius_m, outward
        foot = self.radius_m * outward + position * jnp.array([0.0, 0.0, 1.0], position.dtype)
        return distance, normal, _rotation_velocity(self.rotation_rad_per_s, foot)


Wall = PlaneWall | CylinderWall
