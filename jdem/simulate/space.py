"""Spaces: how two positions are separated, how particles wrap, and cell coordinates.

A space is a frozen, hashable dataclass (static under `jit`) with methods:

- `image(position_i, position_j) -> (image_of_j, turns)`: the image of j nearest to i, and the
  number of sector turns applied to j to get it (always 0 except in `PeriodicSector`);
- `rotate(vectors, turns)`: rotates vectors (..., 3) of a particle by `turns` sector angles
  about z (identity except in `PeriodicSector`); used for j's velocity, angular velocity and
  force when j is seen through a rotated image, and for wrapping;
- `wrap(position) -> (position, turns)`: maps positions back into the primary cell;
- `cell_grid(cutoff_m)`: the contact list's cell grid (`jdem.simulate.cells`), cached per cutoff.

Three spaces: `FreeSpace` (open, bounded only for binning), `PeriodicBox` (periodic along
chosen axes), `PeriodicSector` (a wedge 0 ≤ φ < angle about the z axis, periodic in φ: a
particle leaving through φ = angle re-enters at φ = 0 rotated by −angle).
"""

from __future__ import annotations

import dataclasses
import functools
import math

import jax.numpy as jnp
import numpy as np
from jax import Array

from jdem.simulate.cells import RegularGrid, SectorGrid


def _no_turns(position: Array) -> Array:
    return jnp.zeros(position.shape[:-1], jnp.int8)


@dataclasses.dataclass(frozen=True)
class FreeSpace:
    """Open space. `lower`/`upper` (m) bound the cell grid only: particles outside are binned into edge cells."""

    lower: tuple[float, float, float]
    upper: tuple[float, float, float]

    def image(self, position_i: Array, position_j: Array) -> tuple[Array, Array]:
        return position_j, _no_turns(position_j)

    def rotate(self, vectors: Array, turns: Array) -> Array:
        return vectors

    def wrap(self, position: Array) -> tuple[Array, Array]:
        return position, _no_turns(position)

    @functools.lru_cache(maxsize=8)
    def cell_grid(self, cutoff_m: float) -> RegularGrid:
        return RegularGrid.covering(self.lower, self.upper, cutoff_m, (False,) * 3)


@dataclasses.dataclass(frozen=True)
class PeriodicBox:
    """A box [lower, upper) (m), periodic along the axes flagged in `periodic` (minimum image)."""

    lower: tuple[float, float, float]
    upper: tuple[float, float, float]
    periodic: tuple[bool, bool, bool] = (True, True, True)

    @property
    def _size(self) -> np.ndarray:
        return np.asarray(self.upper) - np.asarray(self.lower)

    @property
    def _mask(self) -> np.ndarray:
        return np.asarray(self.periodic, dtype=float)

    def image(self, position_i: Array, position_j: Array) -> tuple[Array, Array]:
        size = jnp.asarray(self._size, position_j.dtype)
        shift = jnp.asarray(self._mask, position_j.dtype) * size * jnp.round((position_i - position_j) / size)
        return position_j + shift, _no_turns(position_j)

    def rotate(self, vectors: Array, turns: Array) -> Array:
        return vectors

    def wrap(self, position: Array) -> tuple[Array, Array]:
        """Positions mapped into [lower, upper) along the periodic axes (`periodic_remainder`)."""
        lower = jnp.asarray(self.lower, position.dtype)
        size = jnp.asarray(self._size, position.dtype)
        wrapped = lower + periodic_remainder(position - lower, size)
        return jnp.where(np.asarray(self.periodic), wrapped, position), _no_turns(position)

    @functools.lru_cache(maxsize=8)
    def cell_grid(self, cutoff_m: float) -> RegularGrid:
        return RegularGrid.covering(self.lower, self.upper, cutoff_m, self.periodic)


def periodic_remainder(shift: Array, size: Array) -> Array:
    """`jnp.mod(shift, size)` for size > 0, in [0, size), without XLA:CPU's call of libm's fmod per element.

    shift − size ⌊shift / size⌋, then one size added where rounding made it negative or subtracted where it
    reached size. For shift in [−size, 2 size), where every step's positions are (a particle moves less than
    a box in a step), each operation is exact or the rounding of an exact result that `jnp.mod` rounds too,
    so the result is `jnp.mod`'s to the bit wherever that lies in [0, size) (tests/test_periodic_box.py);
    where `jnp.mod` gives −0, a negative subnormal or size itself (a shift just below 0, whose remainder
    rounds to size: a position on the upper face, outside the box), this gives 0. Beyond that range it agrees
    with `jnp.mod` to round-off. The derivative with respect to `shift` is 1, as `jnp.mod`'s.
    """
    remainder = shift - size * jnp.floor(shift / size)
    remainder = jnp.where(remainder < 0, remainder + size, remainder)
    return jnp.where(remainder >= size, remainder - size, remainder)


def _rotated_about_z(vectors: Array, cosine: Array, sine: Array) -> Array:
    """Vectors (..., 3) rotated about the z axis by the angle whose cosine and sine (...,) are given."""
    x, y, z = vectors[..., 0], vectors[..., 1], vectors[..., 2]
    rotated_x, rotated_y = cosine * x - sine * y, sine * x + cosine * y
    return jnp.stack([rotated_x, rotated_y, jnp.broadcast_to(z, rotated_x.shape)], axis=-1)


def rotation_about_z(vectors: Array, angle_rad: Array) -> Array:
    """Rotate vectors (..., 3) by angle_rad (...,) about the z axis."""
    return _rotated_about_z(vectors, jnp.cos(angle_rad), jnp.sin(angle_rad))


@dataclasses.dataclass(frozen=True)
class PeriodicSector:
    """The wedge 0 ≤ φ < angle_rad about the z axis, periodic in φ.

    Attributes:
        angle_rad: sector angle Φ (π/2 for the paper's quarter ring).
        inner_radius_m, outer_radius_m: radial extent of the cell grid (m).
        lower_z_m, upper_z_m: vertical extent of the cell grid (m); z outside is binned into edge cells.
    """

    angle_rad: float
    inner_radius_m: float
    outer_radius_m: float
    lower_z_m: float
    upper_z_m: float

    def image(self, position_i: Array, position_j: Array) -> tuple[Array, Array]:
        """The nearest of j and its images one sector turn either way (no transcendental functions: this runs
        for every pair slot at every step)."""
        candidates = (self.rotate(position_j, jnp.int8(-1)), position_j, self.rotate(position_j, jnp.int8(1)))
        distance2 = [jnp.sum((position_i - candidate) ** 2, axis=-1) for candidate in candidates]
        minus_nearer = distance2[0] < jnp.minimum(distance2[1], distance2[2])
        plus_nearer = distance2[2] < jnp.minimum(distance2[0], distance2[1])
        turns = jnp.where(minus_nearer, -1, jnp.where(plus_nearer, 1, 0)).astype(jnp.int8)
        image = jnp.where(minus_nearer[..., None], candidates[0], jnp.where(plus_nearer[..., None], candidates[2], position_j))
        return image, turns

    def rotate(self, vectors: Array, turns: Array) -> Array:
        """Rotation by `turns` ∈ {−1, 0, 1} sector angles (the only turns that images and wraps make), with the
        cosine and sine taken once on the host."""
        cosine = jnp.where(turns == 0, 1.0, math.cos(self.angle_rad)).astype(vectors.dtype)
        sine = (turns * math.sin(self.angle_rad)).astype(vectors.dtype)
        return _rotated_about_z(vectors, cosine, sine)

    def turns(self, position: Array) -> Array:
        """(...,) int8: the sector turns that map each position into the primary sector 0 ≤ φ < Φ (0 for those
        inside; −1 for φ from Φ up to the sector's opposite direction Φ/2 + π, +1 beyond it), by the sides of
        three lines through the axis (cross products, no arctangent: this runs for every particle at every step).
        """
        x, y = position[..., 0], position[..., 1]
        above_start = y >= 0.0  # φ in [0, π] (the φ = 0 edge belongs to the sector)
        below_end = math.cos(self.angle_rad) * y - math.sin(self.angle_rad) * x < 0.0  # φ in (Φ − π, Φ)
        inside = (above_start & below_end) if self.angle_rad <= math.pi else (above_start | below_end)
        past_end = math.cos(0.5 * self.angle_rad) * y - math.sin(0.5 * self.angle_rad) * x > 0.0  # φ in (Φ/2, Φ/2 + π)
        return jnp.where(inside, 0, jnp.where(past_end, -1, 1)).astype(jnp.int8)

    def wrap(self, position: Array) -> tuple[Array, Array]:
        turns = self.turns(position)
        return self.rotate(position, turns), turns

    @functools.lru_cache(maxsize=8)
    def cell_grid(self, cutoff_m: float) -> SectorGrid:
        """Rings of the grid from `inner_radius_m`, which must be below every particle's radius."""
        return SectorGrid.covering(
            self.inner_radius_m, self.outer_radius_m, self.angle_rad, self.lower_z_m, self.upper_z_m, cutoff_m
        )


Space = FreeSpace | PeriodicBox | PeriodicSector
