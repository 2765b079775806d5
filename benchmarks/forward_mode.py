"""The calibration's windows: a forward window against one with the forward-mode Jacobian of its residuals.

From a pre-sheared ring-cell checkpoint (`--checkpoint`), for a window of `--steps` steps set up
as `jdem calibrate` does (`jdem.forward.ring_window_spec`, the target `--target` with relative
weights), the two compiled functions of `calibration.optimizer.compile_windows` are timed: the
forward window and the measured window (per-bin residuals and their Jacobian in
(log kc/k2, logit μ) by `jax.jacfwd`, two tangents). Reported: compile time of both, the median
of `--repetitions` calls each (after one warm-up call), their ratio, XLA's buffer sizes
(`memory_analysis`), the peak RSS and the load average (the machine's other jobs slow both).

    python -m benchmarks.forward_mode --checkpoint preshear.checkpoint.h5 --target locus.csv --steps 1000
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import jdem  # noqa: F401  (enables float64)
import jax
import jax.numpy as jnp

from jdem.forward import ring_window_spec
from jdem.runs.restart import load_restart

from benchmarks.prepared import load_average, memory_MiB, peak_rss_MiB
from calibration.objective import with_relative_uncertainty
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
    args = parser.parse_args(argv)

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

    def timed(function) -> float:
        jax.block_until_ready(function(restart.state, z, restart.particles))  # warm-up
        times = []
        for _ in range(args.repetitions):
            begun = time.perf_counter()
            jax.block_until_ready(function(restart.state, z, restart.particles))
            times.append(time.perf_counter() - begun)
        return statistics.median(times)

    forward_s, measured_s = timed(windows.forward), timed(windows.measured)
    row = {
        "particles": int(restart.particles.radius_m.shape[0]), "steps": args.steps, "compile_s": compile_s,
        "forward_s": forward_s, "jacobian_s": measured_s, "jacobian_over_forward": measured_s / forward_s,
        "forward_MiB": memory_MiB(windows.forward), "jacobian_MiB": memory_MiB(windows.measured_with_target),
        "peak_rss_MiB": peak_rss_MiB(), "load_average_start": load_start, "load_average_end": load_average(),
    }
    print(
        f"N = {row['particles']}, W = {args.steps}: forward {forward_s:.2f} s, forward + Jacobian (2 tangents) "
        f"{measured_s:.2f} s, ratio {row['jacobian_over_forward']:.2f}; XLA buffers {row['forward_MiB']:.1f} / "
        f"{row['jacobian_MiB']:.1f} MiB; both compiled in {compile_s:.0f} s; load {load_start} -> {row['load_average_end']}"
    )
    print(json.dumps(row))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
