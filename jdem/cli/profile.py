"""`jdem profile RUN.h5`: the shear band of a ring-cell run, v_φ(r) at a few heights and its error-function fit.

For each height z_k (`--heights`, m; default five between one mean diameter and
H minus one mean diameter, H the measured filling height), the free particles
with |z − z_k| ≤ `--slice-thickness`/2 (default one mean diameter) in all
snapshots from `--from` (default half the run's last time) to `--to` (default the end) are binned by r
(`--bin-width`, default one mean radius, bins spanning Ri to Ro), and each bin
averages v_φ/(Ω_o r) (each particle normalised by its own r; Ω_o from the run's
recorded config). The fit v_φ/(Ω_o r) ≈ ½ + ½ erf((r − R_c)/W) gives the band
centre R_c(z) and width W(z) with their standard errors and the rms residual
(`jdem.analysis.band_profile`). The last line compares R_c at the top slice with the
Fenistein–van Hecke surface position Rs (1 − (H/Rs)^{5/2}) for the measured H
(H is the median column top of the free particles, averaged over the snapshots
used, `jdem.scenarios.ring_geometry.surface_height_m`).

`--out` CSV: one row per height and radial bin, columns
`jdem.runs.csv_files.PROFILE_CSV_COLUMNS` (SI
units, as their names say; `nan` where a bin is empty or a fit failed; the fit
columns repeat on every row of a height). `--plot` PNG: the profiles with their
fits, and R_c(z) ± W/2 against z (`jdem.plots.band_profile`).

Errors (missing or corrupt file, not a ring-cell run, a start time outside the
run, heights outside (0, H], bad widths, existing outputs without `--force`)
are one line on stderr and exit code 2.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import operator
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from jdem.cli.options import parse_floats
from jdem.errors import ConfigError
from jdem.runs.csv_files import write_profile_csv
from jdem.runs.paths import check_output_path
from jdem.runs.ring_run import RingRun, check_time_in_run, ring_run, run_time_range
from jdem.runs.run_averaging import window_indices
from jdem.runs.run_file import RunFile, open_run
from jdem.scenarios.ring_geometry import surface_height_m

if TYPE_CHECKING:  # jdem.analysis.band_profile imports scipy: the handler imports it, not every `jdem` command
    from jdem.analysis.band_profile import ErrorFunctionFit, SliceProfiles

DEFAULT_HEIGHT_COUNT = 5
MILLIMETRES_PER_M = 1e3


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "profile",
        help="tangential velocity profiles of a ring-cell run and their error-function fit (R_c, W)",
        description="Time-averaged v_phi/(Omega_o r) in radial bins at a few heights of a ring-cell run, fitted with "
        "1/2 + 1/2 erf((r - R_c)/W): the shear band's centre R_c(z) and width W(z).",
    )
    parser.add_argument("run", type=Path, help="the run file (HDF5) of a ring-cell run")
    parser.add_argument(
        "--from", dest="start_s", type=float, metavar="T0", help="average the snapshots from T0 (s) on; default half the last time"
    )
    parser.add_argument("--to", dest="end_s", type=float, metavar="T1", help="... up to T1 (s); default the run's end")
    parser.add_argument("--heights", metavar="Z1,Z2,...", help="slice heights (m); default five from d to H - d")
    parser.add_argument("--slice-thickness", type=float, metavar="M", help="slice thickness (m); default one mean diameter")
    parser.add_argument("--bin-width", type=float, metavar="M", help="radial bin width (m), rounded to fill Ri..Ro; default a0")
    parser.add_argument("--out", type=Path, metavar="CSV", help="write the profiles and fits to this CSV file")
    parser.add_argument("--plot", type=Path, metavar="PNG", help="plot the profiles, fits and R_c(z) to this PNG file")
    parser.add_argument("--force", action="store_true", help="overwrite existing output files")
    parser.set_defaults(handler=handle)


@dataclasses.dataclass(frozen=True)
class ProfileRequest:
    """What to average: snapshot indices (from the start time on), slices (m) and radial bin edges (m)."""

    snapshot_indices: np.ndarray
    filling_height_m: float
    heights_m: np.ndarray
    slice_thickness_m: float
    bin_edges_m: np.ndarray


def _positive(flag: str, value: float | None, default: float, below: float) -> float:
    """`value` (or `default`), checked to lie in (0, below)."""
    chosen = default if value is None else value
    if not 0.0 < chosen < below:
        raise ConfigError(flag, chosen, f"> 0 and < {below:.4g} m")
    return chosen


def profile_request(run: RunFile, cell: RingRun, args: argparse.Namespace) -> ProfileRequest:
    """Validate the options against the run; raises `ConfigError` for a start time outside it or bad heights and widths."""
    start = 0.5 * float(run.time_s[-1]) if args.start_s is None else args.start_s
    check_time_in_run("--from", run, start)
    indices = window_indices(run, min(start, float(run.time_s[-1])), args.end_s)
    free = ~run.fixed
    mean_diameter = 2.0 * cell.config.particles.mean_radius_m
    geometry = cell.geometry
    columns = 2.0 * mean_diameter
    tops = [surface_height_m(run.snapshot(i).position_m[free], run.radius_m[free], geometry, columns) for i in indices]
    height = float(np.mean(tops))
    if args.heights is None:
        heights = np.linspace(mean_diameter, height - mean_diameter, DEFAULT_HEIGHT_COUNT)
        heights = heights if height > 2.0 * mean_diameter else np.array([0.5 * height])
    else:
        heights = np.sort(np.asarray(parse_floats("--heights", args.heights)))
        if heights[0] <= 0.0 or heights[-1] > height:
            allowed = f"heights (m) in (0, H], H = {height:.4g} m the measured filling height"
            raise ConfigError("--heights", args.heights, allowed)
    span = geometry.outer_radius_m - geometry.inner_radius_m
    thickness = _positive("--slice-thickness", args.slice_thickness, mean_diameter, height)
    width = _positive("--bin-width", args.bin_width, 0.5 * mean_diameter, span)
    edges = np.linspace(geometry.inner_radius_m, geometry.outer_radius_m, max(1, round(span / width)) + 1)
    return ProfileRequest(indices, height, heights, thickness, edges)


def _millimetres(value_m: float) -> str:
    return f"{value_m * MILLIMETRES_PER_M:.3g}"


def fit_and_print(profiles: SliceProfiles) -> list[ErrorFunctionFit | None]:
    """Fit each slice's profile and print the table of R_c, W and the rms residual; None where a fit failed."""
    from jdem.analysis.band_profile import BandFitError, fit_error_function

    print(f"{'z (mm)':>8} {'samples':>8} {'R_c (mm)':>16} {'W (mm)':>16} {'rms':>7}")
    fits: list[ErrorFunctionFit | None] = []
    for index, z in enumerate(profiles.heights_m):
        samples = int(profiles.sample_count[index].sum())
        try:
            fit = fit_error_function(profiles.bin_centres_m, profiles.normalised_velocity[index], profiles.sample_count[index])
        except BandFitError as error:
            fits.append(None)
            print(f"{_millimetres(z):>8} {samples:>8}  no fit: {error}")
            continue
        fits.append(fit)
        centre = f"{fit.centre_m * 1e3:.2f} ± {fit.centre_error_m * 1e3:.2f}"
        width = f"{fit.width_m * 1e3:.2f} ± {fit.width_error_m * 1e3:.2f}"
        note = "" if fit.centre_in_data else "  (R_c outside the populated bins: extrapolated)"
        print(f"{_millimetres(z):>8} {samples:>8} {centre:>16} {width:>16} {fit.residual_rms:>7.3f}{note}")
    return fits


def handle(args: argparse.Namespace) -> int:
    for flag, path, suffix in (("--out", args.out, ".csv"), ("--plot", args.plot, ".png")):
        if path is not None:
            check_output_path(flag, path, args.force, suffix)
    from jdem.analysis.band_profile import fenistein_van_hecke_surface_centre, slice_profiles  # imports scipy

    with open_run(args.run) as run:
        cell = ring_run(run)
        omega = cell.rotation_rad_per_s
        if omega == 0.0:
            raise ConfigError("run", str(args.run), "a run whose outer part rotates (ring.rotation_frequency_per_s > 0)")
        request = profile_request(run, cell, args)
        free = ~run.fixed
        profiles = functools.reduce(
            operator.add,
            (
                slice_profiles(
                    snapshot.position_m, snapshot.velocity_m_per_s, free, request.bin_edges_m, request.heights_m,
                    request.slice_thickness_m, omega,
                )
                for snapshot in map(run.snapshot, request.snapshot_indices)
            ),
        )
        times = run.time_s[request.snapshot_indices]
        print(
            f"ring-cell run {args.run}: {times.size} snapshots from t = {times[0]:.4g} s to {times[-1]:.4g} s "
            f"(the run: {run_time_range(run)})"
        )
    geometry = cell.geometry
    split, height = geometry.split_radius_m, request.filling_height_m
    print(
        f"Omega_o = {omega:.4g} rad/s; Ri, Rs, Ro = {_millimetres(geometry.inner_radius_m)}, {_millimetres(split)}, "
        f"{_millimetres(geometry.outer_radius_m)} mm; filling height H = {height * 1e3:.4g} mm (H/Rs = {height / split:.3g})"
    )
    print(
        f"fit v_phi/(Omega_o r) = 1/2 + 1/2 erf((r - R_c)/W), {request.bin_edges_m.size - 1} radial bins of "
        f"{_millimetres(request.bin_edges_m[1] - request.bin_edges_m[0])} mm, "
        f"slices {_millimetres(request.slice_thickness_m)} mm thick, free particles"
    )
    fits = fit_and_print(profiles)
    predicted = fenistein_van_hecke_surface_centre(split, height)
    top = fits[-1]
    measured = "no fit" if top is None else f"R_c = {top.centre_m * 1e3:.2f} ± {top.centre_error_m * 1e3:.2f} mm"
    beyond = " (inside the inner cylinder: beyond the relation's range)" if predicted < geometry.inner_radius_m else ""
    print(
        f"surface: {measured} at the top slice z = {_millimetres(request.heights_m[-1])} mm; Fenistein-van Hecke "
        f"(Rs - R_c)/Rs = (H/Rs)^(5/2) for H = {height * 1e3:.4g} mm: R_c = {predicted * 1e3:.2f} mm{beyond}"
    )
    if args.out is not None:
        write_profile_csv(args.out, profiles, fits)
        print(f"wrote {args.out}")
    if args.plot is not None:
        # matplotlib is imported only when a plot is asked for
        from jdem.plots.band_profile import save_band_profile_png

        title = (
            f"{args.run.name}: t = {times[0]:.3g}–{times[-1]:.3g} s, kc/k2 = {cell.config.contact.adhesive_over_elastic:g}, "
            f"H/Rs = {height / split:.2f}"
        )
        save_band_profile_png(args.plot, profiles, fits, geometry, height, predicted, title)
        print(f"wrote {args.plot}")
    return 0
