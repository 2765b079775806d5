"""How noisy is a calibration cell's locus, and how much of it does averaging and selection remove?

    .venv/bin/python experiments/locus_noise.py --checkpoint preshear.checkpoint.h5 --target target_locus.csv \
        --kc-over-k2 0.3 --mu 0.2 --windows 176

From a pre-sheared `jdem run` checkpoint, `--windows` forward windows of `--window-steps` steps run at
(kc/k2, μ) (`jdem.forward.run_window`, each continuing the last), and their coarse-grained sums are kept.
Against the target (binned in `--target-bins` pressure groups and given relative standard deviations
as `jdem calibrate` does: `calibration.targets.binned`, `calibration.objective.with_relative_uncertainty`) it
prints, for blocks of B consecutive windows (B = 1, 4, 11, 44, all): the mean over the blocks and the
scatter between them of the mean standardised residual of the block's locus (the bins' mean of
r_b = (|τ_b| − τ_target(p_b)) / s_b, `calibration.objective.residuals`), with the bins selected (γ̇ ≥
γ̇_c) on the block's own average and on the average of all the windows; and, for every block of 44
windows, the mean residual of the single windows in it against that of their average (the bias of a
short window's |τ|). At the target's own parameters the residuals measure the noise of the objective
and its bias. Results: docs/notes/2026-12-20-calibration-recovery.md, "The objective's noise at the
target's own parameters"; what they mean for a calibration: docs/calibration.md, "Known limits".
"""

from __future__ import annotations

import argparse
from pathlib import Path

import jax
import numpy as np

import jdem  # noqa: F401  (float64)
from jdem.analysis.coarse_graining import BinSums, combine_all
from jdem.analysis.locus import locus_bins
from jdem.forward import ring_window_spec, run_window, window_fields
from jdem.runs.restart import load_restart

from calibration.objective import residuals, with_relative_uncertainty
from calibration.optimizer import pressure_groups
from calibration.targets import binned, read_target

BLOCK_OF_AN_ITERATION = 44  # 40 relaxation + 4 measured windows


def window_sums(checkpoint: Path, kc_over_k2: float, mu: float, windows: int, steps: int, steps_per_frame: int):
    """The sums of `windows` consecutive forward windows from the checkpoint at (kc/k2, μ), and the window and kernel."""
    restart = load_restart(checkpoint)
    spec, kernel = ring_window_spec(restart.config, restart.state, restart.particles, steps, steps_per_frame)
    law = restart.law.with_adhesion_and_friction(kc_over_k2 * float(restart.law.spring.elastic_stiffness_N_per_m), mu)
    system, state, sums = restart.system, restart.state, []
    for _ in range(windows):
        system, result = run_window(system, spec, kernel, state, law, restart.particles)
        state = result.state
        sums.append(jax.device_get(result.sums))
    return sums, spec, kernel


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", type=Path, required=True, help="a pre-sheared jdem run checkpoint of the cell")
    parser.add_argument("--target", type=Path, required=True, help="the target CSV (e.g. of jdem locus)")
    parser.add_argument("--kc-over-k2", type=float, required=True)
    parser.add_argument("--mu", type=float, required=True)
    parser.add_argument("--windows", type=int, default=4 * BLOCK_OF_AN_ITERATION)
    parser.add_argument("--window-steps", type=int, default=1000)
    parser.add_argument("--steps-per-frame", type=int, default=50)
    parser.add_argument("--target-bins", type=int, default=8)
    args = parser.parse_args()

    points = read_target(args.target, min_points=3, drop_tensile=True)
    target = with_relative_uncertainty(binned(points, args.target_bins) if points.count > 2 * args.target_bins else points)
    edges = pressure_groups(target)
    sums, spec, kernel = window_sums(args.checkpoint, args.kc_over_k2, args.mu, args.windows, args.window_steps, args.steps_per_frame)

    def bins_of(block_sums: BinSums):
        fields = window_fields(spec, kernel, block_sums)
        candidates = locus_bins(fields, 0.0)
        selected = np.asarray(locus_bins(fields, spec.min_strain_rate_per_s).weight) > 0.0
        return np.asarray(residuals(candidates, target, None)), np.asarray(candidates.weight) > 0.0, selected

    def mean_residual(block_sums: BinSums, selected: np.ndarray | None = None) -> float:
        vector, candidate, own = bins_of(block_sums)
        used = candidate & (own if selected is None else selected)
        return float(vector[used].mean()) if used.any() else float("nan")

    everything = combine_all(sums)
    long_selection = bins_of(everything)[2]
    print(f"{len(sums)} windows of {args.window_steps} steps at kc/k2 = {args.kc_over_k2:g}, mu = {args.mu:g}; "
          f"target {args.target} in {target.count} groups from {edges[0]:.3g} to {edges[-1]:.3g} Pa")
    print("block  blocks  own selection: mean  scatter   selection of all windows: mean  scatter")
    for size in sorted({1, 4, 11, BLOCK_OF_AN_ITERATION, len(sums)}):
        blocks = [combine_all(sums[start:start + size]) for start in range(0, len(sums) - size + 1, size)]
        own = np.array([mean_residual(block) for block in blocks])
        shared = np.array([mean_residual(block, long_selection) for block in blocks])
        scatter = lambda values: float(np.nanstd(values, ddof=1)) if len(values) > 1 else float("nan")  # noqa: E731
        print(f"{size:5d}  {len(blocks):6d}  {np.nanmean(own):+.4f}  {scatter(own):.4f}        "
              f"{np.nanmean(shared):+.4f}  {scatter(shared):.4f}")
    print("blocks of 44: single windows' mean residual against their average's (selection of the block's average)")
    for start in range(0, len(sums) - BLOCK_OF_AN_ITERATION + 1, BLOCK_OF_AN_ITERATION):
        block = sums[start:start + BLOCK_OF_AN_ITERATION]
        selection = bins_of(combine_all(block))[2]
        singles = np.nanmean([mean_residual(window, selection) for window in block])
        print(f"  windows {start + 1}-{start + len(block)}: single {singles:+.4f}, average {mean_residual(combine_all(block)):+.4f}")


if __name__ == "__main__":
    main()
