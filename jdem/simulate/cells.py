"""Cell grids for the contact list: which cell a particle is in, and which cells neighbour it.

A grid has `num_cells` cells and a static neighbour table `neighbours`
(num_cells, K) int32 listing, for each cell, every cell (itself included,
each once) that may hold a particle within the cutoff of a particle in it;
short rows are padded with `num_cells`, an always-empty virtual cell. The
table is computed once on the host (numpy) and baked into the compiled
program; `cell_of(position)` is JAX.

The contact list searches the half-shell table `half_neighbours(grid)`: each unordered pair of
neighbouring cells once, and each cell in its own row (its pairs there are taken with i < j), so
that no pair of particles is tested twice.

- `RegularGrid`: a Cartesian grid, periodic along chosen axes (boxes, free space).
- `SectorGrid`: rings in r, each with its own number of angular cells (so that
  an angular cell's arc is about one cutoff at every radius), periodic in φ,
  layers in z (the ring shear cell).

Particles outside a grid are binned into its edge cells, which keeps the
search correct (only slower) as long as the grid's inner radius (sector)
is below every particle's radius.
"""

from __future__ import annotations

import dataclasses
import functools
import itertools
import math

import jax.numpy as jnp
import numpy as np
from jax import Array

from jdem.errors import ConfigError


def _pad_rows(rows: list[list[int]], fill: int) -> np.ndarray:
    width = max(len(row) for row in rows)
    table = np.full((len(rows), width), fill, dtype=np.int32)
    for index, row in enumerate(rows):
        table[index, : len(row)] = row
    return table


def _group_rows(row: np.ndarray, column: np.ndarray, num_cells: int) -> np.ndarray:
    """(num_cells, K) int32 with the `column`s of each `row` ascending, padded with `num_cells` (K: the
    longest row); the (row, column) pairs must be distinct. Vectorised, in int32: the tables of a
    10⁵-particle grid have ~10⁶ entries (a loop over cells took 10 s and 100 MB)."""
    order = np.lexsort((column, row))
    row, column = row[order], column[order]
    position = np.arange(len(row), dtype=np.int32) - np.searchsorted(row, np.arange(num_cells, dtype=np.int32))[row]
    table = np.full((num_cells, int(position.max()) + 1), num_cells, dtype=np.int32)
    table[row, position] = column
    return table


@functools.lru_cache(maxsize=16)
def symmetric_neighbours(grid: "RegularGrid | SectorGrid") -> np.ndarray:
    """(num_cells, K) int32: for each cell, every cell related to it, padded with `num_cells`.

    The relation is the grid's table made symmetric (c' neighbours c if either row lists the other),
    the one `half_neighbours` splits in halves: a search that scans the full rows and keeps the pairs
    i < j tests the same pairs (the native candidate search of `jdem.simulate.contact_list`)."""
    if isinstance(grid, RegularGrid):  # its 3 × 3 × 3 stencils, wrapped or clipped, are a symmetric relation
        return grid.neighbours
    table = grid.neighbours
    cell = np.broadcast_to(np.arange(grid.num_cells, dtype=np.int32)[:, None], table.shape)
    listed = table < grid.num_cells
    first, second = cell[listed].astype(np.int64), table[listed].astype(np.int64)
    key = np.unique(np.concatenate([first * grid.num_cells + second, second * grid.num_cells + first]))
    return _group_rows((key // grid.num_cells).astype(np.int32), (key % grid.num_cells).astype(np.int32), grid.num_cells)


@functools.lru_cache(maxsize=16)
def half_neighbours(grid: "RegularGrid | SectorGrid") -> np.ndarray:
    """(num_cells, K') int32: for each cell, itself and half of its neighbours, padded with `num_cells`.

    The relation is made symmetric (c' neighbours c if either row lists the other), and each pair of
    neighbouring cells {c, c'}, c < c', goes to the row of c if c' − c is even, else to that of c': a
    cell then keeps one of the two neighbours at each index distance d > 0 (c + d or c − d), so the
    rows hold about half of the 26 neighbours of a cubic grid, also where periodic images make the
    index distances large (assigning every pair to its lower cell would give the first cells all 26).
    """
    table = symmetric_neighbours(grid)
    cell = np.broadcast_to(np.arange(grid.num_cells, dtype=np.int32)[:, None], table.shape)
    upper = (table > cell) & (table < grid.num_cells)  # each related pair once, c < c'
    low, high = cell[upper], table[upper]
    even = (high - low) % 2 == 0
    itself = np.arange(grid.num_cells, dtype=np.int32)
    row = np.concatenate([np.where(even, low, high), itself])
    column = np.concatenate([np.where(even, high, low), itself])
    return _group_rows(row, column, grid.num_cells)


@dataclasses.dataclass(frozen=True)
class RegularGrid:
    """`dims` cells of `lengths` (m) from `lower` (m) per axis, periodic where flagged."""

    lower: tuple[float, float, float]
    lengths: tuple[float, float, float]
    dims: tuple[int, int, int]
    periodic: tuple[bool, bool, bool]

    @staticmethod
    def covering(lower, upper, cutoff_m: float, periodic) -> "RegularGrid":
        """Cells of at least `cutoff_m` covering [lower, upper]; a periodic axis needs ≥ 3 cells."""
        dims, lengths = [], []
        for axis in range(3):
            extent = upper[axis] - lower[axis]
            count = max(1, int(math.floor(extent / cutoff_m)))
            if periodic[axis] and count < 3:
                raise ConfigError(
                    f"periodic extent along {'xyz'[axis]}",
                    extent,
                    f">= 3 contact-list cutoffs = {3 * cutoff_m:.4g} m (cutoff 2 a_max + skin = {cutoff_m:.4g} m)",
                )
            dims.append(count)
            lengths.append(extent / count)
        return RegularGrid(tuple(lower), tuple(lengths), tuple(dims), tuple(periodic))

    @property
    def num_cells(self) -> int:
        return int(np.prod(self.dims))

    def cell_of(self, position_m: Array) -> Array:
        lower = jnp.asarray(self.lower, position_m.dtype)
        lengths = jnp.asarray(self.lengths, position_m.dtype)
        dims = jnp.asarray(self.dims)
        cell = jnp.clip(jnp.floor((position_m - lower) / lengths).astype(jnp.int32), 0, dims - 1)
        return (cell[..., 0] * self.dims[1] + cell[..., 1]) * self.dims[2] + cell[..., 2]

    @functools.cached_property
    def neighbours(self) -> np.ndarray:
        # one column per stencil offset, then each row sorted and its repeats padded (a periodic axis
        # of fewer than 3 cells reaches a cell through two offsets): vectorised, without (M, 27, 3)
        # temporaries (a 10⁵-particle bed has 4·10⁴ cells; the loop over cells took 10 s and 100 MB)
        dims = np.asarray(self.dims, np.int32)
        cells = np.stack(np.unravel_index(np.arange(self.num_cells, dtype=np.int32), self.dims), axis=-1).astype(np.int32)
        table = np.empty((self.num_cells, 27), np.int32)
        for column, offset in enumerate(itertools.product((-1, 0, 1), repeat=3)):
            other = cells + np.asarray(offset, np.int32)
            inside = np.all(np.asarray(self.periodic) | ((other >= 0) & (other < dims)), axis=-1)
            other = np.mod(other, dims)
            table[:, column] = np.where(inside, (other[:, 0] * dims[1] + other[:, 1]) * dims[2] + other[:, 2], self.num_cells)
        table.sort(axis=1)
        table[:, 1:][table[:, 1:] == table[:, :-1]] = self.num_cells
        table.sort(axis=1)
        width = int(np.max(np.sum(table < self.num_cells, axis=1)))
        return np.ascontiguousarray(table[:, :width])


@dataclasses.dataclass(frozen=True)
class SectorGrid:
    """Rings [r0 + k Δr, r0 + (k+1) Δr) with `angular_cells[k]` cells each over 0 ≤ φ < Φ, times z layers.

    Attributes:
        inner_radius_m, ring_width_m: r0 and Δr (m).
        angular_cells: cells per ring (rings count = len).
        sector_angle_rad: Φ.
        lower_z_m, layer_height_m, layers: z layers.
        cutoff_m: the search distance the table guarantees.
    """

    inner_radius_m: float
    ring_width_m: float
    angular_cells: tuple[int, ...]
    sector_angle_rad: float
    lower_z_m: float
    layer_height_m: float
    layers: int
    cutoff_m: float

    @staticmethod
    def covering(inner_radius_m, outer_radius_m, sector_angle_rad, lower_z_m, upper_z_m, cutoff_m) -> "SectorGrid":
        if sector_angle_rad * inner_radius_m < 2.0 * cutoff_m and sector_angle_rad < 2.0 * math.pi:
            raise ConfigError(
                "sector arc at the inner radius",
                sector_angle_rad * inner_radius_m,
                f">= 2 contact-list cutoffs = {2 * cutoff_m:.4g} m (so that a pair meets through one image only)",
            )
        rings = max(1, int(math.floor((outer_radius_m - inner_radius_m) / cutoff_m)))
        width = (outer_radius_m - inner_radius_m) / rings
        angular = tuple(
            max(1, int(math.floor(sector_angle_rad * (inner_radius_m + k * width) / cutoff_m))) for k in range(rings)
        )
        layers = max(1, int(math.floor((upper_z_m - lower_z_m) / cutoff_m)))
        return SectorGrid(
            inner_radius_m, width, angular, sector_angle_rad, lower_z_m, (upper_z_m - lower_z_m) / layers, layers, cutoff_m
        )

    @property
    def _ring_offsets(self) -> np.ndarray:
        return np.concatenate([[0], np.cumsum(self.angular_cells)]).astype(np.int32)

    @property
    def num_cells(self) -> int:
        return int(self._ring_offsets[-1]) * self.layers

    def cell_of(self, position_m: Array) -> Array:
        radius = jnp.hypot(position_m[..., 0], position_m[..., 1])
        phi = jnp.mod(jnp.arctan2(position_m[..., 1], position_m[..., 0]), 2.0 * math.pi)
        rings = len(self.angular_cells)
        ring = jnp.clip(jnp.floor((radius - self.inner_radius_m) / self.ring_width_m).astype(jnp.int32), 0, rings - 1)
        cells_in_ring = jnp.asarray(self.angular_cells, jnp.int32)[ring]
        angular = jnp.floor(phi / self.sector_angle_rad * cells_in_ring).astype(jnp.int32)
        angular = jnp.clip(angular, 0, cells_in_ring - 1)
        layer = jnp.clip(jnp.floor((position_m[..., 2] - self.lower_z_m) / self.layer_height_m).astype(jnp.int32), 0, self.layers - 1)
        return (jnp.asarray(self._ring_offsets)[ring] + angular) * self.layers + layer

    def _angular_neighbours(self, ring: int, cell: int, other_ring: int) -> list[int]:
        """Cells of `other_ring` whose φ range comes within the cutoff of cell `cell` of `ring`."""
        inner = self.inner_radius_m + min(ring, other_ring) * self.ring_width_m
        reach = math.pi if self.cutoff_m >= 2.0 * inner else 2.0 * math.asin(self.cutoff_m / (2.0 * inner))
        count, other_count = self.angular_cells[ring], self.angular_cells[other_ring]
        low = cell * self.sector_angle_rad / count - reach
        high = (cell + 1) * self.sector_angle_rad / count + reach
        if high - low >= self.sector_angle_rad:
            return list(range(other_count))
        width = self.sector_angle_rad / other_count
        first, last = math.floor(low / width), math.floor(high / width)
        return sorted({k % other_count for k in range(first, last + 1)})

    @functools.cached_property
    def neighbours(self) -> np.ndarray:
        offsets = self._ring_offsets
        rings = len(self.angular_cells)
        rows = []
        for ring in range(rings):
            for cell in range(self.angular_cells[ring]):
                columns = [
                    offsets[other] + k
                    for other in range(max(0, ring - 1), min(rings, ring + 2))
                    for k in self._angular_neighbours(ring, cell, other)
                ]
                for layer in range(self.layers):
                    layers = range(max(0, layer - 1), min(self.layers, layer + 2))
                    rows.append(sorted(int(c) * self.layers + z for c in columns for z in layers))
        return _pad_rows(rows, self.num_cells)
