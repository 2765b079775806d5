"""The calibration's tester program at given parameters, against a yield-locus target, point by point.

Runs, on the tester of `experiments/shear_tester.toml` (at `--seed`), what `jdem calibrate`'s fresh tester sample
runs for the target's pre-shear stresses at (kc/k2, μ) = (`--kc-over-k2`, `--mu`): the fill consolidated and
pre-sheared, then for each of the target's yield points relax, unload and shear to failure with the servo set to
the σ_sh the target measured, each followed by the next pre-shear (`calibration.tester_block`; without the
differentiated window). It prints, per yield point, the servo's set-point, the model's σ over its peak window
(what the servo let σ rise to while the sample failed) and the model's τ_sh against the target's:

    .venv/bin/python experiments/tester_servo_check.py recovery/kc1_mu0.15/yield.csv --kc-over-k2 1.0 --mu 0.15 --seed 2

With `--misfit` it runs instead exactly the calibration's misfit of the tester's part at those parameters
(`calibration.tester_block.iterate_tester` without tangents, as the profile and the between-sample check run it,
with the calibration's default window of 1,000 steps) and prints every response's model value against the
target's, its standardised residual r and the total Σ r²: whether two parameter pairs fit the target alike.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import jax.numpy as jnp
import numpy as np

from calibration import tester_block
from calibration.objective import to_unconstrained
from calibration.start import other_fill
from calibration.tester_targets import read_any_target, with_relative_errors
from jdem.scenarios import load_config_table, parse_config

TESTER = Path(__file__).resolve().parent / "shear_tester.toml"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("target", type=Path, help="a yield-locus target (the CSV of jdem shear-test)")
    parser.add_argument("--kc-over-k2", type=float, required=True)
    parser.add_argument("--mu", type=float, required=True)
    parser.add_argument("--seed", type=int, default=1, help="the fill's seed (default the preset's, 1)")
    parser.add_argument("--misfit", action="store_true", help="the calibration's misfit of every response instead (module doc)")
    args = parser.parse_args()
    config = parse_config(load_config_table(TESTER))
    if args.seed != config.run.seed:
        config = other_fill(config, args.seed)
    target = with_relative_errors(read_any_target(args.target, min_points=3), 0.1, 0.01)
    problem = tester_block.tester_problem(config, [(0, target)], relaxation_s=0.2, measured_steps=1000 if args.misfit else 1, show_progress=False)
    z = np.asarray(to_unconstrained(args.kc_over_k2, args.mu))
    if args.misfit:
        cells = tuple(tester_block.TesterCell(problem.tester.system, None) for _ in problem.cells)  # fresh samples: templates only
        progress = tester_block.TesterProgress(cells, np.full(len(problem.responses), np.nan))
        iteration, _ = tester_block.iterate_tester(problem, tester_block.TesterWindows(problem, (0, 1)), progress, z, with_tangents=False)
        for response, value, residual in zip(problem.responses, iteration.model_values, iteration.residual):
            print(f"{response.label:32s} | target {response.value:8.4g} ± {response.error:6.3g} | model {value:8.4g} | r = {residual:+.2f}")
        print(f"Σ r² = {float(np.sum(iteration.residual ** 2)):.4g} over {len(problem.responses)} responses "
              f"at kc/k2 = {args.kc_over_k2:g}, μ = {args.mu:g}, fill seed {args.seed}")
        return
    law = problem.law_at(jnp.asarray(z))
    print("pre-shear (Pa) | set-point (Pa) | model's σ at the peak (Pa) | model τ_sh (Pa) | target τ_sh (Pa)")
    for cell, stress in enumerate(problem.cells):
        system, state, _ = tester_block.fresh_sample(problem, problem.tester.system, law, cell)
        phases = problem.program(cell)
        points = iter(r for r in problem.responses if r.cell == cell and r.quantity == "yield_shear")
        for start in range(2, len(phases), 4):
            system, state, rows, peak = tester_block.shear_to_failure(problem, system, state, law, phases[start : start + 3])
            point = next(points)
            print(f"{stress:.4g} | {phases[start + 2].target_stress_Pa:.4g} | {np.mean(np.asarray(rows.normal_Pa)[peak]):.4g} | "
                  f"{np.mean(np.asarray(rows.shear_Pa)[peak]):.4g} | {point.value:.4g} ± {point.error:.2g}", flush=True)
            if start + 3 < len(phases):
                system, state, _ = tester_block.run_phase(problem, system, state, law, phases[start + 3])


if __name__ == "__main__":
    main()
