"""Gradients through a window of the forward map (`jdem.forward`): time, memory and chaos against W.

From a pre-sheared ring-cell state (`--checkpoint`, a run's ``*.checkpoint.h5``, loaded with
`jdem.runs.restart.load_restart`), for each window length W (`--windows`) the window map
`make_window_map(system, WindowSpec(W, ...), kernel)` is run with the contact law's adhesive
stiffness kc and sliding friction μ replaced by parameters p = (kc, μ) (`ContactLaw.with_adhesion_and_friction`), and
the scalar differentiated is the window's Eq. 5 friction μ*(p) (`result.fit.friction`, the
closed-form weighted fit at p_f over the bins with γ̇ ≥ γ̇_c; the selection of bins is held fixed
inside a window, as in `jdem.analysis.locus.locus_bins`).

Averaging, as `jdem fields` by default: bins of the mean radius a0 in r over Ri..Ro
(round((Ro − Ri)/a0) bins) and in z from 0 up to the highest free-particle top of the start state
(rounded up to whole bins), a Gaussian kernel of width a0, the analytic walls for the wall
correction; frames every `--steps-per-frame` steps; γ̇_c scaled from the paper's 0.08 1/s by the
wall speed at the split (`scaled_min_strain_rate_per_s(f_o, Rs)`) unless `--min-strain-rate`.

Measured for each W, in a fresh worker process per W (so that its peak RSS is its own):

- forward: `jax.jit(window → μ*)` compiled ahead of time (`lower(p).compile()`, the compile time
  reported apart), called once at p0 as the warm-up, then timed: the median over the finite-
  difference calls (all at the same shapes), or one more call at p0 when there are none;
- gradient: `jax.jit(jax.value_and_grad(μ*))` with respect to p, compiled ahead of time, one
  warm-up call for W ≤ `--warmup-max-window` (above it the timed call is the first call of the
  compiled executable: no tracing or compilation is left in it), then one timed call; the ratio
  gradient/forward (goal ≤ 3);
- memory: XLA's buffer sizes of the compiled function (`Compiled.memory_analysis()`: arguments +
  outputs + temporaries − aliased), for the forward and the gradient, and the worker's peak
  resident set size (`ru_maxrss`, at its end: the gradient dominates it);
- the same gradient without checkpointing (`steps_per_checkpoint = W`: one `jax.checkpoint`
  segment holding the whole window, so the backward pass stores every step, as a plain scan
  would) in its own worker: timed and measured for W ≤ `--single-segment-max-window` (unless XLA's
  buffers exceed `--max-run-MiB`), compiled only (XLA's sizes, nothing run) up to
  `--single-segment-compile-max-window`;
- chaos: central finite differences (μ*(p + h p_i e_i) − μ*(p − h p_i e_i)) / (2 h p_i) for each
  relative step h of `--fd-steps` and each parameter, |AD − FD| / |FD|, with the perturbed runs'
  μ* refitted on the bins selected at p0 (the derivative AD computes); the FD of the re-selected
  μ* (what `jdem locus` would give for each run) and how many bins changed selection are kept too.

The checkpointed segment length S is `WindowSpec`'s default (the multiple of the frame interval
closest to √W) or `--steps-per-checkpoint`, reported per row. Every window's contact-list overflow and non-finite flags are
checked (an overflow at p0 grows the capacities and recompiles, as `jdem.forward.run_window`).

Workers run one at a time (`--jobs 1`), or `--jobs` at a time, started in W order (on a shared
machine this takes a larger share of it; the times of each worker are its own, under the load
reported with it). A row is printed (and flushed, and `--json` rewritten) as each W completes,
smallest W first; `--time-budget-s` skips a worker whose extrapolated cost (from the last finished
worker of its kind, linear in W past compiling) would not fit in what is left. At the end: the
table, the memory growth exponents d log M / d log W, the AD–FD table and one JSON line.

    python -m benchmarks.gradient --checkpoint out/ring_tiny_preshear.checkpoint.h5 \\
        --windows 100 300 1000 3000 10000 --jobs 2 --json gradient.json

The start state of docs/performance.md ("Gradients through a window"): `experiments/ring_tiny.toml`
with kc/k2 = 1/10, filled for 0.1 s and sheared to t = 0.1 s:

    jdem run experiments/ring_tiny.toml --set run.duration_s=0.05 --set contact.adhesive_over_elastic=0.1 \\
        --set filling.max_duration_s=0.1 --out out/ring_tiny_preshear.h5
    jdem run (the same) --resume --until 0.1
"""

from __future__ import annotations

import argparse
import concurrent.futures
import json
import math
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

import jdem  # noqa: F401  (enables float64)
import jax
import jax.numpy as jnp

from jdem.analysis.coarse_graining import Kernel
from jdem.analysis.locus import LocusBins, fit_parabolic_locus_weighted
from jdem.forward import WindowSpec, make_window_map, ring_window_spec
from jdem.runs.restart import Restart, load_restart
from jdem.scenarios.ring_cell import geometry_of
from jdem.simulate.engine import with_capacity

from benchmarks.prepared import load_average, memory_MiB, peak_rss_MiB

PARAMETERS = ("kc", "mu")


# --------------------------------------------------------------------------- setup


def averaging_setup(restart: Restart, steps: int, steps_per_frame: int, **window: object) -> tuple[WindowSpec, Kernel, dict]:
    """`jdem fields`' default window of the start state (`jdem.forward.ring_window_spec`), and a description."""
    config = restart.config
    spec, kernel = ring_window_spec(config, restart.state, restart.particles, steps, steps_per_frame, **window)
    grid, geometry = spec.grid, geometry_of(config.ring, wall_height_m=0.0)
    description = {
        "bin_size_m": config.particles.mean_radius_m, "radial_bins": grid.radial_bins, "height_bins": grid.height_bins,
        "grid_top_m": grid.height_range_m[1], "inner_radius_m": geometry.inner_radius_m,
        "split_radius_m": geometry.split_radius_m, "outer_radius_m": geometry.outer_radius_m,
        "rotation_frequency_per_s": config.ring.rotation_frequency_per_s,
    }
    return spec, kernel, description


def start_parameters(restart: Restart) -> np.ndarray:
    law = restart.law
    return np.array([float(law.adhesion.adhesive_stiffness_N_per_m), float(law.tangential.friction_coefficient)])


def timed(function, *arguments):
    start = time.perf_counter()
    output = jax.block_until_ready(function(*arguments))
    return output, time.perf_counter() - start


# --------------------------------------------------------------------------- worker (one W)


def worker(args: argparse.Namespace, steps: int, single_segment: bool, run_it: bool) -> dict:
    """One W in this process: the checkpointed forward, gradient and FD, or the single-segment gradient."""
    restart = load_restart(args.checkpoint)
    spec, kernel, _ = averaging_setup(
        restart, steps, args.steps_per_frame, min_strain_rate_per_s=args.min_strain_rate,
        steps_per_checkpoint=steps if single_segment else args.steps_per_checkpoint,
    )
    rate = spec.min_strain_rate_per_s
    p0 = jnp.asarray(start_parameters(restart))
    system, state, particles = restart.system, restart.state, restart.particles
    row: dict = {"steps": steps, "single_segment": single_segment, "segment_steps": spec.segment_steps,
                 "min_strain_rate_per_s": rate}

    def functions(system):
        window = make_window_map(system, spec, kernel)

        def outputs(p):
            result = window(state, restart.law.with_adhesion_and_friction(p[0], p[1]), particles)
            flags = jnp.stack([result.overflow, result.nonfinite])
            return result.fit.friction, (result.locus, flags, result.needed_pairs, result.needed_per_cell)

        def friction(p):
            return outputs(p)[0]

        return outputs, friction

    if single_segment:
        _, friction = functions(system)
        start = time.perf_counter()
        gradient = jax.jit(jax.value_and_grad(friction)).lower(p0).compile()
        row["gradient_compile_s"] = time.perf_counter() - start
        row["gradient_MiB"] = memory_MiB(gradient)
        if run_it and row["gradient_MiB"] > args.max_run_MiB:
            run_it = False
            row["not_run"] = f"XLA's buffers exceed --max-run-MiB {args.max_run_MiB:g}"
        if run_it:
            if steps <= args.warmup_max_window:
                timed(gradient, p0)
            (value, derivative), row["gradient_s"] = timed(gradient, p0)
            row["friction"] = float(value)
            row["derivative"] = np.asarray(derivative).tolist()
        row["peak_rss_MiB"] = peak_rss_MiB()
        return row

    while True:  # compile the forward; grow the contact list if the window at p0 overflows
        outputs, friction = functions(system)
        start = time.perf_counter()
        forward = jax.jit(outputs).lower(p0).compile()
        row["forward_compile_s"] = time.perf_counter() - start
        (value, (locus0, flags, needed_pairs, needed_cells)), row["forward_first_s"] = timed(forward, p0)
        if not bool(flags[0]):
            break
        grown = system.contact_list.grown(int(needed_pairs), int(needed_cells))
        system, state = with_capacity(system, state, particles, grown)
        row["grown_capacities"] = [grown.pair_capacity, grown.cell_capacity]
    row["forward_MiB"] = memory_MiB(forward)
    row["friction"] = float(value)
    row["locus_bins"] = int(np.sum(np.asarray(locus0.weight)))
    row["nonfinite"] = bool(flags[1])
    weight0 = np.asarray(locus0.weight)

    start = time.perf_counter()
    gradient = jax.jit(jax.value_and_grad(friction)).lower(p0).compile()
    row["gradient_compile_s"] = time.perf_counter() - start
    row["gradient_MiB"] = memory_MiB(gradient)
    if steps <= args.warmup_max_window:
        timed(gradient, p0)
    (grad_value, derivative), row["gradient_s"] = timed(gradient, p0)
    derivative = np.asarray(derivative)
    row["derivative"] = derivative.tolist()
    row["gradient_primal_relative_difference"] = abs(float(grad_value) - float(value)) / abs(float(value))
    row["relative_derivative"] = (derivative * np.asarray(p0)).tolist()  # p_i dμ*/dp_i

    forward_times = []
    finite_differences = []
    any_flag = False
    for h in (args.fd_steps if steps <= args.fd_max_window else args.fd_reduced_steps):
        entry = {"h": h, "fd": [], "fd_reselected": [], "relative_difference": [], "selection_changes": []}
        for i in range(len(PARAMETERS)):
            delta = h * float(p0[i])
            sides = []
            for sign in (1.0, -1.0):
                (mu_star, (locus, flags, _, _)), seconds = timed(forward, p0.at[i].add(sign * delta))
                forward_times.append(seconds)
                any_flag |= bool(flags[0]) or bool(flags[1])
                fixed = fit_parabolic_locus_weighted(
                    LocusBins(locus.pressure_Pa, locus.shear_stress_Pa, locus.strain_rate_per_s, jnp.asarray(weight0)),
                    spec.pressure_scale_Pa,
                ).friction
                sides.append((float(fixed), float(mu_star), int(np.sum(np.asarray(locus.weight) != weight0))))
            fd = (sides[0][0] - sides[1][0]) / (2.0 * delta)
            entry["fd"].append(fd)
            entry["fd_reselected"].append((sides[0][1] - sides[1][1]) / (2.0 * delta))
            entry["relative_difference"].append(abs(float(derivative[i]) - fd) / abs(fd) if fd != 0.0 else math.inf)
            entry["selection_changes"].append(max(sides[0][2], sides[1][2]))
        finite_differences.append(entry)
    if not forward_times:
        _, seconds = timed(forward, p0)
        forward_times.append(seconds)
    row["forward_s"] = statistics.median(forward_times)
    row["forward_calls"] = len(forward_times)
    row["perturbed_flags"] = any_flag
    row["gradient_over_forward"] = row["gradient_s"] / row["forward_s"]
    row["finite_differences"] = finite_differences
    row["peak_rss_MiB"] = peak_rss_MiB()
    return row


# --------------------------------------------------------------------------- driver


def run_worker(args: argparse.Namespace, steps: int, single_segment: bool, run_it: bool) -> dict:
    command = [sys.executable, "-m", "benchmarks.gradient", "--worker", str(steps), "--checkpoint", str(args.checkpoint),
               "--steps-per-frame", str(args.steps_per_frame), "--warmup-max-window", str(args.warmup_max_window),
               "--fd-max-window", str(args.fd_max_window), "--fd-steps", *map(str, args.fd_steps)]
    if args.fd_reduced_steps:
        command += ["--fd-reduced-steps", *map(str, args.fd_reduced_steps)]
    if args.min_strain_rate is not None:
        command += ["--min-strain-rate", str(args.min_strain_rate)]
    if args.steps_per_checkpoint is not None:
        command += ["--steps-per-checkpoint", str(args.steps_per_checkpoint)]
    command += ["--max-run-MiB", str(args.max_run_MiB)]
    if single_segment:
        command += ["--single-segment"] + ([] if run_it else ["--compile-only"])
    start = time.perf_counter()
    completed = subprocess.run(command, capture_output=True, text=True)
    if completed.returncode != 0:
        raise RuntimeError(f"worker {steps} failed:\n{completed.stderr[-4000:]}")
    result = json.loads(completed.stdout.strip().splitlines()[-1])
    result["worker_wall_s"] = time.perf_counter() - start
    result["load_average"] = load_average()
    return result


HEADER = (
    f"{'W':>6} {'S':>4} {'fwd s':>8} {'grad s':>8} {'grad/fwd':>8} {'compile f/g s':>13} "
    f"{'XLA fwd':>8} {'XLA grad':>9} {'RSS':>7} | {'1 seg grad s':>12} {'XLA 1 seg':>10} {'RSS 1 seg':>9} | "
    f"{'mu*':>8} {'kc dmu/dkc':>11} {'mu dmu/dmu':>11} {'bins':>5}"
)


def format_row(row: dict) -> str:
    single = row.get("single_segment_result") or {}
    k, m = row["relative_derivative"]
    return (
        f"{row['steps']:>6} {row['segment_steps']:>4} {row['forward_s']:>8.2f} {row['gradient_s']:>8.2f} "
        f"{row['gradient_over_forward']:>8.2f} {row['forward_compile_s']:>6.0f}/{row['gradient_compile_s']:<6.0f} "
        f"{row['forward_MiB']:>8.1f} {row['gradient_MiB']:>9.1f} {row['peak_rss_MiB']:>7.0f} | "
        f"{single.get('gradient_s', math.nan):>12.2f} {single.get('gradient_MiB', math.nan):>10.1f} "
        f"{single.get('peak_rss_MiB', math.nan) if 'gradient_s' in single else math.nan:>9.0f} | "
        f"{row['friction']:>8.4f} {k:>11.3g} {m:>11.3g} {row['locus_bins']:>5}"
    )


def format_fd(row: dict) -> list[str]:
    lines = []
    for entry in row["finite_differences"]:
        parts = [f"{name}: FD {fd:.4g} (|AD-FD|/|FD| {rel:.2g}, reselected FD {fdr:.4g}, {changes} bins changed)"
                 for name, fd, rel, fdr, changes in zip(PARAMETERS, entry["fd"], entry["relative_difference"],
                                                         entry["fd_reselected"], entry["selection_changes"])]
        lines.append(f"    W={row['steps']:<6} h={entry['h']:<7g} " + "; ".join(parts))
    return lines


def drift_table(rows: list[dict]) -> list[str]:
    steps = sorted({entry["h"] for row in rows for entry in row["finite_differences"]}, reverse=True)
    head = f"{'W':>6} " + " ".join(f"{f'kc h={h:g}':>11} {f'mu h={h:g}':>11}" for h in steps)
    lines = ["|AD - FD| / |FD| (FD on the p0 selection of bins):", head]
    for row in rows:
        by_h = {entry["h"]: entry["relative_difference"] for entry in row["finite_differences"]}
        cells = [f"{by_h[h][0]:>11.2g} {by_h[h][1]:>11.2g}" if h in by_h else f"{'-':>11} {'-':>11}" for h in steps]
        lines.append(f"{row['steps']:>6} " + " ".join(cells))
    return lines


def growth_exponents(rows: list[dict], key: str) -> list[float]:
    """d log(memory) / d log(W) between successive rows."""
    out = []
    for a, b in zip(rows, rows[1:]):
        ma, mb = a.get(key), b.get(key)
        out.append(math.log(mb / ma) / math.log(b["steps"] / a["steps"]) if ma and mb else math.nan)
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", type=Path, default=Path("out/ring_tiny_preshear.checkpoint.h5"),
                        help="the pre-sheared start state, a run's *.checkpoint.h5")
    parser.add_argument("--windows", type=int, nargs="+", default=[100, 300, 1000, 3000, 10000], metavar="W")
    parser.add_argument("--steps-per-frame", type=int, default=50)
    parser.add_argument("--steps-per-checkpoint", type=int, default=None,
                        help="S of the checkpointed gradient (default: WindowSpec's, the multiple of the frame interval closest to sqrt(W))")
    parser.add_argument("--min-strain-rate", type=float, default=None, help="gamma_c (1/s); default scaled from the paper's")
    parser.add_argument("--fd-steps", type=float, nargs="+", default=[1e-2, 1e-3, 1e-4, 1e-6], metavar="H")
    parser.add_argument("--fd-max-window", type=int, default=10**9,
                        help="above this W only the steps of --fd-reduced-steps (default none)")
    parser.add_argument("--fd-reduced-steps", type=float, nargs="*", default=[], metavar="H")
    parser.add_argument("--warmup-max-window", type=int, default=1000, help="a warm-up gradient call up to this W")
    parser.add_argument("--single-segment-max-window", type=int, default=1000,
                        help="run the gradient without checkpointing up to this W")
    parser.add_argument("--single-segment-compile-max-window", type=int, default=3000,
                        help="compile it (XLA's sizes, not run) up to this W")
    parser.add_argument("--max-run-MiB", type=float, default=8192.0,
                        help="compile only (do not run) a single-segment gradient whose XLA buffers exceed this")
    parser.add_argument("--time-budget-s", type=float, default=math.inf,
                        help="skip a W whose cost extrapolated from the last row would not fit")
    parser.add_argument("--jobs", type=int, default=1,
                        help="workers at a time (started in W order; >1 shares the cores between them)")
    parser.add_argument("--json", type=Path, default=None, help="rewritten with the rows so far after each W")
    parser.add_argument("--worker", type=int, default=None, help=argparse.SUPPRESS)
    parser.add_argument("--single-segment", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--compile-only", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)

    if args.worker is not None:
        row = worker(args, args.worker, args.single_segment, not args.compile_only)
        print(json.dumps(row))
        return 0

    restart = load_restart(args.checkpoint)
    _, _, description = averaging_setup(restart, args.steps_per_frame, args.steps_per_frame)
    free = int(np.sum(~np.asarray(restart.particles.fixed)))
    cell = {
        "checkpoint": str(args.checkpoint), "time_s": float(restart.state.time_s),
        "particles": int(restart.particles.radius_m.shape[0]), "free": free,
        "time_step_s": float(restart.system.time_step_s),
        "pair_capacity": restart.system.contact_list.pair_capacity,
        "p0": dict(zip(PARAMETERS, start_parameters(restart).tolist())), **description,
        "steps_per_frame": args.steps_per_frame, "backend": jax.default_backend(),
        "cores": os.cpu_count(), "load_average_start": load_average(),
    }
    del restart
    print(
        f"start state {args.checkpoint}: t = {cell['time_s']:.4g} s, N = {cell['particles']} ({free} free), "
        f"dt = {cell['time_step_s']:.3g} s; grid {description['radial_bins']} x {description['height_bins']} bins of "
        f"{description['bin_size_m'] * 1e3:.3g} mm; p0 = kc {cell['p0']['kc']:.4g} N/m, mu {cell['p0']['mu']:.4g}; "
        f"frames every {args.steps_per_frame} steps; load {cell['load_average_start']}", flush=True,
    )
    print(HEADER, flush=True)
    rows: list[dict] = []
    skipped: list[int] = []
    began = time.perf_counter()
    done: dict[tuple[int, bool], dict] = {}

    def projected_s(steps: int, single_segment: bool) -> float:
        """The cost of a worker extrapolated from the last finished one of its kind (linear in W past compiling)."""
        previous = [row for (w, single), row in sorted(done.items()) if single == single_segment and w < steps]
        if not previous:
            return 0.0
        last = previous[-1]
        compile_s = last.get("forward_compile_s", 0.0) + last["gradient_compile_s"]
        return compile_s + max(last["worker_wall_s"] - compile_s, 0.0) * steps / last["steps"]

    def task(steps: int, single_segment: bool) -> dict | None:
        if time.perf_counter() - began + projected_s(steps, single_segment) > args.time_budget_s:
            return None
        run_it = steps <= args.single_segment_max_window
        try:
            row = run_worker(args, steps, single_segment=single_segment, run_it=run_it or not single_segment)
        except RuntimeError as error:
            return {"error": str(error)}
        done[(steps, single_segment)] = row
        return row

    tasks = []
    for steps in sorted(args.windows):
        tasks.append((steps, False))
        if steps <= args.single_segment_compile_max_window:
            tasks.append((steps, True))
    with concurrent.futures.ThreadPoolExecutor(max_workers=args.jobs) as pool:
        futures = {key: pool.submit(task, *key) for key in tasks}  # submitted (so started) in W order
        for steps in sorted(args.windows):
            row = futures[(steps, False)].result()
            single = futures[(steps, True)].result() if (steps, True) in futures else None
            if row is None:
                skipped.append(steps)
                print(f"W = {steps}: skipped, its extrapolated cost would not fit the time budget", flush=True)
                continue
            if "error" in row:
                print(f"W = {steps}: {row['error']}", flush=True)
                continue
            if single is not None:
                row["single_segment_result"] = single
            rows.append(row)
            print(format_row(row), flush=True)
            for line in format_fd(row):
                print(line, flush=True)
            if args.json is not None:
                args.json.write_text(json.dumps({"cell": cell, "rows": rows, "skipped": skipped}) + "\n")

    print()
    print(HEADER)
    for row in rows:
        print(format_row(row))
    print("memory growth d log M / d log W (checkpointed gradient, XLA):",
          ", ".join(f"{e:.2f}" for e in growth_exponents(rows, "gradient_MiB")))
    print("memory growth d log M / d log W (checkpointed gradient, peak RSS):",
          ", ".join(f"{e:.2f}" for e in growth_exponents(rows, "peak_rss_MiB")))
    for line in drift_table(rows):
        print(line)
    if skipped:
        print(f"skipped (time budget): W = {', '.join(map(str, skipped))}")
    result = {"cell": cell, "rows": rows, "skipped": skipped, "load_average_end": load_average()}
    if args.json is not None:
        args.json.write_text(json.dumps(result) + "\n")
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
