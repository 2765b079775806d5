"""Does a ring cell's termination locus hold in float32? float32 against float64, measured against the seed spread.

    .venv/bin/python experiments/precision_check.py --out precision/ --seeds 1 2 3      # the calibration cell
    .venv/bin/python experiments/precision_check.py --config experiments/ring_study.toml --duration 1.5 --seeds 1 2 \
        --set contact.adhesive_over_elastic=0.1 --jobs 2 --out study_precision/

For each precision (`run.precision`) and seed (`run.seed`; a seed other than the config's fills the cell anew, as
`experiments/joint_recovery.py` does), one `jdem run` of the config at `--set` parameters, then `jdem fields
--from`, `jdem locus` and `jdem profile` (`experiments/paper_study.py`'s steps). Per run: |τ|/p over the locus
bins (Σ|τ|/Σp), μ* and c2 of Eq. 5 (p_f = 200 Pa), the band's centre R_c (the mean over the height slices
whose error-function fit succeeded in every run, so that every run's R_c is taken at the same heights), the mean |τ| in
pressure classes (equal counts of the first float64 run's locus bins), and the rate in particle-steps per
second. A chaotic run diverges from another of other round-off within a strain of order one, so a seed's two
precisions are two realisations of one packing: their difference is compared with that of two independent
realisations, √2 σ, σ the spread between the seeds in float64 (their standard deviation), not with 0. Per
quantity the summary gives the mean float32 − float64 difference over the n seeds with its expected error
√2σ/√n (a bias of float32 beyond 2 of them is flagged), and the rms difference over √2σ (about 1 where
float32 is one more realisation; above 2 flagged). float32 holds for a quantity where neither is flagged.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import re
import sys
import time
import tomllib
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from paper_study import REPOSITORY, analyse, jdem, seed_config, simulate  # noqa: E402

from jdem.analysis.locus import scaled_min_strain_rate_per_s, select_locus_points  # noqa: E402
from jdem.analysis.coarse_graining import ToroidalFields  # noqa: E402
from jdem.runs.fields_file import read_fields  # noqa: E402
from jdem.scenarios import parse_config  # noqa: E402
from jdem.scenarios.ring_cell import geometry_of  # noqa: E402

PRECISIONS = ("float64", "float32")
PRESSURE_CLASSES = 6


def locus_points(fields_path: Path) -> tuple[np.ndarray, np.ndarray]:
    """The locus bins (p, |τ|) of a fields file, selected as `jdem locus` selects them."""
    stored = read_fields(fields_path)
    config = parse_config(tomllib.loads(stored.setup.config_toml))
    rate = scaled_min_strain_rate_per_s(config.ring.rotation_frequency_per_s, geometry_of(config.ring, wall_height_m=0.0).split_radius_m)
    points = select_locus_points(ToroidalFields(**stored.arrays), rate)
    return np.asarray(points.pressure_Pa), np.abs(np.asarray(points.shear_stress_Pa))


def slice_centres_m(profile_csv: Path) -> list[float]:
    """R_c of each height slice of a `jdem profile` CSV, lowest first (NaN where its fit failed)."""
    with profile_csv.open() as stream:
        rows = list(csv.DictReader(stream))
    heights = sorted({float(row["height_m"]) for row in rows})
    centre = {float(row["height_m"]): float(row["fit_centre_m"]) for row in rows}
    return [centre[height] for height in heights]


def class_means(pressure: np.ndarray, shear: np.ndarray, edges: np.ndarray) -> list[float]:
    """The mean |τ| of the points in each pressure class [edges_k, edges_k+1) (NaN where none)."""
    index = np.clip(np.searchsorted(edges, pressure, side="right") - 1, 0, len(edges) - 2)
    return [float(shear[index == k].mean()) if np.any(index == k) else math.nan for k in range(len(edges) - 1)]


def one_run(config: Path, precision: str, seed: int, settings: list[str], duration_s: float, from_s: float, out: Path) -> dict:
    stem = out / f"{precision}_seed{seed}"
    run_path = Path(f"{stem}.h5")
    began = time.perf_counter()
    simulate(config, [f"run.precision={precision}", f"run.seed={seed}", f"run.duration_s={duration_s}", *settings],
             run_path, duration_s, quiet=True)
    wall_s = time.perf_counter() - began
    log = run_path.with_name(run_path.stem + ".log")
    rate = re.findall(r"\(([0-9.e+]+) particle-steps/s\)", log.read_text()) if log.exists() else []
    window = ["--from", f"{from_s:g}"]
    jdem("fields", str(run_path), *window, "--out", f"{stem}.fields.h5", "--force", "--no-progress")
    jdem("profile", str(run_path), *window, "--out", f"{stem}.profile.csv", "--force")
    result, _ = analyse(0.0, Path(f"{stem}.fields.h5"), 200.0)
    pressure, shear = locus_points(Path(f"{stem}.fields.h5"))
    eq5 = result["eq5"]
    return {
        "precision": precision, "seed": seed, "wall_s": wall_s, "particle_steps_per_s": float(rate[-1]) if rate else math.nan,
        "shear_over_pressure": float(shear.sum() / pressure.sum()), "mu_star": eq5.get("mu_star", math.nan),
        "c2_Pa": eq5.get("c2_Pa", math.nan), "slice_centres_m": slice_centres_m(Path(f"{stem}.profile.csv")),
        "bins": int(pressure.size), "points": (pressure.tolist(), shear.tolist()),
    }


def summary(runs: list[dict], seeds: list[int]) -> tuple[str, dict]:
    """The table (module doc) and its numbers."""
    by = {(run["precision"], run["seed"]): run for run in runs}
    first = by[("float64", seeds[0])]
    edges = np.quantile(np.asarray(first["points"][0]), np.linspace(0.0, 1.0, PRESSURE_CLASSES + 1))
    edges[0], edges[-1] = -math.inf, math.inf
    fitted = [k for k in range(min(len(run["slice_centres_m"]) for run in runs)) if all(math.isfinite(run["slice_centres_m"][k]) for run in runs)]
    for run in runs:
        run["class_shear_Pa"] = class_means(np.asarray(run["points"][0]), np.asarray(run["points"][1]), edges)
        run["band_centre_m"] = float(np.mean([run["slice_centres_m"][k] for k in fitted])) if fitted else math.nan
    quantities = [("|τ|/p", "shear_over_pressure", 1.0), ("μ*", "mu_star", 1.0), ("c2 (Pa)", "c2_Pa", 1.0), ("R_c (mm), slices every run fits", "band_centre_m", 1e3)]
    quantities += [(f"|τ| in p class {k + 1} (Pa)", ("class_shear_Pa", k), 1.0) for k in range(PRESSURE_CLASSES)]

    def value(run: dict, key) -> float:
        return run[key[0]][key[1]] if isinstance(key, tuple) else run[key]

    lines = ["| quantity | " + " | ".join(f"seed {s}: float64, float32" for s in seeds)
             + " | seed spread σ (sd, float64) | float32 − float64: mean ± √2σ/√n | rms / √2σ | holds |",
             "|---|" + "---|" * len(seeds) + "---|---|---|---|"]
    numbers = {}
    for label, key, scale in quantities:
        pairs = [(scale * value(by[("float64", s)], key), scale * value(by[("float32", s)], key)) for s in seeds]
        differences = np.array([b - a for a, b in pairs])
        spread = float(np.std([a for a, _ in pairs], ddof=1))
        expected = math.sqrt(2.0) * spread  # the sd of the difference of two independent realisations
        mean_difference, bias_error = float(differences.mean()), expected / math.sqrt(len(seeds))
        rms_ratio = float(np.sqrt(np.mean(differences**2)) / expected) if expected > 0 else math.inf
        holds = abs(mean_difference) <= 2.0 * bias_error and rms_ratio <= 2.0
        numbers[label] = {"pairs": pairs, "differences": differences.tolist(), "seed_spread": spread, "mean_difference": mean_difference,
                          "mean_difference_error": bias_error, "rms_over_expected": rms_ratio, "holds": holds}
        cells = " | ".join(f"{a:.4g}, {b:.4g}" for a, b in pairs)
        lines.append(f"| {label} | {cells} | {spread:.3g} | {mean_difference:+.3g} ± {bias_error:.2g} | {rms_ratio:.2f} | {'yes' if holds else 'no'} |")
    rates = {p: [by[(p, s)]["particle_steps_per_s"] for s in seeds] for p in PRECISIONS}
    lines.append("")
    lines.append("rate (particle-steps/s): " + "; ".join(f"{p} " + ", ".join(f"{r:.3g}" for r in rates[p]) for p in PRECISIONS)
                 + f"; float32/float64 {np.nanmean(rates['float32']) / np.nanmean(rates['float64']):.3f}")
    return "\n".join(lines) + "\n", {"quantities": numbers, "rates": rates}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--config", type=Path, default=REPOSITORY / "experiments" / "ring_calibration_g5.toml")
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3])
    parser.add_argument("--duration", type=float, default=2.0, help="each run's duration (s; default 2.0)")
    parser.add_argument("--from", dest="from_s", type=float, default=0.4, help="average the fields from this time (s; default 0.4)")
    parser.add_argument("--set", dest="settings", action="append", default=[], metavar="KEY=VALUE", help="passed on to every run")
    parser.add_argument("--jobs", type=int, default=1, help="runs side by side (default 1; each `jdem run` keeps about one core busy)")
    args = parser.parse_args(argv)
    if not 0.0 <= args.from_s < args.duration:
        parser.error(f"--from: {args.from_s:g} s is outside 0 <= t < --duration = {args.duration:g} s")
    if len(set(args.seeds)) < 2:
        parser.error("--seeds: at least two different seeds (the spread is between them)")
    if args.jobs < 1:
        parser.error(f"--jobs: {args.jobs} is below 1")
    args.out.mkdir(parents=True, exist_ok=True)
    configs = {seed: seed_config(args.config, seed, args.out) for seed in args.seeds}  # written before any run reads one
    cases = [(precision, seed) for seed in args.seeds for precision in PRECISIONS]
    with ThreadPoolExecutor(max_workers=args.jobs) as pool:  # each run is a `jdem run` process of its own
        runs = list(pool.map(lambda case: one_run(configs[case[1]], case[0], case[1], args.settings, args.duration, args.from_s, args.out), cases))
    table, numbers = summary(runs, args.seeds)
    (args.out / "summary.md").write_text(table)
    (args.out / "summary.json").write_text(json.dumps({"config": str(args.config), "settings": args.settings, "runs": runs, **numbers}, indent=1, default=float) + "\n")
    print(table)
    return 0


if __name__ == "__main__":
    sys.exit(main())
