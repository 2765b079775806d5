"""The paper's study in one command: the termination locus for several adhesion strengths.

    .venv/bin/python experiments/paper_study.py                      # kc/k2 = 0, 1/10, 1/5 on ring_study.toml
    .venv/bin/python experiments/paper_study.py --ratios 0 0.1 0.2 0.4 0.6 1 --out-dir out/study
    .venv/bin/python experiments/paper_study.py --ratios 0 0.1 --set run.seed=2 --out-dir out/study_seed2  # a second filling

For each kc/k2 it runs (or resumes, or reuses a finished) `jdem run CONFIG --set
contact.adhesive_over_elastic=X` (plus every `--set KEY=VALUE`; ring_study.toml fills
without adhesion, so every X shears the one packing), then `jdem fields` over t ≥ `--from`, `jdem locus`
(bins with γ̇ ≥ the paper's 0.08 1/s scaled by the wall speed at the split,
`--scaled-paper-threshold`: 0.4 1/s for the study cell) and `jdem profile`, each writing its files into `--out-dir` (kc_<X>.h5,
kc_<X>.fields.h5, kc_<X>.locus.csv/.png, kc_<X>.profile.csv). Then it draws every
locus with its Eq. 5 fit beside the paper's fitted curves (μ* = 0.15, p_f = 200 N/m²,
c2 = 4, 15, 68 N/m²) in `loci.png` and writes `summary.json` and `summary.md`: per kc/k2
the fitted μ*, c2 (p_f fixed at 200 N/m²) and χ_f c_f (p ≥ `--high-pressure-min`) with
their standard errors and residuals against the paper's values, the volume fraction in
the band and outside it, the band centre at the top slice, the boundary torque
balance over the window, and the band by pressure class (`jdem.analysis.band_state`: ν
from the bins 2 w_z below the free surface, mean overlap and normal force per contact,
inertial number). Stop it at any time: a rerun continues where it stopped.

The runs go `--processes` at a time (default 2: one jdem process keeps about one core busy), each
logging to kc_<X>.log; the analysis follows. Wall time here (2-core machine, float64,
ring_study.toml, 1.0 s of shear): 30–36 min per adhesion strength one after the other (filling
6–8 min of it, cached for reruns); results and numbers in docs/paper_study.md.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import subprocess
import sys
import tomllib
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import tomli_w
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from jdem.analysis.band_state import PAPER_FIGURE_PRESSURE_CLASSES_PA, SURFACE_MARGIN_KERNEL_WIDTHS, band_state_by_pressure
from jdem.analysis.coarse_graining import ToroidalFields
from jdem.cli.options import parse_assignment
from jdem.config import with_overrides
from jdem.runs.fields_file import read_fields
from jdem.runs.run_file import open_run
from jdem.analysis.locus import (
    PAPER_PRESSURE_SCALE_PA,
    fit_at_fixed_friction,
    fit_cohesive_locus,
    fit_parabolic_locus,
    limit_adhesion_ratio,
    scaled_min_strain_rate_per_s,
    select_locus_points,
)
from jdem.plots.locus import PAPER_COHESION_PA, PAPER_FRICTION
from jdem.scenarios import load_config_table, parse_config
from jdem.scenarios.ring_cell import geometry_of

REPOSITORY = Path(__file__).resolve().parent.parent
PAPER_COHESION_SCALE_PA = 150.0  # c_f above p_f (Sect. 3.3)
PAPER_COHESION_AT_ZERO_ADHESION_PA = 12.0  # Fig. 5a: tau_max + 12 N/m^2


def seed_config(config: Path, seed: int, out: Path) -> Path:
    """`config`, or for a seed other than its own a copy in `out` without its `[filling] file` (a packing settled for the
    config's seed: the copy fills the cell anew for `seed`)."""
    if seed == parse_config(load_config_table(config)).run.seed:
        return config
    table = load_config_table(config)
    table["filling"] = {key: value for key, value in table.get("filling", {}).items() if key != "file"}
    path = out / f"{config.stem}_seed{seed}.toml"
    path.write_text(tomli_w.dumps(table))
    return path


def jdem(*arguments: str, log: Path | None = None) -> None:
    """Run one `jdem` command (its output passes through, or goes to `log`); stop the study if it fails."""
    command = [str(Path(sys.executable).with_name("jdem")), *arguments]
    print("$", " ".join(command), *(() if log is None else ("  >", str(log))), flush=True)
    if log is None:
        completed = subprocess.run(command, check=False)
    else:
        with log.open("a") as stream:
            completed = subprocess.run(command, check=False, stdout=stream, stderr=subprocess.STDOUT)
    if completed.returncode != 0:
        sys.exit(f"paper_study: `{' '.join(command)}` failed with exit code {completed.returncode}")


def simulate(config: Path, assignments: list[str], run_path: Path, duration_s: float, quiet: bool = False) -> None:
    """Run, resume or reuse the run of `config` with the `--set` `assignments` (KEY=VALUE).

    `quiet`: no progress bar, the run's output in `<run>.log` (for runs side by side).
    """
    checkpoint = run_path.with_name(run_path.stem + ".checkpoint.h5")
    setting = [word for assignment in assignments for word in ("--set", assignment)]
    options = {"log": run_path.with_name(run_path.stem + ".log")} if quiet else {}
    setting += ["--no-progress"] if quiet else []
    if run_path.exists():
        with open_run(run_path) as run:
            finished = float(run.time_s[-1]) >= duration_s * (1.0 - 1e-9) - float(run.attributes["time_step_s"])
        if finished:
            print(f"{run_path}: finished, reused", flush=True)
            return
        if checkpoint.exists():
            jdem("run", str(config), *setting, "--out", str(run_path), "--resume", **options)
            return
    jdem("run", str(config), *setting, "--out", str(run_path), "--force", **options)


def torque_balance(run_path: Path, start_s: float, end_s: float = math.inf) -> dict[str, float]:
    """Mean boundary torques (N m) over the snapshots at start_s ≤ t ≤ end_s, and their relative imbalance."""
    with open_run(run_path) as run:
        time = run.time_s
        if "diagnostics/moving_boundary_torque" not in run.dataset_names():
            return {"moving_Nm": math.nan, "resting_Nm": math.nan, "imbalance": math.nan}
        window = (time >= start_s) & (time <= end_s)
        moving = float(np.mean(run.dataset("diagnostics/moving_boundary_torque")[: time.size][window]))
        resting = float(np.mean(run.dataset("diagnostics/resting_boundary_torque")[: time.size][window]))
    return {"moving_Nm": moving, "resting_Nm": resting, "imbalance": (moving + resting) / max(abs(moving), 1e-300)}


def top_band_centre(profile_csv: Path) -> dict[str, float]:
    """R_c and W (m) of the highest slice with a fit in a `jdem profile` CSV."""
    best: dict[str, float] = {"height_m": math.nan, "centre_m": math.nan, "width_m": math.nan, "residual_rms": math.nan}
    with profile_csv.open() as stream:
        for row in csv.DictReader(stream):
            height, centre = float(row["height_m"]), float(row["fit_centre_m"])
            if math.isfinite(centre) and not height <= best["height_m"]:
                best = {"height_m": height, "centre_m": centre, "width_m": float(row["fit_width_m"]),
                        "residual_rms": float(row["fit_residual_rms"])}
    return best


def analyse(ratio: float, fields_path: Path, high_pressure_min_Pa: float) -> tuple[dict, object]:
    """The locus of one fields file: points, fits and band volume fraction."""
    stored = read_fields(fields_path)
    config = parse_config(tomllib.loads(stored.setup.config_toml))
    contact, ring = config.contact, config.ring
    fields = ToroidalFields(**stored.arrays)
    min_rate = scaled_min_strain_rate_per_s(ring.rotation_frequency_per_s, geometry_of(ring, wall_height_m=0.0).split_radius_m)
    points = select_locus_points(fields, min_rate)
    result: dict[str, object] = {
        "kc_over_k2": ratio,
        "averaging_time_s": stored.setup.averaging_time_s,
        "min_strain_rate_per_s": min_rate,
        "locus_bins": points.count,
        "candidate_bins": points.candidate_count,
        "pressure_range_Pa": [float(points.pressure_Pa.min()), float(points.pressure_Pa.max())] if points.count else None,
        "band_volume_fraction": float(np.mean(points.volume_fraction)) if points.count else math.nan,
        "paper_c2_Pa": PAPER_COHESION_PA.get(ratio, math.nan),
    }
    occupied = np.asarray(stored.arrays["volume_fraction"]) > 0.3
    quiet = occupied & (np.asarray(stored.arrays["strain_rate_per_s"]) < 0.1 * min_rate)
    result["static_volume_fraction"] = float(np.mean(np.asarray(stored.arrays["volume_fraction"])[quiet])) if quiet.any() else math.nan
    margin_m = SURFACE_MARGIN_KERNEL_WIDTHS * stored.setup.kernel_height_scale_m
    result["band_by_pressure"] = [state.as_dict() for state in band_state_by_pressure(
        fields, min_rate, margin_m, 2.0 * config.particles.mean_radius_m, config.particles.density_kg_per_m3)]
    try:
        parabolic = fit_parabolic_locus(points.pressure_Pa, points.shear_stress_Pa, PAPER_PRESSURE_SCALE_PA)
        result["eq5"] = {"mu_star": parabolic.friction, "mu_star_error": parabolic.friction_error,
                         "c2_Pa": parabolic.cohesion_Pa, "c2_error_Pa": parabolic.cohesion_error_Pa,
                         "rms_residual_Pa": parabolic.rms_residual_Pa, "points": parabolic.point_count}
    except ValueError as error:
        result["eq5"] = {"error": str(error)}
    chi = limit_adhesion_ratio(contact.plastic_over_elastic, contact.adhesive_over_elastic)
    try:
        cohesive = fit_cohesive_locus(points.pressure_Pa, points.shear_stress_Pa, chi, high_pressure_min_Pa)
        result["high_pressure"] = {"mu_star": cohesive.friction, "chi_f_c_f_Pa": cohesive.cohesion_Pa,
                                   "chi_f_c_f_error_Pa": cohesive.cohesion_error_Pa, "c_f_Pa": cohesive.cohesion_scale_Pa,
                                   "rms_residual_Pa": cohesive.rms_residual_Pa, "points": cohesive.point_count}
    except ValueError as error:
        result["high_pressure"] = {"error": str(error)}
    try:
        fixed = fit_at_fixed_friction(points.pressure_Pa, points.shear_stress_Pa, PAPER_FRICTION, chi, PAPER_PRESSURE_SCALE_PA)
        result["at_paper_friction"] = {"c2_Pa": fixed.cohesion_Pa, "c2_error_Pa": fixed.cohesion_error_Pa,
                                       "chi_f_c_f_Pa": fixed.high_cohesion_Pa, "chi_f_c_f_error_Pa": fixed.high_cohesion_error_Pa,
                                       "c_f_Pa": fixed.cohesion_scale_Pa, "low_points": fixed.low_count,
                                       "high_points": fixed.high_count, "low_rms_Pa": fixed.low_rms_residual_Pa,
                                       "high_rms_Pa": fixed.high_rms_residual_Pa}
    except ValueError as error:
        fixed = None
        result["at_paper_friction"] = {"error": str(error)}
    result["paper_chi_f_c_f_Pa"] = paper_high_cohesion_Pa(ratio, chi)
    return result, (points, fixed)


def paper_high_cohesion_Pa(ratio: float, chi: float) -> float:
    """The paper's c above p_f: χ_f c_f with c_f ≈ 150 N/m² (1/10 ≤ kc/k2 ≤ 2/5), and 12 N/m² at kc = 0 (Fig. 5a)."""
    return PAPER_COHESION_AT_ZERO_ADHESION_PA if ratio == 0.0 else chi * PAPER_COHESION_SCALE_PA


def two_regimes_Pa(pressure: np.ndarray, c2_Pa: float, high_Pa: float) -> np.ndarray:
    """μ* p + c2 (p/p_f)² below p_f, μ* p + c above (the paper's Sect. 3.3 at its μ* and p_f)."""
    below = pressure < PAPER_PRESSURE_SCALE_PA
    return PAPER_FRICTION * pressure + np.where(below, c2_Pa * (pressure / PAPER_PRESSURE_SCALE_PA) ** 2, high_Pa)


def draw(loci: list[tuple[float, dict, object]], path: Path) -> None:
    """Every locus with its two-regime fit at the paper's μ* (solid) beside the paper's (dotted)."""
    figure = Figure(figsize=(7.5, 5.5), layout="constrained")
    FigureCanvasAgg(figure)
    axes = figure.add_subplot()
    colours = ("tab:blue", "tab:orange", "tab:red", "tab:green", "tab:purple", "tab:brown")
    highest = max((float(points.pressure_Pa.max()) for _, _, (points, _) in loci if points.count), default=400.0)
    pressure = np.linspace(0.0, max(highest, 400.0), 400)
    for colour, (ratio, result, (points, fixed)) in zip(colours, loci):
        axes.scatter(points.pressure_Pa, points.shear_stress_Pa, s=8, color=colour, alpha=0.45, edgecolors="none")
        if fixed is not None:
            axes.plot(pressure, two_regimes_Pa(pressure, fixed.cohesion_Pa, fixed.high_cohesion_Pa), "-", color=colour,
                      label=rf"jdem $k_c/k_2$ = {ratio:g}: $c_2$ = {fixed.cohesion_Pa:.3g}, $\chi_f c_f$ = {fixed.high_cohesion_Pa:.3g} N/m²")
        if ratio in PAPER_COHESION_PA:
            paper = two_regimes_Pa(pressure, PAPER_COHESION_PA[ratio], result["paper_chi_f_c_f_Pa"])
            axes.plot(pressure, paper, ":", color=colour,
                      label=rf"paper $k_c/k_2$ = {ratio:g}: $c_2$ = {PAPER_COHESION_PA[ratio]:g}, $\chi_f c_f$ = {result['paper_chi_f_c_f_Pa']:.3g} N/m²")
    axes.axvline(PAPER_PRESSURE_SCALE_PA, color="0.6", linewidth=0.6, linestyle="--")
    axes.set_xlabel(r"pressure $p$ (N/m²)")
    axes.set_ylabel(r"shear stress $|\tau|$ (N/m²)")
    axes.set_xlim(0.0, None)
    axes.set_ylim(0.0, None)
    axes.grid(True, linewidth=0.3)
    axes.legend(fontsize="x-small", loc="upper left")
    axes.set_title(r"termination locus at $\mu^*$ = 0.15: Eq. 5 below $p_f$ = 200 N/m², $\mu^* p + \chi_f c_f$ above", fontsize="small")
    figure.savefig(path, dpi=150)


def markdown(results: list[dict]) -> str:
    nan = math.nan
    lines = [
        "| kc/k2 | bins | p range (Pa) | μ* (Eq. 5, all p) | c2 (Eq. 5, all p) | c2 at μ* = 0.15, p < 200 | paper c2 | "
        "χ_f c_f at μ* = 0.15, p ≥ 200 | paper χ_f c_f | free fit p ≥ 200: μ*, χ_f c_f | ν band | ν static | R_c top (mm) | torque imbalance |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for result in results:
        eq5, high, band, fixed = result["eq5"], result["high_pressure"], result["band"], result["at_paper_friction"]
        p_range = result["pressure_range_Pa"] or [nan, nan]
        lines.append(
            f"| {result['kc_over_k2']:g} | {result['locus_bins']} | {p_range[0]:.0f}–{p_range[1]:.0f} | "
            f"{eq5.get('mu_star', nan):.3f} ± {eq5.get('mu_star_error', nan):.3f} | "
            f"{eq5.get('c2_Pa', nan):.1f} ± {eq5.get('c2_error_Pa', nan):.1f} | "
            f"{fixed.get('c2_Pa', nan):.1f} ± {fixed.get('c2_error_Pa', nan):.1f} | {result['paper_c2_Pa']:g} | "
            f"{fixed.get('chi_f_c_f_Pa', nan):.1f} ± {fixed.get('chi_f_c_f_error_Pa', nan):.1f} | {result['paper_chi_f_c_f_Pa']:.3g} | "
            f"{high.get('mu_star', nan):.3f}, {high.get('chi_f_c_f_Pa', nan):.1f} ± {high.get('chi_f_c_f_error_Pa', nan):.1f} | "
            f"{result['band_volume_fraction']:.3f} | {result['static_volume_fraction']:.3f} | {band['centre_m'] * 1e3:.1f} | "
            f"{result['torque']['imbalance']:+.3f} |"
        )
    classes = " / ".join(f"{low:g}–{high:g}" for low, high in PAPER_FIGURE_PRESSURE_CLASSES_PA)
    lines += [
        "",
        f"The band by pressure, p = {classes} Pa (bins with γ̇ ≥ γ̇_c; ν from those {SURFACE_MARGIN_KERNEL_WIDTHS:g} w_z below the free surface):",
        "",
        "| kc/k2 | ν band, below the surface | band bins (below the surface) | δ̄ per contact (µm) | f̄_n per contact (mN) | I (median) |",
        "|---|---|---|---|---|---|",
    ]

    def joined(states: list[dict], key: str, scale: float, digits: str) -> str:
        return " / ".join("–" if state[key] is None else format(scale * state[key], digits) for state in states)

    for result in results:
        states = result["band_by_pressure"]
        lines.append(
            f"| {result['kc_over_k2']:g} | {joined(states, 'volume_fraction_below_surface', 1.0, '.3f')} | "
            + " / ".join(f"{state['bins']} ({state['bins_below_surface']})" for state in states) + " | "
            f"{joined(states, 'mean_overlap_m', 1e6, '.1f')} | {joined(states, 'mean_normal_force_N', 1e3, '.2f')} | "
            f"{joined(states, 'inertial_number_median', 1.0, '.1e')} |"
        )
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="paper_study", description=__doc__.split("\n\n")[0])
    parser.add_argument("--config", type=Path, default=REPOSITORY / "experiments" / "ring_study.toml")
    parser.add_argument("--ratios", type=float, nargs="+", default=[0.0, 0.1, 0.2], help="kc/k2 values")
    parser.add_argument("--out-dir", type=Path, default=REPOSITORY / "out" / "study")
    parser.add_argument("--from", dest="start_s", type=float, default=None,
                        help="start of the averaging window (s); default 0.4 of the config's duration (0.4 s of ring_study's former 1 s)")
    parser.add_argument("--to", dest="end_s", type=float, default=None, help="end of the averaging window (s); default the run's end")
    parser.add_argument("--processes", type=int, default=2,
                        help="runs side by side (one jdem process keeps about one core busy); 1: one after the other with progress bars")
    parser.add_argument("--high-pressure-min", type=float, default=200.0, help="p (Pa) above which μ* p + χ_f c_f is fitted")
    parser.add_argument("--set", dest="settings", action="append", default=[], metavar="KEY=VALUE",
                        help="passed on to every jdem run, e.g. run.seed=2 for a second filling")
    args = parser.parse_args(argv)
    for ratio in args.ratios:
        if not 0.0 <= ratio <= 10.0:
            parser.error(f"--ratios: kc/k2 = {ratio:g} is outside 0 <= kc/k2 <= 10")
    overrides = [(text, *parse_assignment(text)) for text in args.settings]
    config = parse_config(with_overrides(tomllib.loads(args.config.read_text()), overrides))
    if args.start_s is None:
        args.start_s = 0.4 * config.run.duration_s
    if not 0.0 <= args.start_s < config.run.duration_s:
        parser.error(f"--from: {args.start_s:g} s is outside 0 <= t < duration_s = {config.run.duration_s:g} s of {args.config}")
    if args.end_s is not None and not args.start_s < args.end_s <= config.run.duration_s:
        parser.error(f"--to: {args.end_s:g} s is outside --from ({args.start_s:g} s) < t <= duration_s = {config.run.duration_s:g} s")
    window = ["--from", f"{args.start_s:g}", *(() if args.end_s is None else ("--to", f"{args.end_s:g}"))]
    if args.processes < 1:
        parser.error(f"--processes: {args.processes} is not >= 1")
    args.out_dir.mkdir(parents=True, exist_ok=True)
    run_paths = {ratio: Path(f"{args.out_dir / f'kc_{ratio:g}'}.h5") for ratio in args.ratios}  # not with_suffix: "kc_0.2"
    with ThreadPoolExecutor(max_workers=args.processes) as pool:  # each thread waits on one `jdem run`
        runs = [pool.submit(simulate, args.config, [f"contact.adhesive_over_elastic={ratio:g}", *args.settings],
                            run_paths[ratio],
                            config.run.duration_s, args.processes > 1) for ratio in args.ratios]
        for run in runs:
            run.result()
    results, loci = [], []
    for ratio in args.ratios:
        stem, run_path = args.out_dir / f"kc_{ratio:g}", run_paths[ratio]
        fields_path = Path(f"{stem}.fields.h5")
        jdem("fields", str(run_path), *window, "--out", str(fields_path), "--force", "--no-progress")
        jdem("locus", str(fields_path), "--scaled-paper-threshold", "--fixed-friction", f"{PAPER_FRICTION:g}", "--paper-curves",
             "--out", f"{stem}.locus.csv", "--plot", f"{stem}.locus.png", "--force")
        jdem("profile", str(run_path), *window, "--out", f"{stem}.profile.csv",
             "--plot", f"{stem}.profile.png", "--force")
        result, locus = analyse(ratio, fields_path, args.high_pressure_min)
        result["band"] = top_band_centre(Path(f"{stem}.profile.csv"))
        result["torque"] = torque_balance(run_path, args.start_s, math.inf if args.end_s is None else args.end_s)
        results.append(result)
        loci.append((ratio, result, locus))
    draw(loci, args.out_dir / "loci.png")
    table = markdown(results)
    (args.out_dir / "summary.md").write_text(table)
    (args.out_dir / "summary.json").write_text(json.dumps({"config": str(args.config), "from_s": args.start_s, "to_s": args.end_s,
                                                           "results": results}, indent=2, default=float))
    print(table)
    print(f"wrote {args.out_dir / 'loci.png'}, {args.out_dir / 'summary.md'}, {args.out_dir / 'summary.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
