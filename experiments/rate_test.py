"""Issue 14's rate test on a ring cell: the same rotation at several rates, and what changes with the rate.

    .venv/bin/python experiments/rate_test.py                  # the calibration cell, kc = 0, f_o = 0.1 ... 0.0125 1/s
    .venv/bin/python experiments/rate_test.py --rates 0.1 0.05 --turns 0.06 --out-dir out/rates
    .venv/bin/python experiments/rate_test.py --rates 0.05 --threshold-rate 0.1 --set run.seed=2 \
        --set filling.file=out/seed2/fill.npz --out-dir out/seed2   # f_o = 0.05 from a second filling

For each f_o it runs (or reuses a finished) `jdem run CONFIG --set contact.adhesive_over_elastic=KC
--set ring.rotation_frequency_per_s=F --set run.duration_s=TURNS/F` with snapshots every
`--snapshot-turns`/F, two runs at a time, then averages the second half of each run (`jdem fields
--from`, the same shear strain at every rate), keeps the bins that sheared by the same strain as the
scaled paper threshold at the fastest rate over its window (`jdem locus --min-shear-strain`) and draws
the band (`jdem profile`). It prints and writes (`summary.json`) per rate: |τ|/p of the locus (least
squares through the origin, and by pressure bin with standard errors), Eq. 5's μ* and c2, the band's
R_c and W per height, and, in the band's bins by pressure, ν, the inertial number I = γ̇ d / √(p/ρ),
the mean overlap per contact over the mean radius and the mean normal force per contact (ν also over
the band's bins at least 2 kernel widths below the free surface only), and the
boundary-torque imbalance (moving + resting) / moving over the window; and |τ|/p again without the bins
within 2 kernel widths of the free surface (`jdem locus --surface-margin 2`), and the fill's interior and
whole-cell ν (`filling_report` on snapshot 0). Results: docs/paper_study.md.
"""

from __future__ import annotations

import argparse
import csv
import json
import subprocess
import sys
import tomllib
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from jdem.analysis.coarse_graining import ToroidalFields
from jdem.analysis.band_state import SURFACE_MARGIN_KERNEL_WIDTHS, band_state_by_pressure
from jdem.analysis.locus import scaled_min_strain_rate_per_s, sheared_bins
from jdem.runs.fields_file import read_fields
from jdem.runs.ring_run import ring_run
from jdem.runs.run_file import open_run
from jdem.scenarios import parse_config
from jdem.scenarios.ring_cell import filling_report, geometry_of, make_cell

REPOSITORY = Path(__file__).resolve().parent.parent
JDEM = str(Path(sys.executable).parent / "jdem")
LOCUS_PRESSURE_BINS_PA = ((20, 60), (60, 100), (100, 140), (140, 200))


def run_rate(config: Path, out_dir: Path, rate: float, turns: float, snapshot_turns: float, adhesion: float,
             settings: list[str]) -> Path:
    run = out_dir / f"f{rate}.h5"
    if not run.exists():
        command = [JDEM, "run", str(config), "--set", f"contact.adhesive_over_elastic={adhesion}",
                   "--set", f"ring.rotation_frequency_per_s={rate}", "--set", f"run.duration_s={turns / rate}",
                   "--set", f"run.snapshot_interval_s={snapshot_turns / rate}", "--out", str(run), "--no-progress"]
        command += [argument for setting in settings for argument in ("--set", setting)]
        with open(out_dir / f"f{rate}.log", "w") as log:
            subprocess.run(command, check=True, stdout=log, stderr=subprocess.STDOUT)
    return run


def locus_points(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """p and |τ| (Pa) of a locus CSV written by `jdem locus`."""
    points = list(csv.DictReader(open(path)))
    return (np.array([float(point["pressure_Pa"]) for point in points]),
            np.array([float(point["shear_stress_Pa"]) for point in points]))


def analyse(run: Path, rate: float, turns: float, strain: float) -> dict:
    duration = turns / rate
    start, stem = duration / 2, run.with_suffix("")
    fields = Path(f"{stem}.fields.h5")
    if not fields.exists():
        subprocess.run([JDEM, "fields", str(run), "--from", str(start), "--out", str(fields), "--no-progress"],
                       check=True, capture_output=True)
    locus_csv, below_surface_csv = Path(f"{stem}.locus.csv"), Path(f"{stem}.below_surface.locus.csv")
    locus_text = subprocess.run([JDEM, "locus", str(fields), "--min-shear-strain", str(strain), "--out", str(locus_csv),
                                 "--plot", f"{stem}.locus.png", "--force"], check=True, capture_output=True, text=True).stdout
    below_surface_text = subprocess.run([JDEM, "locus", str(fields), "--min-shear-strain", str(strain), "--surface-margin",
                                         str(SURFACE_MARGIN_KERNEL_WIDTHS), "--out", str(below_surface_csv), "--force"],
                                        check=True, capture_output=True, text=True).stdout
    profile_text = subprocess.run([JDEM, "profile", str(run), "--from", str(start), "--out", f"{stem}.profile.csv", "--force"],
                                  check=True, capture_output=True, text=True).stdout
    stored_fields = read_fields(fields)
    field = stored_fields.arrays
    with open_run(run) as stored:
        config = ring_run(stored).config
        fill = filling_report(config, stored.snapshot(0).position_m, make_cell(config))
        time_s, radius, fixed = stored.time_s, stored.radius_m, stored.fixed
        moving, resting = (stored.dataset(f"diagnostics/{part}_boundary_torque")[: stored.snapshot_count] for part in ("moving", "resting"))
    window = time_s >= start
    imbalance = (np.nanmean(moving[window]) + np.nanmean(resting[window])) / np.nanmean(moving[window])
    mean_radius = float(np.mean(radius[~fixed]))
    fields_in_window, min_rate = ToroidalFields(**field), strain / (duration - start)
    margin_m = SURFACE_MARGIN_KERNEL_WIDTHS * stored_fields.setup.kernel_height_scale_m
    by_pressure = [state.as_dict() for state in band_state_by_pressure(
        fields_in_window, min_rate, margin_m, 2.0 * mean_radius, config.particles.density_kg_per_m3)]
    p, tau = locus_points(locus_csv)
    p_below, tau_below = locus_points(below_surface_csv)
    ratios = []
    for low, high in LOCUS_PRESSURE_BINS_PA:
        chosen = (p >= low) & (p < high)
        ratio = tau[chosen] / p[chosen]
        ratios.append({"pressure_Pa": [low, high], "points": int(chosen.sum()),
                       "tau_over_p": float(ratio.mean()) if chosen.any() else None,
                       "standard_error": float(ratio.std(ddof=1) / np.sqrt(chosen.sum())) if chosen.sum() > 1 else None})
    return {"rotation_frequency_per_s": rate, "duration_s": duration, "window_from_s": start, "band_bins": int(sheared_bins(fields_in_window, min_rate).sum()),
            "torque_imbalance": float(imbalance), "tau_over_p_through_origin": float(np.sum(p * tau) / np.sum(p * p)),
            "below_surface": {"points": int(p_below.size), "tau_over_p_through_origin": float(np.sum(p_below * tau_below) / np.sum(p_below**2)),
                              "locus_fit": below_surface_text.strip().splitlines()},
            "fill_interior_volume_fraction": fill["interior_volume_fraction"],
            "fill_whole_cell_volume_fraction": fill["whole_cell_volume_fraction"], "fill_height_m": fill["filling_height_m"],
            "tau_over_p_by_pressure": ratios, "band_by_pressure": by_pressure,
            "locus_fit": locus_text.strip().splitlines(), "band_profile": profile_text.strip().splitlines()}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", type=Path, default=REPOSITORY / "experiments" / "ring_calibration.toml")
    parser.add_argument("--rates", type=float, nargs="+", default=[0.1, 0.05, 0.025, 0.0125], help="f_o (1/s)")
    parser.add_argument("--turns", type=float, default=0.06, help="rotation of every run (turns)")
    parser.add_argument("--snapshot-turns", type=float, default=0.0025, help="rotation between snapshots (turns)")
    parser.add_argument("--adhesion", type=float, default=0.0, help="kc/k2")
    parser.add_argument("--threshold-rate", type=float, default=None,
                        help="f_o (1/s) whose scaled paper threshold sets the strain a locus bin needs; default the fastest rate")
    parser.add_argument("--processes", type=int, default=2)
    parser.add_argument("--set", dest="settings", action="append", default=[], metavar="KEY=VALUE",
                        help="passed on to every jdem run (e.g. run.seed=2 with filling.file=...)")
    parser.add_argument("--out-dir", type=Path, default=REPOSITORY / "out" / "rates")
    args = parser.parse_args(argv)
    args.out_dir.mkdir(parents=True, exist_ok=True)
    ring = parse_config(tomllib.loads(args.config.read_text())).ring
    split_radius_m = geometry_of(ring, wall_height_m=0.0).split_radius_m
    reference = args.threshold_rate or max(args.rates)  # the scaled paper threshold at this rate, times its window
    strain = scaled_min_strain_rate_per_s(reference, split_radius_m) * 0.5 * args.turns / reference
    with ThreadPoolExecutor(args.processes) as pool:
        runs = list(pool.map(lambda rate: run_rate(args.config, args.out_dir, rate, args.turns, args.snapshot_turns, args.adhesion,
                                                   args.settings), args.rates))
    rows = [analyse(run, rate, args.turns, strain) for run, rate in zip(runs, args.rates)]
    (args.out_dir / "summary.json").write_text(json.dumps(rows, indent=1))
    for row in rows:
        print(f"f_o = {row['rotation_frequency_per_s']} 1/s: |tau|/p = {row['tau_over_p_through_origin']:.3f}, "
              f"({row['below_surface']['tau_over_p_through_origin']:.3f} below the surface margin), "
              f"torque imbalance {100 * row['torque_imbalance']:+.1f} %, {row['band_bins']} band bins, "
              f"fill nu {row['fill_interior_volume_fraction']:.3f} interior, {row['fill_whole_cell_volume_fraction']:.3f} whole cell")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
