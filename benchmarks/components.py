"""A profile of one step on the settled Luding bed, and the XLA CPU threading (issue 6).

Part 1, components (in this process, for each N): each part jitted on its own
and timed (block_until_ready, median of `--calls` calls after a compiling
call) at the state after one chunk of `--chunk` steps:

- ``list build (fresh)``: `jdem.simulate.contact_list.build` without a previous list;
- ``list build (re-key)``: the same with the previous list (its history
  re-keyed), what a rebuild inside a step does; and its two halves,
  ``find_candidates`` (the native search where the kernels are on) and ``rekey``; and
  ``find_candidates (JAX)``, `reference_candidates`, the JAX search, in the same process;
- ``pair forces``: `jdem.simulate.engine.pair_forces`;
- ``wall forces``: `jdem.simulate.engine.wall_forces` (the bed's one bottom wall);
- ``step``: `jdem.simulate.engine.make_step(system)` (the list's `cond` not taken);
- ``step + rebuild``: the same step from a state whose list is due for a rebuild;
- ``pair forces`` and ``step`` ``(vmap x6, per member)``: the same for a
  vmapped batch of the six paper laws at the same state (`benchmarks.batch`,
  shared rebuild predicate), over the batch size (first N only);
- ``chunk / steps``: a chunk of `--chunk` steps (`compiled_chunk`) over its
  number of steps, the reference: every time is reported as a fraction of it.

The rebuild rate is `ChunkDiagnostics.rebuilds` over the chunk's steps, and
``build per step`` = rebuild rate × the re-keying build's time.

Part 2, threading (each run a worker process, `--worker`): the default XLA
CPU flags against ``XLA_FLAGS=--xla_cpu_multi_thread_eigen=false
intra_op_parallelism_threads=1``, (a) one single run in each, one process at a
time, alternating; (b) the same batch of six laws (`benchmarks.batch`,
shared rebuild) as one process against two processes side by side each
running half the batch (started together once both have compiled). Each
worker reports its wall time and the CPU time its process used (CPU/wall = the
cores it kept busy). XLA accepts that XLA_FLAGS string without complaint, but
only its first token is an XLA flag (it concerns Eigen's thread pool, which
these programs hardly use); ``intra_op_parallelism_threads=1`` is a TensorFlow
session option, not an XLA flag, and is ignored: the process has as many
threads either way. The CPU/wall ratio shows how many cores a run really used.

    python -m benchmarks.components --counts 2000 8000 --chunk 1000
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import time

import jdem  # noqa: F401  (enables float64)
import jax

from jdem.contact.law import luding_law
from jdem.simulate.batch import MEMBER_AXIS, initialize_batch, run_batch_chunk, stack
from jdem.simulate.contact_list import build, find_candidates, reference_candidates, rekey
from jdem.simulate.engine import make_step, pair_forces, run_chunk, wall_forces
from jdem.pytree import replace

from benchmarks.prepared import PAPER_RATIOS, load_average, settled

ONE_THREAD_FLAGS = "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"


def median_time(function, *args, calls: int) -> float:
    jax.block_until_ready(function(*args))  # compile
    seconds = []
    for _ in range(calls):
        start = time.perf_counter()
        jax.block_until_ready(function(*args))
        seconds.append(time.perf_counter() - start)
    return statistics.median(seconds)


def profile(count: int, chunk: int, calls: int, chunk_repetitions: int, batch_members: int = 0) -> dict:
    bed = settled("luding", count)
    law = luding_law(adhesive_over_elastic=0.2)
    particles = bed.particles()
    system, state = bed.system, bed.state(law)
    system, state, _, _ = run_chunk(system, state, law, particles, chunk)  # compile, and a state in motion
    chunk_seconds, rebuilds = [], []
    for _ in range(chunk_repetitions):
        before = int(state.contacts.rebuilds)
        start = time.perf_counter()
        system, state, _, diagnostics = run_chunk(system, state, law, particles, chunk)
        jax.block_until_ready(state)
        chunk_seconds.append(time.perf_counter() - start)
        rebuilds.append(int(diagnostics.rebuilds) - before)
    chunk_step_s = statistics.median(chunk_seconds) / chunk
    load_after_chunks = load_average()

    space, spec, dt = system.space, system.contact_list, system.time_step_s
    motion, contacts = state.motion, state.contacts
    x, radius, fixed = motion.position_m, particles.radius_m, particles.fixed
    jit_build = jax.jit(build, static_argnums=(0, 1))
    jit_candidates = jax.jit(find_candidates, static_argnums=(0, 1))
    jit_rekey = jax.jit(rekey)
    new_keys = jit_candidates(space, spec, x, radius, fixed)[1]
    step = jax.jit(make_step(system))
    due = replace(state, contacts=replace(contacts, reference_position_m=contacts.reference_position_m + 1.0))
    times = {
        "list build (fresh)": median_time(jit_build, space, spec, x, radius, fixed, calls=calls),
        "list build (re-key)": median_time(jit_build, space, spec, x, radius, fixed, contacts, calls=calls),
        "  find_candidates": median_time(jit_candidates, space, spec, x, radius, fixed, calls=calls),
        "  find_candidates (JAX)": median_time(
            jax.jit(reference_candidates, static_argnums=(0, 1)), space, spec, x, radius, fixed, calls=calls
        ),
        "  rekey": median_time(jit_rekey, contacts.history, contacts.keys, new_keys, calls=calls),
        "pair forces": median_time(jax.jit(pair_forces, static_argnums=(0, 5)), space, law, particles, motion, contacts, dt, calls=calls),
        "wall forces": median_time(
            jax.jit(wall_forces, static_argnums=(0, 5)), system.walls, law, particles, motion, state.wall_history, dt, calls=calls
        ),
        "step": median_time(step, state, law, particles, calls=calls),
        "step + rebuild": median_time(step, due, law, particles, calls=calls),
    }
    if batch_members > 0:  # the same parts for a vmapped batch of laws (shared rebuild predicate), per member
        laws = stack([luding_law(adhesive_over_elastic=r) for r in PAPER_RATIOS[:batch_members]])
        states = stack([state] * batch_members)
        batched_pairs = jax.jit(jax.vmap(lambda law, contacts: pair_forces(space, law, particles, motion, contacts, dt)))
        batched_step = jax.jit(jax.vmap(make_step(system, MEMBER_AXIS), in_axes=(0, 0, None), axis_name=MEMBER_AXIS))
        batched_step = batched_step.lower(states, laws, particles).compile()
        label = f" (vmap x{batch_members}, per member)"
        times["pair forces" + label] = median_time(batched_pairs, laws, states.contacts, calls=calls) / batch_members
        times["step" + label] = median_time(batched_step, states, laws, particles, calls=calls) / batch_members
    rebuilds_per_step = statistics.median(rebuilds) / chunk
    times["build per step (rate x re-key)"] = rebuilds_per_step * times["list build (re-key)"]
    times["chunk / steps"] = chunk_step_s
    return {
        "count": count,
        "chunk": chunk,
        "contacts": int(diagnostics.contact_count),
        "pair_capacity": spec.pair_capacity,
        "cell_capacity": spec.cell_capacity,
        "rebuilds_per_chunk": rebuilds,
        "rebuilds_per_step": rebuilds_per_step,
        "seconds": times,
        "fraction_of_chunk_step": {name: t / chunk_step_s for name, t in times.items()},
        "chunk_particle_steps_per_s": count / chunk_step_s,
        "load_after_chunks": load_after_chunks,
        "load_after_parts": load_average(),
    }


# --------------------------------------------------------------------------- threading (worker processes)


def worker(count: int, members: int, steps: int, repetitions: int, wait: bool) -> dict:
    """One timed job: a single run (members = 0) or a shared-rebuild batch of the first `members` paper laws."""
    bed = settled("luding", count)
    particles = bed.particles()
    if members == 0:
        law = luding_law(adhesive_over_elastic=0.2)
        system, state = bed.system, bed.state(law)

        def advance(system, state):
            system, state, _, _ = run_chunk(system, state, law, particles, steps)
            return system, state
        work = count * steps
    else:
        laws = [luding_law(adhesive_over_elastic=r) for r in PAPER_RATIOS[:members]]
        batch_laws = stack(laws)
        start = initialize_batch(bed.system, laws, particles, bed.position_m)
        system, state = start.system, start.state

        def advance(system, state):
            result = run_batch_chunk(system, state, batch_laws, particles, steps)
            return result.system, result.state
        work = members * count * steps
    system, state = advance(system, state)  # compile and warm up
    jax.block_until_ready(state)
    if wait:  # start the timed part together with the other worker
        print("ready", flush=True)
        sys.stdin.readline()
    usage = resource.getrusage(resource.RUSAGE_SELF)
    cpu_before = usage.ru_utime + usage.ru_stime
    start = time.perf_counter()
    seconds = []
    for _ in range(repetitions):
        chunk_start = time.perf_counter()
        system, state = advance(system, state)
        jax.block_until_ready(state)
        seconds.append(time.perf_counter() - chunk_start)
    wall = time.perf_counter() - start
    usage = resource.getrusage(resource.RUSAGE_SELF)
    cpu = usage.ru_utime + usage.ru_stime - cpu_before
    return {
        "members": members,
        "work_particle_steps": work * repetitions,
        "wall_s": wall,
        "cpu_s": cpu,
        "cores_busy": cpu / wall,
        "particle_steps_per_s": work / statistics.median(seconds),
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
        "load_average": load_average(),
    }


def _command(count: int, members: int, steps: int, repetitions: int, wait: bool) -> list[str]:
    command = [sys.executable, "-m", "benchmarks.components", "--worker", "--counts", str(count),
               "--members", str(members), "--chunk", str(steps), "--chunk-repetitions", str(repetitions)]
    return command + (["--wait"] if wait else [])


def _environment(one_thread: bool) -> dict:
    environment = dict(os.environ)
    environment.pop("XLA_FLAGS", None)
    if one_thread:
        environment["XLA_FLAGS"] = ONE_THREAD_FLAGS
    return environment


def run_worker(count: int, members: int, steps: int, repetitions: int, one_thread: bool) -> dict:
    completed = subprocess.run(
        _command(count, members, steps, repetitions, False), env=_environment(one_thread), capture_output=True, text=True
    )
    if completed.returncode != 0:
        raise RuntimeError(completed.stderr)
    return json.loads(completed.stdout.strip().splitlines()[-1])


def run_side_by_side(count: int, members: list[int], steps: int, repetitions: int, one_thread: bool) -> dict:
    processes = [
        subprocess.Popen(
            _command(count, m, steps, repetitions, True), env=_environment(one_thread),
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        )
        for m in members
    ]
    for process in processes:
        line = process.stdout.readline()
        if line.strip() != "ready":
            raise RuntimeError(f"worker did not get ready: {line!r} {process.stderr.read()}")
    for process in processes:
        process.stdin.write("go\n")
        process.stdin.flush()
    results = []
    for process in processes:
        out, err = process.communicate()
        if process.returncode != 0:
            raise RuntimeError(err)
        results.append(json.loads(out.strip().splitlines()[-1]))
    work = sum(r["work_particle_steps"] for r in results)
    return {
        "workers": results,
        "aggregate_particle_steps_per_s": work / max(r["wall_s"] for r in results),
        "cores_busy": sum(r["cpu_s"] for r in results) / max(r["wall_s"] for r in results),
        "load_average": load_average(),
    }


def threading_study(count: int, steps: int, repetitions: int, rounds: int) -> dict:
    single = {"default": [], "one_thread": []}
    for _ in range(rounds):  # alternate, so that a change of the machine's load hits both
        single["default"].append(run_worker(count, 0, steps, repetitions, False))
        single["one_thread"].append(run_worker(count, 0, steps, repetitions, True))
    size = len(PAPER_RATIOS)
    batch = {"one_default": [], "two_one_thread": [], "one_one_thread": [], "two_default": []}
    for _ in range(rounds):
        one = run_worker(count, size, steps, repetitions, False)
        batch["one_default"].append({"aggregate_particle_steps_per_s": one["particle_steps_per_s"], "cores_busy": one["cores_busy"],
                                     "load_average": one["load_average"], "workers": [one]})
        batch["two_one_thread"].append(run_side_by_side(count, [size // 2, size - size // 2], steps, repetitions, True))
        one = run_worker(count, size, steps, repetitions, True)
        batch["one_one_thread"].append({"aggregate_particle_steps_per_s": one["particle_steps_per_s"], "cores_busy": one["cores_busy"],
                                        "load_average": one["load_average"], "workers": [one]})
        batch["two_default"].append(run_side_by_side(count, [size // 2, size - size // 2], steps, repetitions, False))
    rate = lambda runs: statistics.median(r["particle_steps_per_s"] for r in runs)  # noqa: E731
    aggregate = lambda runs: statistics.median(r["aggregate_particle_steps_per_s"] for r in runs)  # noqa: E731
    return {
        "count": count,
        "steps": steps,
        "repetitions": repetitions,
        "single": single,
        "single_one_thread_over_default": rate(single["one_thread"]) / rate(single["default"]),
        "single_per_round_ratio": [o["particle_steps_per_s"] / d["particle_steps_per_s"] for d, o in zip(single["default"], single["one_thread"])],
        "batch": batch,
        "batch_aggregate": {name: aggregate(runs) for name, runs in batch.items()},
        "batch_two_one_thread_over_one_default": aggregate(batch["two_one_thread"]) / aggregate(batch["one_default"]),
    }


# --------------------------------------------------------------------------- output


def format_profile(result: dict) -> str:
    lines = [
        f"N = {result['count']}: chunk of {result['chunk']} steps {result['seconds']['chunk / steps'] * 1e3:.2f} ms/step "
        f"({result['chunk_particle_steps_per_s']:.3g} p-steps/s), rebuilds per chunk {result['rebuilds_per_chunk']}, "
        f"{result['contacts']} contacts, capacity {result['pair_capacity']} pairs / {result['cell_capacity']} per cell; "
        f"load {result['load_after_chunks']} / {result['load_after_parts']}",
        f"{'part':<32}{'ms':>9}{'of a chunk step':>17}",
    ]
    lines.append("-" * len(lines[-1]))
    for name, seconds in result["seconds"].items():
        lines.append(f"{name:<32}{seconds * 1e3:>9.3f}{result['fraction_of_chunk_step'][name]:>17.3f}")
    return "\n".join(lines)


def format_threading(result: dict) -> str:
    lines = [f"threading, N = {result['count']}, chunks of {result['steps']} steps x {result['repetitions']}"]
    for name in ("default", "one_thread"):
        for r in result["single"][name]:
            lines.append(f"  single, {name:<11} {r['particle_steps_per_s']:>10.3g} p-steps/s, cores busy {r['cores_busy']:.2f}, load {r['load_average']}")
    lines.append(
        f"  single: 1-thread / default = {result['single_one_thread_over_default']:.3f} "
        f"(per round {', '.join(f'{x:.3f}' for x in result['single_per_round_ratio'])})"
    )
    labels = {
        "one_default": "batch of 6, one default process",
        "two_one_thread": "2 x batch of 3, 1-thread each",
        "one_one_thread": "batch of 6, one 1-thread process",
        "two_default": "2 x batch of 3, default each",
    }
    for name, runs in result["batch"].items():
        for r in runs:
            lines.append(f"  {labels[name]:<34}{r['aggregate_particle_steps_per_s']:>10.3g} p-steps/s, cores busy {r['cores_busy']:.2f}, load {r['load_average']}")
    lines.append(f"  two 1-thread halves / one default process = {result['batch_two_one_thread_over_one_default']:.3f}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--counts", nargs="+", type=int, default=[2000, 8000])
    parser.add_argument("--chunk", type=int, default=1000)
    parser.add_argument("--chunk-repetitions", type=int, default=3)
    parser.add_argument("--calls", type=int, default=7)
    parser.add_argument("--batch-members", type=int, default=6, help="also time the vmapped parts for the first count (0: skip)")
    parser.add_argument("--threading-steps", type=int, default=500, help="steps per chunk in the threading runs (0: skip them)")
    parser.add_argument("--threading-repetitions", type=int, default=2)
    parser.add_argument("--threading-rounds", type=int, default=2)
    parser.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--members", type=int, default=0, help=argparse.SUPPRESS)
    parser.add_argument("--wait", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.worker:
        print(json.dumps(worker(args.counts[0], args.members, args.chunk, args.chunk_repetitions, args.wait)))
        return 0
    result = {"backend": jax.default_backend(), "profiles": [], "threading": None}
    for count in args.counts:
        members = args.batch_members if count == args.counts[0] else 0
        result["profiles"].append(profile(count, args.chunk, args.calls, args.chunk_repetitions, members))
        print(format_profile(result["profiles"][-1]), flush=True)
    if args.threading_steps > 0:
        result["threading"] = threading_study(args.counts[0], args.threading_steps, args.threading_repetitions, args.threading_rounds)
        print(format_threading(result["threading"]))
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
