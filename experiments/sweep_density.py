"""Could the packing's density be a second observable beside the locus? Two measures, per sweep member.

    .venv/bin/python experiments/sweep_density.py sweep/ --from 0.4

For every completed member of a `jdem sweep` of a ring cell:

1. **ν on the locus, by pressure.** The window t ≥ `--from` is split into two halves of equal time; in
   each, the mean volume fraction ν of the locus's bins (`jdem.analysis.locus.select_locus_points`:
   γ̇ ≥ γ̇_c, p > 0) in each of the pressure groups `--pressure-edges`. The two halves are
   independent estimates: their difference is the noise of the measure, against which the members'
   differences must stand out for ν to tell parameters apart.
2. **The bed's height.** The free particles' mean height z̄ (mm) in blocks of `--block` seconds over
   the whole run: with the particle count fixed, a bed that dilates (lower bulk density) raises z̄.
   A steady value is a critical-state density; a drift means the packing is still changing.

Results: docs/notes/2026-12-20-calibration-identifiability.md, "A second observable: the packing's density".
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

import jdem  # noqa: F401  (float64)
from jdem.analysis.locus import select_locus_points
from jdem.runs.run_averaging import default_window_fields
from jdem.runs.run_file import open_run

from sweep_halves import sweep_halves


def grouped_volume_fraction(run_path: Path, start_s: float, end_s: float, min_rate_per_s: float,
                            edges_Pa: np.ndarray) -> list[float]:
    """The mean ν of the locus's bins (p > 0) in each pressure group [edges_Pa[k], edges_Pa[k+1]) (NaN if none)."""
    with open_run(run_path) as run:
        points = select_locus_points(default_window_fields(run, start_s, end_s), min_rate_per_s)
    pressure, fraction = np.asarray(points.pressure_Pa), np.asarray(points.volume_fraction)
    group = np.digitize(pressure, edges_Pa) - 1
    return [float(fraction[chosen].mean()) if (chosen := (group == k) & (pressure > 0.0)).any() else float("nan")
            for k in range(len(edges_Pa) - 1)]


def mean_height_blocks_mm(run_path: Path, block_s: float) -> list[float]:
    """The free particles' mean height z̄ (mm) averaged over the snapshots of each block of `block_s` seconds."""
    with open_run(run_path) as run:
        free = ~np.asarray(run.dataset("particles/fixed")[:], bool)
        times, heights = [], []
        for index in range(run.snapshot_count):
            snapshot = run.snapshot(index)
            height = np.asarray(snapshot.position_m)[:, 2]
            times.append(snapshot.time_s)
            heights.append(float(np.mean(height[free])))
    block = np.floor(np.asarray(times) / block_s + 1e-9).astype(int)
    return [1e3 * float(np.mean(np.asarray(heights)[block == k])) for k in np.unique(block)]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("sweep", type=Path, help="a completed jdem sweep of a ring cell")
    parser.add_argument("--from", dest="start_s", type=float, required=True, help="the window's start (s)")
    parser.add_argument("--pressure-edges", type=float, nargs="+", default=[0.0, 100.0, 200.0, 300.0, 450.0, 700.0, 2000.0],
                        help="edges of the pressure groups (Pa)")
    parser.add_argument("--block", type=float, default=0.2, help="block length of the bed's height series (s)")
    args = parser.parse_args()

    sweep = sweep_halves(args.sweep, args.start_s)
    paths, min_rate = sweep.paths, sweep.min_rate_per_s
    start_s, middle_s, end_s = sweep.start_s, sweep.middle_s, sweep.end_s
    edges = np.asarray(args.pressure_edges)
    groups = " | ".join(f"{low:g}-{high:g} Pa" for low, high in zip(edges[:-1], edges[1:]))
    print(f"nu on the locus (bins at >= {min_rate:.3g} 1/s), {start_s:g}-{middle_s:g} s / {middle_s:g}-{end_s:g} s; "
          f"then the bed's mean height (mm) per {args.block:g} s")
    print(f"| kc/k2, mu | {groups} | mean height z (mm) |")
    print("|---|" + "---:|" * (len(edges) - 1) + "---|")
    for member in sweep.members:
        run_path = paths.member(member).run
        halves = [grouped_volume_fraction(run_path, start, end, min_rate, edges)
                  for start, end in ((start_s, middle_s), (middle_s, end_s))]
        fractions = " | ".join(f"{first:.3f} / {second:.3f}" for first, second in zip(*halves))
        heights = " ".join(f"{height:.3f}" for height in mean_height_blocks_mm(run_path, args.block))
        contact = member.config.contact
        print(f"| ({contact.adhesive_over_elastic:g}, {contact.friction_coefficient:g}) | {fractions} | {heights} |")


if __name__ == "__main__":
    main()
