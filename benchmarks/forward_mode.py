"""The calibration's windows: a forward window against one with the forward-mode Jacobian of its residuals.

From a pre-sheared ring-cell checkpoint (`--checkpoint`), for a window of `--steps` steps set up
as `jdem calibrate` does (`jdem.forward.ring_window_spec`, the target `--target` with relative
weights), the two compiled functions of `calibration.optimizer.compile_windows` are timed: the
forward window and the measured window (per-bin residuals and their Jacobian in
(log kc/k2, logit μ) by `jax.jacfwd`, two tangents). Reported: compile time of both, the median
of `--repetitions` calls each (after one warm-up call), their ratio, XLA's buffer sizes
(`memory_analysis`), the peak RSS and the load average (the machine's other jobs slow both). The
Jacobian (forward mode: the native kernels' tangent passes where they apply, `jdem.simulate.pair_pass`)
is checked against central differences of the same residuals through the same window, z ± h for each
parameter (`--finite-difference-step` h, default 1e-6; 0 skips it): per parameter the relative error
‖J_AD − J_FD‖ / ‖J_FD‖ over the bins.

    python -m benchmarks.forward_mode --checkpoint preshear.checkpoint.h5 --target locus.csv --steps 1000
    python -m benchmarks.forward_mode --checkpoint ... --target ... --baseline-tree BEFORE_DIR --rounds 3

`--float32-forward` also times the forward window in float32 (`CalibrationSettings.forward_precision`: the state
cast to float32 and back, as `jdem calibrate --forward-precision float32` runs its relaxation windows), alternating
with the float64 one call by call, and gives float64's time over float32's.

`--baseline-tree PATH` also times the same windows with the jdem of that source tree (a checkout of an
earlier commit), this file run in a subprocess with that tree on the path, `--rounds` times alternating
with this tree's (default 1): the before and after of a change in one command. Only APIs that the
earlier trees have are imported at the top.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import statistics
import subprocess
import sys
import time
from pathlib import Path

import jdem  # enables float64; its location is reported
import jax
import jax.numpy as jnp
import numpy as np

from jdem.analysis.locus import locus_bins
from jdem.forward import ring_window_spec
from jdem.runs.restart import load_restart

from benchmarks.prepared import load_average, memory_MiB, peak_rss_MiB
from calibration.objective import residuals, with_relative_uncertainty
from calibration.loop import to_z
from calibration.optimizer import Problem, compile_windows
from calibration.settings import CalibrationSettings
from calibration.targets import binned, read_target


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", required=True, help="a pre-sheared ring-cell run checkpoint")
    parser.add_argument("--target", required=True, help="a target CSV (as jdem calibrate reads it)")
    parser.add_argument("--steps", type=int, default=1000, help="window length W (default 1000)")
    parser.add_argument("--steps-per-frame", type=int, default=50)
    parser.add_argument("--repetitions", type=int, default=3)
    parser.add_argument("--finite-difference-step", type=float, default=1e-7, help="h in z (default 1e-7; 0: no check)")
    parser.add_argument("--float32-forward", action="store_true", help="also time the forward window in float32")
    parser.add_argument("--baseline-tree", type=Path, help="also time the windows with the jdem of this source tree")
    parser.add_argument("--rounds", type=int, default=1, help="with --baseline-tree: rounds of both trees (default 1)")
    args = parser.parse_args(argv)
    if args.baseline_tree is not None:
        return compare_trees(args)

    restart = load_restart(args.checkpoint)
    target = with_relative_uncertainty(binned(read_target(args.target, drop_tensile=True), 8))
    settings = CalibrationSettings(window_steps=args.steps, steps_per_frame=args.steps_per_frame)
    spec, kernel = ring_window_spec(restart.config, restart.state, restart.particles, args.steps, args.steps_per_frame)
    problem = Problem(spec, kernel, target, None, restart.law, restart.particles, settings, measured_sd=False)
    contact = restart.config.contact
    z = jnp.asarray(to_z(contact.adhesive_over_elastic, contact.friction_coefficient))
    load_start = load_average()
    started = time.perf_counter()
    windows = compile_windows(problem, restart.system, restart.state, z)
    compile_s = time.perf_counter() - started

    def timed(*functions) -> list[float]:
        """The median time of each of `functions`, called in turn `--repetitions` times after a warm-up call each."""
        for function in functions:
            jax.block_until_ready(function(restart.state, z, restart.particles))
        times = [[] for _ in functions]
        for _ in range(args.repetitions):
            for function, taken in zip(functions, times):
                begun = time.perf_counter()
                jax.block_until_ready(function(restart.state, z, restart.particles))
                taken.append(time.perf_counter() - begun)
        return [statistics.median(taken) for taken in times]

    if args.float32_forward:
        single = dataclasses.replace(problem, settings=dataclasses.replace(settings, forward_precision="float32"))
        forward_s, forward_float32_s = timed(windows.forward, compile_windows(single, restart.system, restart.state, z).forward)
    else:
        (forward_s,), forward_float32_s = timed(windows.forward), None
    (measured_s,) = timed(windows.measured)
    differences = finite_difference_errors(windows, problem, restart, z, args.finite_difference_step)
    row = {
        "particles": int(restart.particles.radius_m.shape[0]), "steps": args.steps, "compile_s": compile_s,
        "forward_s": forward_s, "jacobian_s": measured_s, "jacobian_over_forward": measured_s / forward_s,
        "forward_MiB": memory_MiB(windows.forward), "jacobian_MiB": memory_MiB(windows.measured_with_target),
        "peak_rss_MiB": peak_rss_MiB(), "load_average_start": load_start, "load_average_end": load_average(),
        "jdem_tree": str(Path(jdem.__file__).resolve().parents[1]),
        "finite_difference_step": args.finite_difference_step, "relative_error_against_finite_differences": differences,
        "forward_float32_s": forward_float32_s,
    }
    print(
        f"N = {row['particles']}, W = {args.steps}: forward {forward_s:.2f} s, forward + Jacobian (2 tangents) "
        f"{measured_s:.2f} s, ratio {row['jacobian_over_forward']:.2f}; XLA buffers {row['forward_MiB']:.1f} / "
        f"{row['jacobian_MiB']:.1f} MiB; both compiled in {compile_s:.0f} s; load {load_start} -> {row['load_average_end']}"
    )
    if forward_float32_s is not None:
        print(f"forward in float32 {forward_float32_s:.3f} s against {forward_s:.3f} s in float64: {forward_s / forward_float32_s:.2f}x faster")
    if differences:
        print(f"Jacobian against central differences (h = {args.finite_difference_step:g} in z): relative errors "
              + ", ".join(f"{error:.2g}" for error in differences))
    print(json.dumps(row))
    return 0


def compare_trees(args: argparse.Namespace) -> int:
    """This tree's windows and the baseline tree's, each in a subprocess with the same options (the files' paths
    made absolute: the subprocess runs in its tree), `--rounds` times alternating."""
    from benchmarks.prepared import tree_environment  # not at the top: this file also runs under older trees

    own = ["--checkpoint", str(Path(args.checkpoint).resolve()), "--target", str(Path(args.target).resolve()),
           "--steps", str(args.steps), "--steps-per-frame", str(args.steps_per_frame),
           "--repetitions", str(args.repetitions), "--finite-difference-step", str(args.finite_difference_step)]
    trees = {"this": Path(__file__).resolve().parents[1], "baseline": args.baseline_tree.resolve()}
    rows = []
    for round_index in range(args.rounds):
        for name, tree in trees.items():
            done = subprocess.run([sys.executable, str(Path(__file__).resolve()), *own], cwd=tree,
                                  env=tree_environment(tree), capture_output=True, text=True)
            if done.returncode != 0:
                raise RuntimeError(f"the {name} tree {tree} failed:\n{done.stderr[-3000:]}")
            row = json.loads(done.stdout.strip().splitlines()[-1])
            if Path(row["jdem_tree"]) != tree:
                raise RuntimeError(f"the {name} tree's subprocess imported jdem from {row['jdem_tree']}, not from {tree}")
            rows.append({"tree": name, "round": round_index + 1, **row})
            print(f"round {round_index + 1}, {name} tree ({tree}): {done.stdout.strip().splitlines()[0]}", flush=True)
    fastest = {name: min(row["jacobian_s"] for row in rows if row["tree"] == name) for name in trees}
    print(f"the measured window, fastest: this tree {fastest['this']:.2f} s, baseline {fastest['baseline']:.2f} s "
          f"({fastest['baseline'] / fastest['this']:.2f}x faster)")
    print(json.dumps({"rounds": rows, "fastest_jacobian_s": fastest}))
    return 0


def finite_difference_errors(windows, problem: Problem, restart, z: jax.Array, step: float) -> list[float]:
    """Per free parameter, ‖J_AD − J_FD‖ / ‖J_FD‖ of the per-bin residuals, J_FD from z ± `step` (none if 0)."""
    if step <= 0.0:
        return []

    def residual_vector(at: jax.Array) -> np.ndarray:
        result = windows.forward(restart.state, at, restart.particles)
        return np.asarray(residuals(locus_bins(result.fields, 0.0), windows.target, problem.scale_Pa))

    automatic = np.asarray(windows.measured(restart.state, z, restart.particles).jacobian)
    errors = []
    for column, index in enumerate(problem.settings.free_index):
        central = (residual_vector(z.at[index].add(step)) - residual_vector(z.at[index].add(-step))) / (2.0 * step)
        errors.append(float(np.linalg.norm(automatic[:, column] - central) / np.linalg.norm(central)))
    return errors


if __name__ == "__main__":
    raise SystemExit(main())
