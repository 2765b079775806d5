"""`jdem calibrate --target A.csv [--target B.csv ...] --config CELL.toml --tester-config TESTER.toml --out calib/`.

Fits kc/k2 and μ to one or more targets, each of the kind its header says (`calibration.tester_targets`): a
termination locus (simulated on the ring cell of `--config`), a tester's yield locus with its pre-shear
points, and a bulk density against the consolidation stress (both simulated on the shear tester of
`--tester-config`). One objective sums the targets' standardised residuals (`calibration.loop`).

The calibration (`calibration.session`, docs/calibration.md) continues a pre-sheared steady state
of the cell (the config's own run, cached and reused, or `--start-checkpoint`) through windows of
the forward map with damped Gauss–Newton steps from forward-mode derivatives, until the steps are
inside the noise. It writes `calib/result.json` (each parameter's value and standard error, the
kc–μ correlation, the cost), `calib/history.csv`, `calib/calibration.png` and
`calib/calibration.checkpoint.h5` (after every iteration; `--resume` continues bit for bit).

Options beyond the files:
- `--params kc,mu` the parameters fitted (`kc` is kc/k2); `--start kc_over_k2=0.3,mu=0.2` where
  they start (default the config's `[contact]` values); the others stay at their start value.
- Units: a target in the model's units (Pa at the cell's grain size and stiffness) needs no
  option. `--stress-factor F` multiplies the target's stresses by F; `--particle-radius A
  --particle-stiffness K` (the tested powder's radius, m, and contact stiffness, N/m) give
  F = (A / a_model) (k2_model / K), which keeps stress × radius / k2 (`calibration.units`).
  What was done is printed and recorded in result.json.
- `--normal-stress-as-pressure` accepts a target that states the normal stress σ_n (a tester's
  column `normal_stress_*`) as the mean stress p of the model's locus.
- `--drop-tensile` leaves out the target's rows with p < 0 (the tensile bins near the free surface
  that `jdem locus` lists for a cohesive run), which are otherwise an error; the count is printed.
- `--target-bins N` (default 8): a target of more than 2N points (e.g. the CSV of `jdem locus`,
  one row per coarse-graining bin) is averaged into N pressure bins first; 0 never.
- The loop: `--iterations`, `--window-steps`, `--steps-per-frame`, `--relaxation-windows`,
  `--measured-windows`, `--forward-precision`, `--damping`, `--max-step`, `--tolerance`, `--patience`,
  `--selection-memory`, `--pressure-scale`, `--profile-windows` (`calibration.settings.CalibrationSettings`).
- The identifiability report (`calibration.identifiability`) follows the loop: the information's
  eigen decomposition, the best- and worst-fixed combinations of (log kc/k2, logit μ), a misfit
  profile along the worst one computed at 7 points, and a verdict that says NOT DETERMINED where a
  fitted parameter is not fixed to 10 %. It is printed, in result.json and in calibration.png.
- `--sample-checks N` (default 2): after the loop the cells run at the estimate on their own sample
  and on N others (the ring cell's and the tester's fills of the next seeds), and the spread of the
  estimate between samples is added to its errors and to the report (`calibration.sample_check`);
  0 skips it.
- `--start-sweep SWEEP` starts from the best member of a `jdem sweep` of the cell over a coarse
  grid of (kc/k2, μ): the member whose locus (over t ≥ `--sweep-from`, default the second half of
  its run) is nearest the target, at its own parameters and with its sheared packing
  (`calibration.start.sweep_start`); the sweep's particle-steps count in the cost.
- `--set KEY=VALUE` overrides a key of the cell's config (as `jdem run`).

Exit codes: 0 done (also when the iteration limit ended it: result.json says `converged`),
2 bad input (the target, an option, an existing output without --resume or --force; nothing
written), 3 a runtime fault or failed write, 130 interrupted (the last iteration's checkpoint is kept).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from jdem.cli import EXIT_INTERRUPTED
from jdem.cli.options import SET_EXAMPLE, parse_assignment
from jdem.config import with_overrides
from jdem.errors import ConfigError
from jdem.scenarios import load_config_table, parse_config

STRONG_CORRELATION = 0.9  # |kc-mu correlation| from which the output says that the pair is hardly separable


def register(subparsers: argparse._SubParsersAction) -> None:
    from calibration.settings import FORWARD_PRECISIONS, TESTER_HISTORIES, CalibrationSettings

    defaults = CalibrationSettings()
    parser = subparsers.add_parser(
        "calibrate",
        help="fit kc/k2 and mu to a measured termination locus by gradients through the simulation",
        description=(
            "Fit the contact adhesion kc/k2 and friction mu of a ring-cell config to a target locus (CSV of pressure "
            "and shear stress with units in the header), by damped Gauss-Newton steps through short windows of the "
            "simulation. Writes result.json, history.csv, calibration.png and a checkpoint to --out."
        ),
    )
    parser.add_argument(
        "--target", type=Path, action="append", required=True,
        help="a target CSV, its kind from its header: a termination locus (jdem locus), a yield locus (jdem shear-test or a "
             "tester's export) or a bulk density; repeat for several",
    )
    parser.add_argument("--config", type=Path, help="the locus cell's TOML config (e.g. experiments/ring_calibration.toml), for a termination locus")
    parser.add_argument("--tester-config", type=Path, help="the tester's TOML config (e.g. experiments/shear_tester.toml), for a yield locus or a bulk density")
    parser.add_argument("--out", type=Path, required=True, help="the output folder")
    parser.add_argument("--params", default="kc,mu", help="the parameters to fit: kc (kc/k2), mu, or both (default kc,mu)")
    parser.add_argument("--start", default="", metavar="kc_over_k2=X,mu=Y", help="start values (default the config's [contact])")
    parser.add_argument("--iterations", type=int, default=defaults.max_iterations, help=f"the most iterations (default {defaults.max_iterations})")
    parser.add_argument("--window-steps", type=int, default=defaults.window_steps, help=f"steps per window (default {defaults.window_steps})")
    parser.add_argument("--steps-per-frame", type=int, default=defaults.steps_per_frame, help=f"steps between averaged frames (default {defaults.steps_per_frame})")
    parser.add_argument("--relaxation-windows", type=int, default=defaults.relaxation_windows, help=f"forward windows per iteration (default {defaults.relaxation_windows})")
    parser.add_argument("--measured-windows", type=int, default=defaults.measured_windows, help=f"differentiated windows per iteration (default {defaults.measured_windows})")
    parser.add_argument(
        "--forward-precision", choices=FORWARD_PRECISIONS, default=defaults.forward_precision,
        help=f"float type of the locus cell's forward windows (relaxation, profile, check; default {defaults.forward_precision}); the differentiated ones are float64",
    )
    parser.add_argument("--damping", type=float, default=defaults.damping, help=f"Levenberg-Marquardt damping (default {defaults.damping})")
    parser.add_argument("--max-step", type=float, default=defaults.max_step, help=f"largest step in (log kc/k2, logit mu) (default {defaults.max_step})")
    parser.add_argument("--tolerance", type=float, default=defaults.tolerance, help=f"quiet when every step <= this x its standard error (default {defaults.tolerance})")
    parser.add_argument("--patience", type=int, default=defaults.patience, help=f"quiet iterations that stop, and are averaged (default {defaults.patience})")
    parser.add_argument(
        "--selection-memory", type=float, default=defaults.selection_memory,
        help=f"select the locus on the flow averaged over about 1/(1 - m) iterations (default {defaults.selection_memory:g}; 0: each iteration's own)",
    )
    parser.add_argument(
        "--profile-windows", type=int, default=defaults.profile_windows,
        help=f"forward windows at each of the 7 points of the misfit profile along the worst-fixed direction (default {defaults.profile_windows})",
    )
    parser.add_argument(
        "--sample-checks", type=int, default=defaults.sample_checks,
        help=f"other samples (fills of the next seeds) run at the estimate for the between-sample error (default {defaults.sample_checks}; 0 none)",
    )
    parser.add_argument("--design-step", type=float, default=defaults.design_step, help=f"iterations 2..P+1 move one parameter each by this in z (default {defaults.design_step:g}; 0 none)")
    parser.add_argument(
        "--tester-history", choices=TESTER_HISTORIES, default=defaults.tester_history,
        help=f"a new tester sample from the fill per iteration (fresh) or the last one pre-sheared more (carried) (default {defaults.tester_history})",
    )
    parser.add_argument(
        "--tester-samples", type=int, default=defaults.tester_samples,
        help=f"fresh tester samples from this many fills in turn (seeds from the tester config's; default {defaults.tester_samples})",
    )
    parser.add_argument("--tester-relaxation", type=float, default=defaults.tester_relaxation_s, help=f"pre-shear of each tester cell per iteration (carried history, s, default {defaults.tester_relaxation_s:g})")
    parser.add_argument("--tester-window-steps", type=int, default=defaults.tester_window_steps, help=f"the tester's differentiated window (steps, default {defaults.tester_window_steps})")
    parser.add_argument("--relative-error", type=float, default=defaults.stress_relative_error, help=f"a tester target's stated relative error where it states none (default {defaults.stress_relative_error:g})")
    parser.add_argument("--density-relative-error", type=float, default=defaults.density_relative_error, help=f"a bulk density's stated relative error where it states none (default {defaults.density_relative_error:g})")
    parser.add_argument("--pressure-scale", type=float, default=defaults.pressure_scale_Pa, help=f"p_f of Eq. 5 for the reported fits (Pa, default {defaults.pressure_scale_Pa:g})")
    units = parser.add_mutually_exclusive_group()
    units.add_argument("--stress-factor", type=float, metavar="F", help="multiply the target's stresses by F")
    units.add_argument("--particle-radius", type=float, metavar="A", help="the tested particles' radius (m), with --particle-stiffness")
    parser.add_argument("--particle-stiffness", type=float, metavar="K", help="the tested particles' contact stiffness (N/m), with --particle-radius")
    parser.add_argument("--normal-stress-as-pressure", action="store_true", help="take a target's normal stress as the mean stress p")
    parser.add_argument("--drop-tensile", action="store_true", help="leave out target rows with a negative pressure (tensile bins of jdem locus)")
    parser.add_argument("--target-bins", type=int, default=8, help="average a target of more than 2N points into N pressure bins (default 8; 0 never)")
    parser.add_argument("--start-checkpoint", type=Path, help="start from this pre-sheared run checkpoint instead of the config's cached pre-shear")
    parser.add_argument(
        "--start-sweep", type=Path, metavar="SWEEP",
        help="start from the best member of this jdem sweep of the cell (its locus nearest the target) at its parameters",
    )
    parser.add_argument(
        "--sweep-from", type=float, metavar="T",
        help="with --start-sweep: rank the members by their locus over t >= T (s; default the second half of their run)",
    )
    parser.add_argument("--cache", type=Path, help="where the pre-shear is cached (default ~/.cache/jdem/calibration_starts)")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help=f"override a key of the cell's config ({SET_EXAMPLE})")
    mode = parser.add_mutually_exclusive_group()
    mode.add_argument("--resume", action="store_true", help="continue the calibration in --out from its checkpoint")
    mode.add_argument("--force", action="store_true", help="overwrite a calibration in --out")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar (one line per iteration instead)")
    parser.set_defaults(handler=handle)


def parse_start(text: str) -> dict[str, float]:
    """`kc_over_k2=X,mu=Y` (either or both) -> {"kc_over_k2": X, "mu": Y}; raises `ConfigError` naming --start."""
    values: dict[str, float] = {}
    for item in filter(None, (part.strip() for part in text.split(","))):
        name, equals, value = item.partition("=")
        if not equals or name not in ("kc_over_k2", "mu") or name in values:
            raise ConfigError("--start", text, "kc_over_k2=X,mu=Y (either or both, each once)")
        try:
            values[name] = float(value)
        except ValueError:
            raise ConfigError(f"--start {name}", value, "a number") from None
    return values


def parse_params(text: str) -> tuple[str, ...]:
    """`kc,mu` -> ("kc", "mu")."""
    return tuple(part.strip() for part in text.split(",") if part.strip())


def _scaling(args: argparse.Namespace, config):
    from calibration.units import StressScaling

    if args.stress_factor is not None:
        return StressScaling.from_factor(args.stress_factor)
    if (args.particle_radius is None) != (args.particle_stiffness is None):
        raise ConfigError("--particle-radius/--particle-stiffness", "one of them", "both, or neither")
    if args.particle_radius is not None and config is not None:
        return StressScaling.from_particles(
            args.particle_radius, args.particle_stiffness, config.particles.mean_radius_m, config.contact.elastic_stiffness_N_per_m
        )
    return StressScaling.identity()


def handle(args: argparse.Namespace) -> int:
    from calibration.settings import CalibrationSettings
    from calibration.session import CalibrationJob, calibrate
    from calibration.start import default_cache_folder

    overrides = [(text, *parse_assignment(text)) for text in args.set]
    config = None if args.config is None else parse_config(with_overrides(load_config_table(args.config), overrides))
    tester_config = None if args.tester_config is None else parse_config(load_config_table(args.tester_config))
    start = parse_start(args.start)
    settings = CalibrationSettings(
        free_parameters=parse_params(args.params),
        window_steps=args.window_steps,
        steps_per_frame=args.steps_per_frame,
        relaxation_windows=args.relaxation_windows,
        selection_memory=args.selection_memory,
        measured_windows=args.measured_windows,
        forward_precision=args.forward_precision,
        max_iterations=args.iterations,
        damping=args.damping,
        max_step=args.max_step,
        tolerance=args.tolerance,
        patience=args.patience,
        pressure_scale_Pa=args.pressure_scale,
        profile_windows=args.profile_windows,
        sample_checks=args.sample_checks,
        design_step=args.design_step,
        tester_history=args.tester_history,
        tester_samples=args.tester_samples,
        tester_relaxation_s=args.tester_relaxation,
        tester_window_steps=args.tester_window_steps,
        stress_relative_error=args.relative_error,
        density_relative_error=args.density_relative_error,
    )
    job = CalibrationJob(
        target_paths=tuple(args.target),
        config=config,
        out=args.out,
        settings=settings,
        start_kc_over_k2=start.get("kc_over_k2"),
        start_mu=start.get("mu"),
        scaling=_scaling(args, config) if config is not None else _scaling(args, tester_config),
        tester_config=tester_config,
        tester_scaling=_scaling(args, tester_config) if tester_config is not None else _scaling(args, None),
        normal_stress_as_pressure=args.normal_stress_as_pressure,
        drop_tensile=args.drop_tensile,
        target_bins=args.target_bins,
        start_checkpoint=args.start_checkpoint,
        cache_folder=args.cache or default_cache_folder(),
        start_sweep=args.start_sweep,
        sweep_from_s=args.sweep_from,
    )
    try:
        result = calibrate(job, args.resume, args.force, not args.no_progress, lambda message: print(message, flush=True))
    except KeyboardInterrupt:
        print(f"jdem calibrate: interrupted; the last iteration's checkpoint in {args.out} is kept (continue with --resume)", file=sys.stderr)
        return EXIT_INTERRUPTED
    for name, label in (("kc", "kc/k2"), ("mu", "mu")):
        estimate = result.parameters[name]
        fitted = "fitted" if name in settings.free_parameters else "fixed"
        print(f"{label} = {estimate.value:.4g} ± {estimate.standard_error:.2g} ({fitted})")
    status = "converged" if result.converged else "not converged (the iteration limit ended it)"
    print(f"identifiability: {json.loads((args.out / 'result.json').read_text())['identifiability']['verdict']}")
    print(f"correlation kc-mu {result.correlation:.3g}; {status}; results in {args.out / 'result.json'}")
    note = correlation_note(result.correlation)
    if note:
        print(note)
    return 0


def correlation_note(correlation: float) -> str:
    """What the output says about a kc–μ `correlation` of |ρ| ≥ `STRONG_CORRELATION` ("" otherwise, and for NaN: one
    parameter fitted)."""
    if not abs(correlation) >= STRONG_CORRELATION:
        return ""
    return (
        f"note: kc/k2 and mu are strongly correlated ({correlation:.2f}): the locus fixes a combination of them more "
        "than either (docs/calibration.md, \"Identifiability\"); to fit one, fix the other (e.g. --params kc --start mu=0.3)"
    )
