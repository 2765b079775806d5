"""`jdem locus fields.h5 --out locus.csv --plot locus.png`: the termination locus from coarse-grained fields.

The bins that have sheared enough (paper Sect. 3.2–3.3, spec section 9):
occupied bins with a valid strain rate γ̇ ≥ γ̇_c, where γ̇_c is
`--min-strain-rate` (default the paper's 0.08 1/s); with
`--min-shear-strain S`, S / t_av (the shear t_av γ̇ a bin accumulates over the
window, t_av the time between the first and the last snapshot averaged); or with
`--scaled-paper-threshold` the paper's 0.08 1/s scaled by the wall speed at the
split, f_o Rs / (0.01 1/s · 85 mm), from the run's config (for reduced or faster
cells; `jdem.analysis.locus.scaled_min_strain_rate_per_s`). With `--surface-margin K`
only bins at least K kernel widths w_z below their column's free surface (where ν falls
to half the column's largest, `jdem.analysis.locus.free_surface_height_m`).

Fits (`jdem.analysis.locus`, least squares, standard errors from the covariance, rms
residual):
- Eq. 5, |τ| = μ* p + c2 (p/p_f)², with p_f = `--pressure-scale` (default
  200 N/m²), or with `--free-pressure-scale` the saturating form
  μ* p + c2 min(p/p_f, 1)² with p_f fitted (Eq. 5 alone cannot fix p_f:
  docs/averaging.md);
- the high-pressure form |τ| = μ* p + χ_f c_f on the points with
  p ≥ `--high-pressure-min` (default 200 N/m²), χ_f = (k2/k1 − 1)/(k2/kc + 1)
  from k1/k2 and kc/k2 (default: the run's config, recorded in the fields file);
- with `--fixed-friction MU`, the paper's two regimes at μ* = MU (the paper's 0.15):
  c2 of |τ| − μ* p = c2 (p/p_f)² on p < p_f and c = χ_f c_f, the mean of |τ| − μ* p,
  on p ≥ p_f (`jdem.analysis.locus.fit_at_fixed_friction`).
A fit with too few points is reported as such and left out.

Where the fields file has blocks (`jdem fields --blocks B`), every point carries the standard
errors of its p and |τ| by batch means (`jdem.analysis.locus.block_standard_error`): printed as
their medians, drawn as error bars, and written as the columns `shear_stress_sd_Pa` (what a
calibration target reads as the uncertainty of each |τ|) and `pressure_sd_Pa`. The fits stay
unweighted; each fit also prints its parameters' errors by batch means (every block's points fitted
on their own, `jdem.analysis.locus.block_fit_standard_errors`), which, unlike the fit's own, carry
the fluctuations the bins share.

Output: the counts and fits on stdout; `--out` CSV, one row per bin on the
locus, columns `jdem.runs.csv_files.LOCUS_CSV_COLUMNS` (SI), the standard errors where there are
blocks, and `run_particle_steps` (what the
run took, where the fields file records it: a calibration's unit of cost); `--plot` PNG in the style of Fig. 5
(`jdem.plots.locus`), with `--paper-curves` the paper's fitted curves beside
them. Errors (a missing or corrupt file, bad options, no bin on the locus, an
existing output without `--force`) are one line on stderr and exit code 2, and
nothing is written.
"""

from __future__ import annotations

import argparse
import contextlib
import math
from pathlib import Path
from typing import Callable

import numpy as np

from jdem.analysis.coarse_graining import ToroidalFields
from jdem.analysis.locus import (
    PAPER_MIN_STRAIN_RATE_PER_S,
    PAPER_PRESSURE_SCALE_PA,
    CohesiveLocusFit,
    LocusPoints,
    ParabolicLocusFit,
    block_fit_standard_errors,
    blocking_check,
    fit_at_fixed_friction,
    fit_cohesive_locus,
    fit_parabolic_locus,
    limit_adhesion_ratio,
    min_strain_rate_for_shear_per_s,
    scaled_min_strain_rate_per_s,
    select_locus_points,
)
from jdem.errors import ConfigError
from jdem.runs.csv_files import write_locus_csv
from jdem.runs.file_safety import writer_lock
from jdem.runs.fields_file import StoredFields, read_fields
from jdem.runs.paths import check_output_path
from jdem.runs.ring_run import recorded_config
from jdem.scenarios.ring_cell import geometry_of

def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "locus",
        help="the termination locus |tau| against p of the sheared bins of a fields file, and its fits",
        description="Select the bins of a fields file (jdem fields) that have sheared enough, fit |tau| against p "
        "with Eq. 5 and the high-pressure cohesion form, and plot them as in the paper's Fig. 5.",
    )
    parser.add_argument("fields", type=Path, help="the fields file (HDF5) written by jdem fields")
    threshold = parser.add_mutually_exclusive_group()
    threshold.add_argument(
        "--min-strain-rate", type=float, metavar="G",
        help=f"keep bins with strain rate >= G (1/s); default the paper's {PAPER_MIN_STRAIN_RATE_PER_S:g}",
    )
    threshold.add_argument(
        "--min-shear-strain", type=float, metavar="S", help="keep bins that sheared by >= S over the window: strain rate >= S / t_av"
    )
    threshold.add_argument(
        "--scaled-paper-threshold", action="store_true",
        help="strain rate >= 0.08 1/s x f_o Rs / (0.01 1/s x 85 mm) of the run's cell (the paper's threshold at its wall speed)",
    )
    scale = parser.add_mutually_exclusive_group()
    scale.add_argument(
        "--pressure-scale", type=float, metavar="P_F", help=f"p_f of Eq. 5 (Pa), fixed; default the paper's {PAPER_PRESSURE_SCALE_PA:g}"
    )
    scale.add_argument("--free-pressure-scale", action="store_true", help="fit p_f (with the saturating form of Eq. 5)")
    parser.add_argument(
        "--high-pressure-min", type=float, default=PAPER_PRESSURE_SCALE_PA, metavar="P",
        help=f"fit mu* p + chi_f c_f to the points with p >= P (Pa); default {PAPER_PRESSURE_SCALE_PA:g}",
    )
    parser.add_argument(
        "--fixed-friction", type=float, metavar="MU",
        help="also fit c2 (p < p_f) and chi_f c_f (p >= p_f) at mu* = MU (the paper's two regimes; paper: 0.15)",
    )
    parser.add_argument(
        "--surface-margin", type=float, metavar="K",
        help="leave out bins less than K kernel widths w_z (bin heights for the bin kernel) below the column's free "
        "surface, where the kernel averages material and air (docs/averaging.md; 2 keeps 98 %% of a Gaussian below it)",
    )
    parser.add_argument("--kc-over-k2", type=float, metavar="X", help="kc/k2 for chi_f; default the run's config")
    parser.add_argument("--k1-over-k2", type=float, metavar="Y", help="k1/k2 for chi_f; default the run's config")
    parser.add_argument("--out", type=Path, metavar="CSV", help="write the locus points to this CSV file")
    parser.add_argument("--plot", type=Path, metavar="PNG", help="plot the locus to this PNG file")
    parser.add_argument("--paper-curves", action="store_true", help="draw the paper's fitted curves in the plot")
    parser.add_argument("--force", action="store_true", help="overwrite existing output files")
    parser.set_defaults(handler=handle)


def _finite(flag: str, value: float, low: float, low_open: bool) -> float:
    """`value` checked to be finite and above `low` (strictly if `low_open`); raises `ConfigError` naming `flag`."""
    if not (math.isfinite(value) and (value > low if low_open else value >= low)):
        raise ConfigError(flag, value, f"a finite number {'>' if low_open else '>='} {low:g}")
    return value


def strain_rate_threshold(args: argparse.Namespace, stored: StoredFields) -> tuple[str, float, float]:
    """(the option that set γ̇_c, its value, γ̇_c in 1/s) from `--min-strain-rate`, `--min-shear-strain`
    or `--scaled-paper-threshold`."""
    if args.scaled_paper_threshold:
        config = recorded_config(stored.path, stored.setup.config_toml)
        if config.scenario != "ring_cell":
            raise ConfigError("--scaled-paper-threshold", config.scenario, "a fields file of a ring-cell run")
        ring = config.ring
        if ring.rotation_frequency_per_s <= 0.0:
            raise ConfigError("--scaled-paper-threshold", ring.rotation_frequency_per_s, "a run whose outer parts turn (f_o > 0)")
        split_radius = geometry_of(ring, wall_height_m=0.0).split_radius_m
        rate = scaled_min_strain_rate_per_s(ring.rotation_frequency_per_s, split_radius)
        return "--scaled-paper-threshold", rate, rate
    if args.min_shear_strain is None:
        rate = PAPER_MIN_STRAIN_RATE_PER_S if args.min_strain_rate is None else args.min_strain_rate
        return "--min-strain-rate", rate, _finite("--min-strain-rate", rate, 0.0, low_open=False)
    shear = _finite("--min-shear-strain", args.min_shear_strain, 0.0, low_open=True)
    averaging_time = stored.setup.averaging_time_s
    if averaging_time <= 0.0:
        raise ConfigError(
            "--min-shear-strain", shear,
            f"a fields file averaged over more than one snapshot ({stored.path} holds one; use --min-strain-rate)",
        )
    return "--min-shear-strain", shear, min_strain_rate_for_shear_per_s(averaging_time, shear)


def stiffness_ratios(args: argparse.Namespace, stored: StoredFields) -> tuple[float, float]:
    """(k1/k2, kc/k2): the options, or the run's config recorded in the fields file."""
    contact = recorded_config(stored.path, stored.setup.config_toml).contact
    plastic = contact.plastic_over_elastic if args.k1_over_k2 is None else args.k1_over_k2
    adhesive = contact.adhesive_over_elastic if args.kc_over_k2 is None else args.kc_over_k2
    if not 0.0 < plastic <= 1.0:
        raise ConfigError("--k1-over-k2", plastic, "0 < k1/k2 <= 1")
    return plastic, _finite("--kc-over-k2", adhesive, 0.0, low_open=False)


def _parabolic_line(fit: ParabolicLocusFit) -> str:
    scale = (
        f"p_f = {fit.pressure_scale_Pa:.4g} ± {fit.pressure_scale_error_Pa:.2g} Pa (fitted)"
        if fit.pressure_scale_fitted
        else f"p_f = {fit.pressure_scale_Pa:g} Pa (fixed)"
    )
    return (
        f"  mu* = {fit.friction:.4g} ± {fit.friction_error:.2g}, c2 = {fit.cohesion_Pa:.4g} ± {fit.cohesion_error_Pa:.2g} Pa, "
        f"{scale}; rms residual {fit.rms_residual_Pa:.3g} Pa ({fit.point_count} points)"
    )


def _cohesive_line(fit: CohesiveLocusFit) -> str:
    scale = (
        "c_f undefined (chi_f = 0)"
        if math.isnan(fit.cohesion_scale_Pa)
        else f"c_f = {fit.cohesion_scale_Pa:.4g} ± {fit.cohesion_scale_error_Pa:.2g} Pa"
    )
    return (
        f"  mu* = {fit.friction:.4g} ± {fit.friction_error:.2g}, chi_f c_f = {fit.cohesion_Pa:.4g} ± "
        f"{fit.cohesion_error_Pa:.2g} Pa, {scale}; rms residual {fit.rms_residual_Pa:.3g} Pa ({fit.point_count} points)"
    )


def _coefficients(fit: ParabolicLocusFit | CohesiveLocusFit) -> tuple[float, float]:
    """(μ*, the cohesion term) of a fit."""
    return fit.friction, fit.cohesion_Pa


def _blocking_line(points: LocusPoints) -> str:
    """The blocking check of the points' |τ| (`jdem.analysis.locus.blocking_check`), as one line."""
    if points.block_count < 4 or points.block_shear_stress_Pa is None:
        return f"  blocking check: needs --blocks >= 4 in jdem fields (these fields have {points.block_count})"
    try:
        check = blocking_check(points.block_shear_stress_Pa)
    except ValueError as error:
        return f"  blocking check: not possible ({error})"
    line = (
        f"  blocking check: merging the {check.block_count} blocks in pairs changes the median standard error of |tau| by "
        f"{check.growth * 100:+.0f} % (uncorrelated blocks: up to {check.white_noise_limit * 100:+.0f} % in 99 % of cases)"
    )
    if check.correlated:
        return line + (
            "; the blocks are correlated and the errors too small: use fewer, longer blocks or a longer window "
            "(docs/averaging.md, Standard errors)"
        )
    return line + "; consistent with uncorrelated blocks"


def _block_fit_line(points: LocusPoints, fit: Callable[[np.ndarray, np.ndarray], tuple[float, float]], names: tuple[str, str]) -> str:
    """The batch-means errors of a fit's two parameters (`block_fit_standard_errors`) as one line (points with blocks)."""
    try:
        errors = block_fit_standard_errors(points, fit)
    except ValueError as error:
        return f"    by batch means: not possible ({error})"
    return (
        f"    by batch means over {points.block_count} blocks (each block fitted): {names[0]} ± {errors[0]:.2g}, "
        f"{names[1]} ± {errors[1]:.2g} Pa"
    )


def _outputs(args: argparse.Namespace) -> list[tuple[str, Path, str]]:
    return [(flag, path, suffix) for flag, path, suffix in (("--out", args.out, ".csv"), ("--plot", args.plot, ".png")) if path is not None]


def handle(args: argparse.Namespace) -> int:
    for flag, path, suffix in _outputs(args):
        check_output_path(flag, path, args.force, suffix)
    with contextlib.ExitStack() as locks:  # one writer per output file
        for flag, path, _ in _outputs(args):
            locks.enter_context(writer_lock(path, flag))
        return _handle(args)


def _handle(args: argparse.Namespace) -> int:
    for flag, path, suffix in _outputs(args):
        check_output_path(flag, path, args.force, suffix)
    pressure_scale = None if args.free_pressure_scale else PAPER_PRESSURE_SCALE_PA if args.pressure_scale is None else args.pressure_scale
    if pressure_scale is not None:
        _finite("--pressure-scale", pressure_scale, 0.0, low_open=True)
    high_pressure_min = _finite("--high-pressure-min", args.high_pressure_min, 0.0, low_open=False)
    if args.surface_margin is not None:
        _finite("--surface-margin", args.surface_margin, 0.0, low_open=False)
    if args.fixed_friction is not None:
        _finite("--fixed-friction", args.fixed_friction, 0.0, low_open=False)
        if pressure_scale is None:
            raise ConfigError("--fixed-friction", args.fixed_friction, "a fixed p_f (not with --free-pressure-scale)")
    stored = read_fields(args.fields)
    flag, value, min_rate = strain_rate_threshold(args, stored)
    plastic, adhesive = stiffness_ratios(args, stored)
    chi = limit_adhesion_ratio(plastic, adhesive)
    setup = stored.setup
    surface_margin_m = None if args.surface_margin is None else args.surface_margin * setup.kernel_height_scale_m
    blocks = stored.blocks
    points = select_locus_points(
        ToroidalFields(**stored.arrays), min_rate, surface_margin_m,
        None if blocks is None else blocks.pressure_Pa, None if blocks is None else blocks.shear_stress_Pa,
    )
    times = setup.snapshot_times_s
    print(
        f"fields {args.fields} of {setup.run_file}: {times.size} snapshots, t = {times[0]:.4g} to {times[-1]:.4g} s "
        f"(t_av = {setup.averaging_time_s:.4g} s), {setup.kernel} kernel, {stored.bin_count} bins"
    )
    qualified = (
        f"{points.count} of {points.candidate_count} bins qualified (occupied, with a valid strain rate; "
        f"{stored.bin_count} bins in all) at strain rate >= {min_rate:.4g} 1/s"
    )
    if flag == "--min-shear-strain":
        qualified += f" (shear t_av * rate >= {value:g})"
    if surface_margin_m is not None:
        qualified += f", {points.surface_excluded_count} more left out within {surface_margin_m * 1e3:.3g} mm of the free surface"
    if points.count == 0:
        largest = float(stored.arrays["strain_rate_per_s"].max())
        raise ConfigError(
            flag, value, "a threshold that some bins reach",
            f"no bin on the locus: {qualified}; the largest strain rate is {largest:.4g} 1/s (lower {flag})",
        )
    print(qualified)
    print(
        f"pressure {points.pressure_Pa.min():.4g} to {points.pressure_Pa.max():.4g} Pa, |tau| "
        f"{points.shear_stress_Pa.min():.4g} to {points.shear_stress_Pa.max():.4g} Pa on the locus"
    )
    errors_written = points.shear_stress_sd_Pa is not None
    if points.shear_stress_sd_Pa is not None and points.pressure_sd_Pa is not None:
        print(
            f"standard errors by batch means over {points.block_count} blocks: median {np.median(points.shear_stress_sd_Pa):.3g} Pa "
            f"in |tau|, {np.median(points.pressure_sd_Pa):.3g} Pa in p"
        )
        print(_blocking_line(points))
        if not np.all(points.shear_stress_sd_Pa > 0.0):
            errors_written = False
            print(f"  {int(np.sum(points.shear_stress_sd_Pa <= 0.0))} points with a zero standard error (identical blocks): "
                  "the CSV leaves the standard errors out, so that it stays a valid calibration target")
    form = "mu* p + c2 min(p/p_f, 1)^2, p_f fitted" if pressure_scale is None else "mu* p + c2 (p/p_f)^2"
    print(f"Eq. 5, |tau| = {form}:")
    try:
        parabolic: ParabolicLocusFit | None = fit_parabolic_locus(points.pressure_Pa, points.shear_stress_Pa, pressure_scale)
        print(_parabolic_line(parabolic))
        if points.block_count:
            print(_block_fit_line(
                points, lambda p, t: _coefficients(fit_parabolic_locus(p, t, pressure_scale)), ("mu*", "c2"),
            ))
    except ValueError as error:
        parabolic = None
        print(f"  no fit: {error}")
    print(
        f"high-pressure form, |tau| = mu* p + chi_f c_f on p >= {high_pressure_min:g} Pa "
        f"(chi_f = {chi:.4g} for k1/k2 = {plastic:g}, kc/k2 = {adhesive:g}):"
    )
    try:
        cohesive: CohesiveLocusFit | None = fit_cohesive_locus(points.pressure_Pa, points.shear_stress_Pa, chi, high_pressure_min)
        print(_cohesive_line(cohesive))
        if points.block_count:
            print(_block_fit_line(
                points, lambda p, t: _coefficients(fit_cohesive_locus(p, t, chi, high_pressure_min)), ("mu*", "chi_f c_f"),
            ))
    except ValueError as error:
        cohesive = None
        print(f"  no fit: {error} (points with p >= {high_pressure_min:g} Pa; lower --high-pressure-min)")
    if args.fixed_friction is not None:
        print(f"the paper's regimes at mu* = {args.fixed_friction:g}, border p_f = {pressure_scale:g} Pa:")
        try:
            fixed = fit_at_fixed_friction(points.pressure_Pa, points.shear_stress_Pa, args.fixed_friction, chi, pressure_scale)
            scale = "c_f undefined (chi_f = 0)" if math.isnan(fixed.cohesion_scale_Pa) else f"c_f = {fixed.cohesion_scale_Pa:.4g} Pa"
            print(
                f"  c2 = {fixed.cohesion_Pa:.4g} ± {fixed.cohesion_error_Pa:.2g} Pa on p < p_f ({fixed.low_count} points, rms "
                f"{fixed.low_rms_residual_Pa:.3g} Pa); chi_f c_f = {fixed.high_cohesion_Pa:.4g} ± {fixed.high_cohesion_error_Pa:.2g} Pa "
                f"on p >= p_f ({fixed.high_count} points, rms {fixed.high_rms_residual_Pa:.3g} Pa), {scale}"
            )
        except ValueError as error:
            print(f"  no fit: {error}")
    if args.out is not None:
        write_locus_csv(args.out, points, stored.setup.run_particle_steps, with_errors=errors_written)
        print(f"wrote {args.out} ({points.count} rows)")
    if args.plot is not None:
        # matplotlib is imported only when a plot is asked for: it costs every other run its start-up time
        from jdem.plots.locus import save_locus_png

        title = (
            f"{Path(setup.run_file).name}: t = {times[0]:.3g}–{times[-1]:.3g} s, kc/k2 = {adhesive:g}, "
            f"{setup.kernel} kernel"
        )
        save_locus_png(args.plot, points, parabolic, cohesive, args.paper_curves, title)
        print(f"wrote {args.plot}")
    return 0
