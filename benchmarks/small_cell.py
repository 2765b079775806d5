"""The fixed cost of a step on a small cell: the demo's ring cell, native contact kernels against the JAX law (issue 13).

The demo's cell (`jdem/presets/demo.toml`: 250 free particles and the walls' glued grains, after
its cached filling, as `benchmarks.hlo_ops` takes it) is small enough that a step's time is what
XLA:CPU and the kernels cost per call, not per particle. This times chunks of `--steps` steps
(median of `--repetitions`, after a warm-up chunk) for each `--implementations` in turn, in this
one process, and prints ms per step and particle-steps per second (all particles, the glued
ones included, as the engine moves them).

    python -m benchmarks.small_cell                       # native and jax, 2,000-step chunks, 5 repetitions
    python -m benchmarks.small_cell --implementations native --steps 5000
    git worktree add BEFORE_DIR f5fc08d                   # the engine when issue 13 was filed, in a new folder
    python -m benchmarks.small_cell --baseline-tree BEFORE_DIR
    python -m benchmarks.small_cell --config experiments/ring_narrow.toml --implementations native \
        --baseline-tree BEFORE_DIR --steps 400 --repetitions 6 --rounds 3

`--baseline-tree PATH` also times, in a subprocess with that source tree's `jdem` first on the path
(a checkout of an earlier commit; the subprocess checks that its `jdem` is that tree's), the same
config with that tree's default engine, between this tree's implementations: the before and after of
a change in one command. Only APIs that every version has are used there (`parse_config`,
`build_scenario`, `initialize`, `run_chunk`). `--config` times another `jdem run` config's cell
instead of the demo's (a ring cell after its cached filling: the step of a large cell, not its fixed
cost); `--rounds R` repeats the whole sequence R times, alternating the trees, so that a machine
whose speed drifts shows in every arm. Each line gives the median and the fastest chunk.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import statistics
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import jdem  # its location is reported; importing it enables float64
import jax

from jdem.scenarios import build_scenario, parse_config
from jdem.simulate.engine import initialize, run_chunk

# This file also runs as a script under an older source tree (--baseline-tree), whose `benchmarks`
# and `jdem` may lack what this version has: only the APIs above are imported at the top.
DEMO_CONFIG = Path(__file__).resolve().parents[1] / "jdem" / "presets" / "demo.toml"
IMPLEMENTATIONS = ("native", "jax")


def time_implementation(implementation: str | None, steps: int, repetitions: int, config: Path = DEMO_CONFIG) -> dict:
    """ms per step of the cell of `config` (the demo's by default) with `implementation` (the median chunk, and
    the fastest), and its rate; None: the engine's default (an older tree's engine, which may have no choice)."""
    demo = build_scenario(parse_config(tomllib.loads(config.read_text())))
    system = demo.system
    if implementation is not None:
        system = dataclasses.replace(system, contact_implementation=implementation)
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
        "implementation": implementation or "default",
        "jdem": str(Path(jdem.__file__).resolve().parents[1]),
        "config": str(config),
        "particles": demo.particles.count,
        "pair_slots": int(state.contacts.pairs.shape[0]),
        "steps": steps,
        "seconds": seconds,
        "ms_per_step": 1e3 * step_s,
        "fastest_ms_per_step": 1e3 * min(seconds) / steps,
        "particle_steps_per_s": demo.particles.count / step_s,
    }


def time_tree(tree: Path, steps: int, repetitions: int, config: Path) -> dict:
    """`time_implementation(None, ...)` in a subprocess whose `jdem` is the one of source tree `tree` (checked:
    an editable install's import hook would otherwise give the installed tree's)."""
    from benchmarks.prepared import tree_environment  # not at the top: this file also runs under older trees

    command = [sys.executable, str(Path(__file__).resolve()), "--worker", "--steps", str(steps),
               "--repetitions", str(repetitions), "--config", str(config)]
    done = subprocess.run(command, cwd=tree, env=tree_environment(tree), capture_output=True, text=True)
    if done.returncode != 0:
        raise RuntimeError(f"the baseline tree {tree} failed:\n{done.stderr[-3000:]}")
    result = json.loads(done.stdout.strip().splitlines()[-1])
    if Path(result["jdem"]) != tree:
        raise RuntimeError(f"the baseline tree's subprocess imported jdem from {result['jdem']}, not from {tree}")
    return {**result, "implementation": str(tree)}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.small_cell", description=__doc__.splitlines()[0])
    parser.add_argument("--implementations", nargs="+", default=list(IMPLEMENTATIONS), choices=IMPLEMENTATIONS)
    parser.add_argument("--baseline-tree", type=Path, help="also time the demo with the jdem of this source tree")
    parser.add_argument("--steps", type=int, default=2_000)
    parser.add_argument("--repetitions", type=int, default=5)
    parser.add_argument("--rounds", type=int, default=1, help="repeat the sequence of trees and implementations")
    parser.add_argument("--config", type=Path, default=DEMO_CONFIG, help="a jdem run config (default: the demo's)")
    parser.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.steps < 1 or args.repetitions < 1 or args.rounds < 1:
        parser.error(f"--steps {args.steps}, --repetitions {args.repetitions} and --rounds {args.rounds} must be >= 1")
    if not args.config.is_file():
        parser.error(f"--config {args.config}: no such file")
    config = args.config.resolve()
    if args.worker:
        print(json.dumps(time_implementation(None, args.steps, args.repetitions, config)))
        return 0
    if args.baseline_tree is not None and not (args.baseline_tree / "jdem" / "__init__.py").is_file():
        parser.error(f"--baseline-tree {args.baseline_tree}: not a jdem source tree (no jdem/__init__.py)")
    results = []
    for _ in range(args.rounds):
        results += [time_implementation(implementation, args.steps, args.repetitions, config) for implementation in args.implementations[:1]]
        if args.baseline_tree is not None:
            results.append(time_tree(args.baseline_tree.resolve(), args.steps, args.repetitions, config))
        results += [time_implementation(implementation, args.steps, args.repetitions, config) for implementation in args.implementations[1:]]
    for result in results:
        print(
            f"{config.stem} cell ({result['particles']} particles, {result['pair_slots']} slots), {result['implementation']:>6}: "
            f"{result['ms_per_step']:.3f} ms/step (fastest chunk {result['fastest_ms_per_step']:.3f}), "
            f"{result['particle_steps_per_s']:.3g} p-steps/s"
        )
    print(f"load average {' '.join(f'{value:.2f}' for value in os.getloadavg())}")
    print(json.dumps(results))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
