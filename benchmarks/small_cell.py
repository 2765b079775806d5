"""The fixed cost of a step on a small cell: the demo's ring cell, native contact kernels against the JAX law (issue 13).

The demo's cell (`jdem/presets/demo.toml`: 250 free particles and the walls' glued grains, after
its cached filling, as `benchmarks.hlo_ops` takes it) is small enough that a step's time is what
XLA:CPU and the kernels cost per call, not per particle. This times chunks of `--steps` steps
(median of `--repetitions`, after a warm-up chunk) for each `--implementations` in turn, in this
one process, and prints ms per step and particle-steps per second (all particles, the glued
ones included, as the engine moves them).

    python -m benchmarks.small_cell                       # native and jax, 2,000-step chunks, 5 repetitions
    python -m benchmarks.small_cell --implementations native --steps 5000
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import statistics
import time
import tomllib

import jdem  # noqa: F401  (enables float64)
import jax

from jdem.scenarios import build_scenario, parse_config
from jdem.simulate.engine import initialize, run_chunk
from jdem.simulate.pair_pass import CONTACT_IMPLEMENTATIONS

from benchmarks.hlo_ops import DEMO_CONFIG


def time_implementation(implementation: str, steps: int, repetitions: int) -> dict:
    """ms per step of the demo cell with `implementation` (the median chunk), and its rate."""
    demo = build_scenario(parse_config(tomllib.loads(DEMO_CONFIG.read_text())))
    system = dataclasses.replace(demo.system, contact_implementation=implementation)
    state = initialize(system, demo.law, demo.particles, demo.initial_position_m, dtype=demo.dtype)
    system, state, _, _ = run_chunk(system, state, demo.law, demo.particles, steps)  # compile, warm up
    jax.block_until_ready(state)
    seconds = []
    for _ in range(repetitions):
        start = time.perf_counter()
        system, state, _, _ = run_chunk(system, state, demo.law, demo.particles, steps)
        jax.block_until_ready(state)
        seconds.append(time.perf_counter() - start)
    step_s = statistics.median(seconds) / steps
    return {
        "implementation": implementation,
        "particles": demo.particles.count,
        "pair_slots": int(state.contacts.pairs.shape[0]),
        "steps": steps,
        "seconds": seconds,
        "ms_per_step": 1e3 * step_s,
        "particle_steps_per_s": demo.particles.count / step_s,
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.small_cell", description=__doc__.splitlines()[0])
    parser.add_argument("--implementations", nargs="+", default=list(CONTACT_IMPLEMENTATIONS), choices=CONTACT_IMPLEMENTATIONS)
    parser.add_argument("--steps", type=int, default=2_000)
    parser.add_argument("--repetitions", type=int, default=5)
    args = parser.parse_args(argv)
    if args.steps < 1 or args.repetitions < 1:
        parser.error(f"--steps {args.steps} and --repetitions {args.repetitions} must be >= 1")
    results = [time_implementation(implementation, args.steps, args.repetitions) for implementation in args.implementations]
    for result in results:
        print(
            f"demo cell ({result['particles']} particles, {result['pair_slots']} slots), {result['implementation']:>6}: "
            f"{result['ms_per_step']:.3f} ms/step, {result['particle_steps_per_s']:.3g} p-steps/s"
        )
    print(f"load average {' '.join(f'{value:.2f}' for value in os.getloadavg())}")
    print(json.dumps(results))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
