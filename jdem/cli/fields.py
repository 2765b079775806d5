"""`jdem fields RUN.h5 --from T0 --out fields.h5`: coarse-grained toroidal (r, z) fields of a ring-cell run.

Averages the snapshots with T0 ≤ t ≤ T1 (`--from`, `--to`, default to the
run's end) over the sector and over time (spec section 8, paper Sect. 3.2;
docs/averaging.md): ν, C, mean overlap and force, the mean flow, γ̇ of Eq. 4
and the shear-plane angle, the stress tensor (contact normal, contact
tangential and kinetic parts and their sum), p, |τ|, q and σ_D. The snapshots
are streamed one at a time (`jdem.runs.run_averaging.window_sums`: the
`jdem.analysis.coarse_graining.frame_sums` of each, added with `combine`), so
memory does not grow with the window.

Grid: bins uniform in r over the cell, Ri ≤ r ≤ Ro, and in z from the bottom
up to the highest free-particle top in the window. `--bin-size B` (default the
mean radius a0) gives round((Ro − Ri)/B) bins in r and bins of exactly B in z
(the top rounded up to whole bins); `--radial-bins N --height-bins M` set the
counts instead (z up to the highest top). Kernel: `--kernel gaussian`
(default; standard deviation `--width`, default a0) or `--kernel bin` (the
plain bin average). The wall correction uses the analytic walls r = Ri, r = Ro
and z = 0; the free surface is not corrected. Sector angle and cell dimensions
come from the config recorded in the run file.

With `--blocks B` (B >= 2) the same pass also averages B consecutive blocks of the window's
snapshots (sizes differing by at most one) and keeps each block's p and |τ| in the file, from
which `jdem locus` gives every point's standard error by batch means (docs/averaging.md,
"Standard errors"); the window's fields are the same bits with or without blocks.

Output: fields.h5 (`jdem.runs.fields_file`, schema in docs/averaging.md). Errors (a
missing or corrupt file, a run that is not a ring-cell run, a window with no
snapshots, bad grid or kernel options, an existing output without `--force`)
are one line on stderr and exit code 2, and nothing is written.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import numpy as np

from jdem.analysis.coarse_graining import KERNEL_SHAPES, Kernel, ToroidalFields, ToroidalGrid, cell_bounds, square_bins_grid
from jdem.analysis.locus import PAPER_MIN_STRAIN_RATE_PER_S
from jdem.errors import ConfigError
from jdem.runs.fields_file import AveragingSetup, write_fields
from jdem.runs.file_safety import writer_lock
from jdem.runs.paths import check_output_path
from jdem.runs.ring_run import RingRun, ring_run, run_time_range
from jdem.runs.run_averaging import (
    INCLUDE_TANGENTIAL,
    OCCUPIED_VOLUME_FRACTION,
    material_top_m,
    window_fields,
    window_indices,
)
from jdem.runs.run_file import open_run

MILLIMETRES_PER_M = 1e3


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "fields",
        help="coarse-grained toroidal (r, z) fields of a ring-cell run over a time window",
        description="Average the snapshots of a ring-cell run in a time window over the sector and over time into "
        "toroidal (r, z) bins: volume fraction, coordination, mean overlap and force, velocity, strain rate "
        "(Eq. 4), stress tensor, p, |tau|, q and sigma_D (paper Sect. 3.2).",
    )
    parser.add_argument("run", type=Path, help="the run file (HDF5) of a ring-cell run")
    parser.add_argument("--from", dest="start_s", type=float, required=True, metavar="T0", help="average the snapshots at t >= T0 (s)")
    parser.add_argument("--to", dest="end_s", type=float, metavar="T1", help="... and t <= T1 (s); default the run's end")
    parser.add_argument("--kernel", choices=KERNEL_SHAPES, default="gaussian", help="coarse-graining kernel (default gaussian)")
    parser.add_argument("--width", type=float, metavar="W", help="the Gaussian's standard deviation in r and z (m); default the mean radius a0")
    parser.add_argument("--bin-size", type=float, metavar="B", help="bin size in r and z (m); default the mean radius a0")
    parser.add_argument("--radial-bins", type=int, metavar="N", help="number of bins in r (with --height-bins, instead of --bin-size)")
    parser.add_argument("--height-bins", type=int, metavar="M", help="number of bins in z (with --radial-bins)")
    parser.add_argument(
        "--blocks", type=int, metavar="B",
        help="also average B >= 2 consecutive blocks of the snapshots, for the standard errors of jdem locus (batch means)",
    )
    parser.add_argument("--out", type=Path, required=True, metavar="H5", help="the fields file to write (.h5)")
    parser.add_argument("--force", action="store_true", help="overwrite an existing fields file")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.set_defaults(handler=handle)


def averaging_grid(args: argparse.Namespace, cell: RingRun, top_m: float) -> ToroidalGrid:
    """The bins of the options (module doc) over Ri ≤ r ≤ Ro, 0 ≤ z ≤ the top; raises `ConfigError` for bad options."""
    geometry = cell.geometry
    inner, outer = geometry.inner_radius_m, geometry.outer_radius_m
    counts = {"--radial-bins": args.radial_bins, "--height-bins": args.height_bins}
    if any(count is not None for count in counts.values()):
        if args.bin_size is not None:
            raise ConfigError("--bin-size", args.bin_size, "either --bin-size or --radial-bins with --height-bins, not both")
        for flag, count in counts.items():
            if count is None:
                other = next(name for name in counts if name != flag)
                raise ConfigError(flag, None, f"a number of bins >= 1 (it goes with {other})")
            if count < 1:
                raise ConfigError(flag, count, "a number of bins >= 1")
        return ToroidalGrid(geometry.sector_angle_rad, (inner, outer), (0.0, top_m), args.radial_bins, args.height_bins)
    size = cell.config.particles.mean_radius_m if args.bin_size is None else args.bin_size
    if not 0.0 < size <= outer - inner:
        raise ConfigError("--bin-size", size, f"> 0 and <= Ro - Ri = {outer - inner:.6g} m")
    return square_bins_grid(geometry, top_m, size)


def averaging_kernel(args: argparse.Namespace, cell: RingRun) -> Kernel:
    """The kernel of `--kernel` and `--width`; raises `ConfigError` for a width that does not fit."""
    if args.kernel == "bin":
        if args.width is not None:
            raise ConfigError("--width", args.width, "no width with --kernel bin (the bins are the kernel)")
        return Kernel.bin()
    width = cell.config.particles.mean_radius_m if args.width is None else args.width
    if not 0.0 < width < math.inf:
        raise ConfigError("--width", width, "a standard deviation > 0 (m)")
    return Kernel.gaussian(width)


def _summary(fields: ToroidalFields) -> list[str]:
    """What the fields hold, for choosing the locus threshold."""
    occupied = np.asarray(fields.occupied)
    valid = np.asarray(fields.strain_rate_valid) & occupied
    rate = np.asarray(fields.strain_rate_per_s)[valid]
    pressure = np.asarray(fields.pressure_Pa)[occupied]
    fraction = np.asarray(fields.volume_fraction)[occupied]
    lines = [f"occupied bins: {int(occupied.sum())} of {occupied.size}; with a valid strain rate: {int(valid.sum())}"]
    if rate.size:
        qualified = int(np.sum(rate >= PAPER_MIN_STRAIN_RATE_PER_S))
        lines.append(
            f"strain rate {rate.min():.3g} to {rate.max():.3g} 1/s (median {np.median(rate):.3g}); "
            f"{qualified} bins at >= {PAPER_MIN_STRAIN_RATE_PER_S:g} 1/s"
        )
    if pressure.size:
        lines.append(
            f"pressure {pressure.min():.3g} to {pressure.max():.3g} Pa, volume fraction {fraction.min():.3g} to "
            f"{fraction.max():.3g} in the occupied bins"
        )
    return lines


def handle(args: argparse.Namespace) -> int:
    check_output_path("--out", args.out, args.force, ".h5")
    with writer_lock(args.out):  # one writer: a second `jdem fields --out` on this file refuses (exit 2)
        return _handle(args)


def _handle(args: argparse.Namespace) -> int:
    check_output_path("--out", args.out, args.force, ".h5")
    if args.out.exists() and args.run.exists() and args.out.samefile(args.run):
        raise ConfigError("--out", str(args.out), "a file other than the run file")
    with open_run(args.run) as run:
        cell = ring_run(run)
        indices = window_indices(run, args.start_s, args.end_s)
        if args.blocks is not None and not 2 <= args.blocks <= indices.size:
            raise ConfigError("--blocks", args.blocks, f"2 <= B <= {indices.size} (the window's snapshots: each block needs one)")
        block_count = 1 if args.blocks is None else args.blocks
        kernel = averaging_kernel(args, cell)
        top = material_top_m(run, indices)
        grid = averaging_grid(args, cell, top)
        geometry = cell.geometry
        times = run.time_s[indices]
        last_step = int(run.dataset("step")[indices[-1]])
        particle_count = run.particle_count
        print(
            f"ring-cell run {args.run}: {times.size} snapshots from t = {times[0]:.4g} s to {times[-1]:.4g} s "
            f"(the run: {run_time_range(run)})"
        )
        (r_lo, r_hi), (z_lo, z_hi) = grid.radius_range_m, grid.height_range_m
        width = "" if kernel.shape == "bin" else f", w = {float(kernel.radial_width_m) * MILLIMETRES_PER_M:.3g} mm"
        print(
            f"grid: {grid.radial_bins} x {grid.height_bins} bins of {grid.radial_spacing_m * MILLIMETRES_PER_M:.3g} x "
            f"{grid.height_spacing_m * MILLIMETRES_PER_M:.3g} mm over r = {r_lo * MILLIMETRES_PER_M:.4g} to "
            f"{r_hi * MILLIMETRES_PER_M:.4g} mm, z = {z_lo * MILLIMETRES_PER_M:.4g} to {z_hi * MILLIMETRES_PER_M:.4g} mm; "
            f"kernel {kernel.shape}{width}"
        )
        fields, blocks = window_fields(run, geometry, indices, grid, kernel, not args.no_progress, block_count)
        run_id = run.run_id
        config_toml = run.config_toml
    bounds = cell_bounds(geometry)
    for line in _summary(fields):
        print(line)
    if blocks is not None:
        sizes = " or ".join(map(str, sorted(set(blocks.snapshot_count.tolist()), reverse=True)))
        print(f"blocks: {blocks.count} consecutive blocks of {sizes} snapshots, for the standard errors of jdem locus")
    setup = AveragingSetup(
        run_file=str(args.run),
        run_id=run_id,
        scenario=cell.config.scenario,
        config_toml=config_toml,
        window_from_s=float(args.start_s),
        window_to_s=math.inf if args.end_s is None else float(args.end_s),
        snapshot_times_s=times,
        sector_angle_rad=grid.sector_angle_rad,
        radial_edges_m=grid.radial_edges_m,
        height_edges_m=grid.height_edges_m,
        kernel=kernel.shape,
        kernel_radial_width_m=float(kernel.radial_width_m),
        kernel_height_width_m=float(kernel.height_width_m),
        wall_inner_radius_m=bounds.inner_radius_m,
        wall_outer_radius_m=bounds.outer_radius_m,
        wall_bottom_m=bounds.bottom_m,
        include_tangential=INCLUDE_TANGENTIAL,
        occupied_volume_fraction=OCCUPIED_VOLUME_FRACTION,
        run_particle_count=particle_count,
        run_last_step=last_step,
    )
    print(f"wrote {write_fields(args.out, setup, fields, blocks)}")
    return 0
