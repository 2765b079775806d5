"""A spatially coherent order of the particles: the Z-order (Morton order) of their cells.

The contact list holds its pairs sorted by the key i·N + j, so the pair kernel reads and adds into the
particles' arrays in the order of their indices. Where particles that touch have nearby indices, those
reads and adds hit data already in the cache; where they do not (a lattice filled row by row, a bed
tiled from copies), each pair fetches its partner from far away in memory. Numbering the particles
along a Z-order curve through the cells of a grid keeps neighbours in space near in index at every
scale (docs/performance.md, "A cell-sorted particle order").

The order is a relabelling: applied to a new packing before its first state is built (radii, positions
and any per-particle property permuted alike), it changes no physical result beyond the round-off of
summing the same forces in another order (tests/test_particle_order.py). The engine itself does not
reorder; `benchmarks.settled_bed --order` measures what a numbering costs: on its bed of 98,000 the
Z-order ran as fast as the tiled lattice order, a random numbering at 0.37-0.55 of it.
"""

from __future__ import annotations

import numpy as np

from jdem.errors import ConfigError

BITS_PER_AXIS = 21  # 3 × 21 bits of cell index in one uint64 code: 2,097,152 cells along each axis


def _spread_bits(index: np.ndarray) -> np.ndarray:
    """The bits b of each index moved to bit 3b (uint64), so that three axes interleave."""
    spread = np.zeros_like(index)
    for bit in range(BITS_PER_AXIS):
        spread |= ((index >> np.uint64(bit)) & np.uint64(1)) << np.uint64(3 * bit)
    return spread


def morton_codes(position_m: np.ndarray, cell_size_m: float) -> np.ndarray:
    """The Z-order code of each particle's cell (uint64, (N,)): cell (x, y, z) indices counted from the
    lowest position, their bits interleaved x first (x's bit b at 3b, y's at 3b + 1, z's at 3b + 2).

    Args:
        position_m: (N, 3) positions (m).
        cell_size_m: the edge of the cubic cells (m), > 0; e.g. the contact list's cell, 2 a_max + skin.
    """
    position = np.asarray(position_m, dtype=np.float64)
    if position.ndim != 2 or position.shape[1] != 3:
        raise ConfigError("position_m", f"an array of shape {position.shape}", "an (N, 3) array of positions")
    if not np.all(np.isfinite(position)):
        raise ConfigError("position_m", "non-finite values", "finite positions (m)")
    if not (np.isfinite(cell_size_m) and cell_size_m > 0.0):
        raise ConfigError("cell_size_m", cell_size_m, "a finite cell size > 0 (m)")
    if position.shape[0] == 0:
        return np.zeros(0, dtype=np.uint64)
    cell = np.floor((position - position.min(axis=0)) / cell_size_m)
    if cell.max() >= 2**BITS_PER_AXIS:
        raise ConfigError("cell_size_m", cell_size_m, f"a cell size giving at most 2^{BITS_PER_AXIS} cells along each axis")
    index = cell.astype(np.uint64)
    return _spread_bits(index[:, 0]) | (_spread_bits(index[:, 1]) << np.uint64(1)) | (_spread_bits(index[:, 2]) << np.uint64(2))


def morton_order(position_m: np.ndarray, cell_size_m: float) -> np.ndarray:
    """The permutation (int64, (N,)) that numbers the particles in the Z-order of their cells: particle
    `order[k]` becomes particle k. Ties (one cell) keep their present order."""
    return np.argsort(morton_codes(position_m, cell_size_m), kind="stable")
