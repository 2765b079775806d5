"""Averaging a time window of a run file into coarse-graining sums (`BinSums`), one snapshot at a time.

`window_indices` picks the snapshots with T0 ≤ t ≤ T1 (the `--from`/`--to`
window of `jdem fields`; a `ConfigError` naming those options if it holds no
snapshot), `material_top_m` the highest free-particle top z + a in them (the
top of the averaging grid), and `window_sums` reads the snapshots one by one,
turns each into a frame (`jdem.analysis.coarse_graining.make_frame`, contacts
padded to the window's largest count) and adds up their `frame_sums` with
`combine`, so memory does not grow with the window; the particles are the file's
radii, masses and fixed mask (`jdem.simulate.particles.spheres_from_masses`).
`fields_from_sums` turns the result into fields. With `block_count` B ≥ 2 the same pass also adds
up the sums of B consecutive blocks of the snapshots (`snapshot_blocks`), whose fields give the
batch-means standard errors of `jdem locus` (`block_stresses`); the window's own sums are added in
the same order either way, so its fields do not depend on B. `jdem.analysis.coarse_graining.square_bins_grid` is the default grid of
`jdem fields` (bins of about one mean radius a0), and `default_window_fields` the fields that
`jdem fields RUN --from T0 --to T1` computes with its defaults (that grid, a Gaussian kernel of
width a0), for a whole window in one call (`jdem sweep --locus-from`). Importing this module
imports JAX (the coarse graining).
"""

from __future__ import annotations

import math
import sys

import numpy as np
from tqdm import tqdm

from jdem.analysis.coarse_graining import (
    cell_bounds,
    square_bins_grid,
    BinSums,
    Kernel,
    ToroidalFields,
    ToroidalGrid,
    combine,
    fields_from_sums,
    frame_sums,
    make_frame,
)
from jdem.errors import ConfigError
from jdem.runs.fields_file import BlockStresses
from jdem.runs.ring_run import TIME_TOLERANCE_S, ring_run, run_time_range
from jdem.scenarios.ring_geometry import RingGeometry
from jdem.runs.run_file import RunFile
from jdem.simulate.particles import spheres_from_masses
from jdem.simulate.space import Space


def window_indices(run: RunFile, start_s: float, end_s: float | None) -> np.ndarray:
    """Indices of the snapshots with start ≤ t ≤ end (s); raises `ConfigError` naming --from/--to if there are none."""
    end = math.inf if end_s is None else end_s
    for flag, value in (("--from", start_s), ("--to", end)):
        if math.isnan(value) or value == -math.inf:
            raise ConfigError(flag, value, "a time (s)")
    if end < start_s:
        raise ConfigError("--to", end, f">= --from ({start_s:g} s)")
    times = run.time_s
    indices = np.flatnonzero((times >= start_s - TIME_TOLERANCE_S) & (times <= end + TIME_TOLERANCE_S))
    if indices.size == 0:
        window = f"--from {start_s:g}" + ("" if end_s is None else f" --to {end_s:g}")
        raise ConfigError(
            "--from/--to", window, f"a window holding at least one snapshot; the run has {run_time_range(run)}",
            f"no snapshots in the window {window} s: the run has {run_time_range(run)}",
        )
    return indices


def material_top_m(run: RunFile, indices: np.ndarray) -> float:
    """The highest top z + a of a free particle over the snapshots `indices` (m)."""
    free = ~run.fixed
    if not free.any():
        raise ConfigError("run", str(run.path), "a run with free particles")
    positions = run.dataset("particles/position")
    return max(float(np.max(positions[index, :, 2][free] + run.radius_m[free])) for index in indices)


def snapshot_blocks(indices: np.ndarray, block_count: int) -> list[np.ndarray]:
    """`indices` split into `block_count` consecutive blocks whose sizes differ by at most one (earlier blocks
    the larger); raises `ConfigError` naming --blocks unless 1 <= block_count <= the number of snapshots."""
    if not 1 <= block_count <= indices.size:
        raise ConfigError("--blocks", block_count, f"1 <= B <= {indices.size} (the window's snapshots: each block needs one)")
    return np.array_split(indices, block_count)


def window_sums(
    run: RunFile, indices: np.ndarray, grid: ToroidalGrid, kernel: Kernel, space: Space, show_progress: bool,
    block_count: int = 1,
) -> tuple[BinSums, list[BinSums]]:
    """`BinSums` of the snapshots `indices`, read and added one at a time (contacts padded to the window's most),
    and those of its `block_count` blocks (`snapshot_blocks`; an empty list for one block)."""
    blocks = snapshot_blocks(indices, block_count)
    block_of = np.repeat(np.arange(block_count), [block.size for block in blocks])
    particles = spheres_from_masses(run.radius_m, run.mass_kg, run.fixed)
    capacity = max(1, int(np.max(np.diff(run.offsets)[indices])))  # at least one (empty) slot: `frame_sums` needs C > 0

    def snapshot_sums(index: int) -> BinSums:
        snapshot = run.snapshot(int(index))
        contacts = snapshot.contacts
        frame = make_frame(
            snapshot.position_m, snapshot.velocity_m_per_s, contacts.pairs, contacts.overlap_m,
            contacts.normal_force_N, contacts.tangential_force_N, capacity, contacts.branch, contacts.max_overlap_m,
        )
        return frame_sums(frame, particles, grid, kernel, space)

    progress = tqdm(indices, desc="averaging", unit="snapshot", disable=not show_progress, file=sys.stderr)
    total: BinSums | None = None
    block_sums: list[BinSums] = []
    for position, index in enumerate(progress):
        sums = snapshot_sums(index)
        total = sums if total is None else combine(total, sums)
        if block_count > 1:
            if block_of[position] == len(block_sums):
                block_sums.append(sums)
            else:
                block_sums[-1] = combine(block_sums[-1], sums)
    assert total is not None  # `snapshot_blocks` refuses an empty window
    return total, block_sums


INCLUDE_TANGENTIAL = True  # the library's default: stress_Pa includes the (small) tangential contact stress
OCCUPIED_VOLUME_FRACTION = 0.01  # a bin with a lower volume fraction counts as empty


def window_fields(
    run: RunFile, geometry: RingGeometry, indices: np.ndarray, grid: ToroidalGrid, kernel: Kernel, show_progress: bool,
    block_count: int = 1,
) -> tuple[ToroidalFields, BlockStresses | None]:
    """The (r, z) fields of the snapshots `indices` of a ring-cell run of `geometry` (`window_sums`, then
    `fields_from_sums` within `cell_bounds`), and with `block_count` >= 2 the stresses of its blocks (else None)."""
    space = geometry.space(float(np.max(run.radius_m)), grid.height_range_m[1])
    sums, block_sums = window_sums(run, indices, grid, kernel, space, show_progress, block_count)

    def fields_of(sums: BinSums) -> ToroidalFields:
        return fields_from_sums(sums, grid, kernel, cell_bounds(geometry), INCLUDE_TANGENTIAL, OCCUPIED_VOLUME_FRACTION)

    return fields_of(sums), block_stresses([fields_of(block) for block in block_sums]) if block_sums else None


def block_stresses(block_fields: list[ToroidalFields]) -> BlockStresses:
    """The snapshot counts, p and |τ| of each block's fields, stacked on a first axis of B."""
    return BlockStresses(
        snapshot_count=np.array([int(fields.snapshot_count) for fields in block_fields]),
        pressure_Pa=np.stack([np.asarray(fields.pressure_Pa) for fields in block_fields]),
        shear_stress_Pa=np.stack([np.asarray(fields.shear_stress_Pa) for fields in block_fields]),
    )


def default_window_fields(run: RunFile, start_s: float, end_s: float | None = None) -> ToroidalFields:
    """The (r, z) fields of the snapshots start ≤ t ≤ end (s) of a ring-cell run with `jdem fields`' defaults:
    bins of a0 (`square_bins_grid`), a Gaussian kernel of width a0. Raises `ConfigError` for a run of another
    scenario or an empty window."""
    cell = ring_run(run)
    indices = window_indices(run, start_s, end_s)
    mean_radius = cell.config.particles.mean_radius_m
    grid = square_bins_grid(cell.geometry, material_top_m(run, indices), mean_radius)
    return window_fields(run, cell.geometry, indices, grid, Kernel.gaussian(mean_radius), show_progress=False)[0]
