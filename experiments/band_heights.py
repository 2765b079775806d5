"""The band's surface position against the filling height, beside Fenistein and van Hecke's law.

    .venv/bin/python experiments/band_heights.py                     # N = 666 and 999 (H ~ 10, 15 mm) + the study's kc = 0 run
    .venv/bin/python experiments/band_heights.py --counts 666 999 1398 --duration 0.7

Runs the study cell (`experiments/ring_study.toml`, kc = 0) with N free particles for each `--counts`
(or reuses / resumes those runs in `--out-dir`, files band_N<count>.h5; the study's own
kc_0.h5 of `paper_study.py` is used for N = 1398 when present), fits the tangential
velocity profile of the top slice (`jdem profile`, from `--from`), and prints R_c at the top
slice against (Rs − R_c)/Rs = (H/Rs)^{5/2} (D. Fenistein, J. W. van de Meent & M. van Hecke,
PRL 92, 094301 (2004); docs/ring_cell.md), with H measured from the run.
"""

from __future__ import annotations

import argparse
import sys
import tomllib
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from paper_study import REPOSITORY, jdem, simulate, top_band_centre  # noqa: E402

from jdem.analysis.band_profile import fenistein_van_hecke_surface_centre  # noqa: E402
from jdem.runs.run_file import open_run  # noqa: E402
from jdem.scenarios.ring_geometry import surface_height_m  # noqa: E402
from jdem.scenarios import parse_config  # noqa: E402
from jdem.scenarios.ring_cell import geometry_of  # noqa: E402


def filling_height_m(run_path: Path, start_s: float) -> float:
    """H (m): the median column top of the free particles, averaged over the snapshots at t ≥ start_s."""
    with open_run(run_path) as run:
        config = parse_config(tomllib.loads(run.config_toml))
        geometry = geometry_of(config.ring, wall_height_m=0.0)
        free = ~run.fixed
        column = 4.0 * config.particles.mean_radius_m
        heights = [
            surface_height_m(run.snapshot(index).position_m[free], run.radius_m[free], geometry, column)
            for index in np.flatnonzero(run.time_s >= start_s)
        ]
    return float(np.mean(heights))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="band_heights", description=__doc__.split("\n\n")[0])
    parser.add_argument("--config", type=Path, default=REPOSITORY / "experiments" / "ring_study.toml")
    parser.add_argument("--counts", type=int, nargs="+", default=[666, 999, 1398], help="free particle counts")
    parser.add_argument("--duration", type=float, default=0.7, help="shear duration (s) of the runs made here")
    parser.add_argument("--from", dest="start_s", type=float, default=0.35, help="start of the profile window (s)")
    parser.add_argument("--out-dir", type=Path, default=REPOSITORY / "out" / "study")
    args = parser.parse_args(argv)
    config = parse_config(tomllib.loads(args.config.read_text()))
    split = geometry_of(config.ring, wall_height_m=0.0).split_radius_m
    args.out_dir.mkdir(parents=True, exist_ok=True)
    rows = []
    for count in args.counts:
        run_path = args.out_dir / f"band_N{count}.h5"
        study_run = args.out_dir / "kc_0.h5"
        if count == config.run.particle_count and study_run.exists():
            run_path = study_run
        else:
            assignments = [f"run.particle_count={count}", "contact.adhesive_over_elastic=0", f"run.duration_s={args.duration:g}"]
            simulate(args.config, assignments, run_path, args.duration)
        profile_csv = args.out_dir / f"band_{run_path.stem}.profile.csv"
        jdem("profile", str(run_path), "--from", f"{args.start_s:g}", "--out", str(profile_csv), "--force")
        height = filling_height_m(run_path, args.start_s)
        band = top_band_centre(profile_csv)
        predicted = fenistein_van_hecke_surface_centre(split, height)
        rows.append((count, height, band, predicted))
    lines = ["| N | H (mm) | H/Rs | top slice z (mm) | R_c measured (mm) | W (mm) | rms | R_c Fenistein–van Hecke (mm) |",
             "|---|---|---|---|---|---|---|---|"]
    for count, height, band, predicted in rows:
        lines.append(
            f"| {count} | {height * 1e3:.2f} | {height / split:.3f} | {band['height_m'] * 1e3:.2f} | {band['centre_m'] * 1e3:.2f} | "
            f"{band['width_m'] * 1e3:.2f} | {band['residual_rms']:.3f} | {predicted * 1e3:.2f} |"
        )
    table = "\n".join(lines) + "\n"
    (args.out_dir / "band_heights.md").write_text(table)
    print(table)
    return 0


if __name__ == "__main__":
    sys.exit(main())
