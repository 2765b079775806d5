"""Do the batch-means standard errors of `jdem locus` hold? The two halves of a window against their errors.

    .venv/bin/jdem run jdem/presets/demo.toml --out run.h5 --set run.duration_s=6.4 --set run.snapshot_interval_s=0.01
    .venv/bin/python experiments/block_errors.py run.h5 --from 0.4 --blocks 3 5 10 20 40 80

The window t >= `--from` of a ring-cell run is cut into two halves of equal snapshot counts, averaged on one
grid (bins of a0 up to the whole window's top, a Gaussian kernel of width a0: `jdem fields`' defaults) with B
blocks each (`jdem.runs.run_averaging.window_fields`). On the bins of the whole window's locus (γ̇ at least the
paper's threshold scaled to the cell, p > 0) it prints, for each B, z = (x₁ − x₂) / √(s₁² + s₂²) of |τ| and of
p, x the halves' values and s their standard errors (`jdem.analysis.locus.block_standard_error`): rms z near 1
where the errors hold (for few blocks a little above: z then follows a t-distribution of about 2(B − 1)
degrees of freedom, rms √(ν/(ν − 2)), printed beside it), larger where the blocks are correlated; and
the blocking check of the first half's |τ| (`jdem.analysis.locus.blocking_check`). Results: docs/averaging.md,
"Standard errors".
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import numpy as np

import jdem  # noqa: F401  (float64)
from jdem.analysis.coarse_graining import Kernel, square_bins_grid
from jdem.analysis.locus import block_standard_error, blocking_check, scaled_min_strain_rate_per_s, sheared_bins
from jdem.runs.ring_run import ring_run
from jdem.runs.run_averaging import material_top_m, window_fields, window_indices
from jdem.runs.run_file import open_run
from jdem.scenarios.ring_cell import geometry_of


def rms(values: np.ndarray) -> float:
    return float(np.sqrt(np.mean(values**2)))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", type=Path, help="a ring-cell run file")
    parser.add_argument("--from", dest="start_s", type=float, required=True, help="the window's start (s)")
    parser.add_argument("--blocks", type=int, nargs="+", default=[3, 5, 10, 20], help="blocks per half")
    args = parser.parse_args()
    with open_run(args.run) as run:
        cell = ring_run(run)
        mean_radius = cell.config.particles.mean_radius_m
        whole = window_indices(run, args.start_s, None)
        grid = square_bins_grid(cell.geometry, material_top_m(run, whole), mean_radius)
        kernel = Kernel.gaussian(mean_radius)
        ring = cell.config.ring
        min_rate = scaled_min_strain_rate_per_s(ring.rotation_frequency_per_s, geometry_of(ring, wall_height_m=0.0).split_radius_m)
        fields, _ = window_fields(run, cell.geometry, whole, grid, kernel, show_progress=False)
        chosen = sheared_bins(fields, min_rate) & (np.asarray(fields.pressure_Pa) > 0.0)
        halves = np.array_split(whole, 2)
        half_s = float(run.time_s[halves[0][-1]] - run.time_s[halves[0][0]])
        print(f"{args.run}: {whole.size} snapshots, t = {run.time_s[whole[0]]:.4g} to {run.time_s[whole[-1]]:.4g} s; "
              f"{int(chosen.sum())} locus bins at strain rate >= {min_rate:.4g} 1/s")
        for blocks in args.blocks:
            averaged = [window_fields(run, cell.geometry, half, grid, kernel, False, blocks) for half in halves]
            line = f"B = {blocks:3d} per half (blocks of {half_s / blocks:.3g} s):"
            for name in ("shear_stress_Pa", "pressure_Pa"):
                values = [np.asarray(getattr(half, name))[chosen] for half, _ in averaged]
                errors = [block_standard_error(getattr(stresses, name))[chosen] for _, stresses in averaged]
                z = (values[0] - values[1]) / np.sqrt(errors[0] ** 2 + errors[1] ** 2)
                line += f" {'|tau|' if name == 'shear_stress_Pa' else 'p'} rms z {rms(z):.2f}"
                if name == "shear_stress_Pa":
                    line += f" (|z| < 1: {np.mean(np.abs(z) < 1):.2f}; median error {np.median(errors[0] / values[0]) * 100:.2g} % of |tau|),"
            freedom = 2 * (blocks - 1)
            line += f"; uncorrelated: rms z {math.sqrt(freedom / (freedom - 2)):.2f}" if freedom > 2 else ""
            first = averaged[0][1]
            if blocks >= 4 and first is not None:
                check = blocking_check(first.shear_stress_Pa[:, chosen])
                line += f"; blocking check {check.growth * 100:+.0f} % (limit {check.white_noise_limit * 100:+.0f} %)"
            print(line)


if __name__ == "__main__":
    main()
