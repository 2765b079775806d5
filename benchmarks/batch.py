"""A vmapped batch of contact laws against the same runs one after another (issue 6).

The batch: the paper's six adhesion strengths kc/k2 = 0, 0.1, 0.2, 0.4, 0.6, 1
(`luding_law(adhesive_over_elastic=...)`, the other parameters the paper's) on
the settled Luding bed of `benchmarks.settled_bed` (N = 2,000 by default),
every member starting from the same settled positions (`initialize` with its
own law). The batch runner is the library's, `jdem.simulate.batch`: the engine's
chunk vmapped over a leading axis of the state and the law, the particles
shared (in_axes None).

Two batched variants:

- ``naive`` (here only, for the comparison): `jax.vmap(compiled_chunk(system,
  steps))`. The contact list's `lax.cond(needs_rebuild, build, keep)` gets a
  batched predicate, which vmap turns into a `select` of both branches: the
  list is built at every step for every member. Timed on a short chunk only
  (it is far slower).
- ``shared``: `jdem.simulate.batch.batch_chunk` / `run_batch_chunk`, the
  engine's batch-aware chunk `compiled_chunk(system, steps, batch_axis_name)`
  vmapped with that axis name: the rebuild predicate is reduced over the batch
  (`lax.psum`: rebuild every member when any member needs it), so that the
  `cond` stays a `cond`. A rebuild that a member did not need is harmless: a
  persisting pair keeps its history exactly and a touching pair is a candidate
  in either list, so only the empty slots differ.

Contact-list overflow (`jdem.simulate.batch.run_batch_chunk`): after every
batched chunk the overflow flag of every member is checked; if any overflowed,
the capacities are grown for all (to the largest need of any member), every
member's list is rebuilt from the chunk's start state (history re-keyed) and
the chunk is redone, until no member overflows. `initialize_batch` does the
same for the initial states. The check ``--overflow-check`` exercises both: a
stirred bed (random velocities) with capacities cut to what the first build
needed, batched and single, and compares the final states.

Correctness: every member's final state is compared with the single run of
the same law after the same chunks (positions through the minimum image, as a
fraction of the mean radius; velocities and the tangential springs relative to
their largest magnitude; how many members are bitwise equal).

Rates are particle-steps per second (6 · N · steps over the wall time of the
six single chunks one after another, or of the one batched chunk), medians of
`--repetitions` chunks measured alternately in one process (single runs, then
the batch) after a warm-up chunk. Memory: XLA's buffer sizes of each compiled
chunk (arguments + outputs + temporaries, `Compiled.memory_analysis()`), and
the process's peak resident set size at the end.

    python -m benchmarks.batch --count 2000 --steps 1000 --repetitions 3
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import statistics
import sys
import time

import numpy as np

import jdem  # noqa: F401  (enables float64)
import jax

import jdem.simulate.engine as engine
from jdem.contact.law import ContactLaw, luding_law
from jdem.simulate.batch import BatchChunk, batch_chunk, initialize_batch, run_batch_chunk, stack, unstack
from jdem.simulate.engine import SimulationState, System, compiled_chunk, run_chunk
from jdem.simulate.particles import Particles

from benchmarks.prepared import PAPER_RATIOS, load_average, memory_MiB, peak_rss_MiB, settled


def naive_batch_chunk(
    system: System, num_steps: int, state: SimulationState, laws: ContactLaw, particles: Particles
) -> BatchChunk:
    """The plain vmap of the single-run chunk (the rebuild `cond` becomes a `select`: a build every step),
    compiled for the batch's shapes: what `jdem.simulate.batch.batch_chunk` is measured against."""
    start = time.perf_counter()
    function = jax.jit(jax.vmap(compiled_chunk(system, num_steps), in_axes=(0, 0, None)))
    compiled = function.lower(state, laws, particles).compile()
    return BatchChunk(compiled, time.perf_counter() - start)


# --------------------------------------------------------------------------- comparison


def compare_states(batch_member, single, side_m: float, mean_radius_m: float) -> dict:
    """How close a batch member's state is to the single run's."""
    x_b, x_s = np.asarray(batch_member.motion.position_m), np.asarray(single.motion.position_m)
    dx = x_b - x_s
    dx[:, :2] -= side_m * np.round(dx[:, :2] / side_m)  # a wrap on one side only is no difference
    result = {"position_max_over_mean_radius": float(np.max(np.abs(dx)) / mean_radius_m)}
    for name, getter in (
        ("velocity", lambda s: s.motion.velocity_m_per_s),
        ("angular_velocity", lambda s: s.motion.angular_velocity_rad_per_s),
    ):
        a, b = np.asarray(getter(batch_member)), np.asarray(getter(single))
        result[f"{name}_max_relative"] = float(np.max(np.abs(a - b)) / max(np.max(np.abs(b)), 1e-300))
    # pair history: compare by pair key (the lists may differ in capacity and empty slots)
    def spring_by_key(s):
        keys = np.asarray(s.contacts.keys)
        spring = np.asarray(s.contacts.history.tangential_spring_m)
        delta_max = np.asarray(s.contacts.history.max_overlap_m)
        touched = delta_max > 0.0
        return dict(zip(keys[touched].tolist(), zip(delta_max[touched], spring[touched])))
    history_b, history_s = spring_by_key(batch_member), spring_by_key(single)
    result["history_same_pairs"] = history_b.keys() == history_s.keys()
    if result["history_same_pairs"] and history_s:
        delta_scale = max(abs(v[0]) for v in history_s.values())
        spring_scale = max(max(np.max(np.abs(v[1])) for v in history_s.values()), 1e-300)
        result["max_overlap_max_relative"] = float(max(abs(history_b[k][0] - v[0]) for k, v in history_s.items()) / delta_scale)
        result["spring_max_relative"] = float(max(np.max(np.abs(history_b[k][1] - v[1])) for k, v in history_s.items()) / spring_scale)
    leaves_b = [np.asarray(leaf) for leaf in jax.tree_util.tree_leaves(batch_member.motion)]
    leaves_s = [np.asarray(leaf) for leaf in jax.tree_util.tree_leaves(single.motion)]
    result["motion_bitwise_equal"] = all(np.array_equal(a, b) for a, b in zip(leaves_b, leaves_s))
    return result


def summarize_comparison(comparisons: list[dict]) -> dict:
    keys = [k for k in comparisons[0] if k.endswith(("_radius", "_relative"))]
    summary = {k: max(c.get(k, math.nan) for c in comparisons) for k in keys}
    summary["members_bitwise_equal"] = sum(c["motion_bitwise_equal"] for c in comparisons)
    summary["members_same_touched_pairs"] = sum(bool(c["history_same_pairs"]) for c in comparisons)
    summary["members"] = len(comparisons)
    return summary


# --------------------------------------------------------------------------- the benchmark


def timed_comparison(count: int, steps: int, repetitions: int, ratios, naive_steps: int) -> dict:
    bed = settled("luding", count)
    laws = [luding_law(adhesive_over_elastic=r) for r in ratios]
    size = len(laws)
    particles = bed.particles()
    start_batch = initialize_batch(bed.system, laws, particles, bed.position_m)
    system, batch_state = start_batch.system, start_batch.state
    batch_laws = stack(laws)
    singles = unstack(batch_state, size)
    single_systems = [system] * size
    work = size * count * steps

    start = time.perf_counter()
    single_compiled = compiled_chunk(system, steps).lower(singles[0], laws[0], particles).compile()
    single_compile_s = time.perf_counter() - start
    shared_chunk = batch_chunk(system, steps, batch_state, batch_laws, particles)
    batch_compile_s = shared_chunk.compile_s
    memory = {"single": memory_MiB(single_compiled), "shared": memory_MiB(shared_chunk.compiled)}

    growths = 0
    single_seconds, batch_seconds, loads = [], [], []
    single_rebuilds = batch_rebuilds = None
    for repetition in range(repetitions + 1):  # the first is the warm-up
        start = time.perf_counter()
        outputs = []
        for b in range(size):
            single_systems[b], singles[b], _, diagnostics = run_chunk(single_systems[b], singles[b], laws[b], particles, steps)
            outputs.append(diagnostics)
        jax.block_until_ready(singles)
        single_time = time.perf_counter() - start
        start = time.perf_counter()
        result = run_batch_chunk(system, batch_state, batch_laws, particles, steps)
        system, batch_state, batch_diagnostics = result.system, result.state, result.diagnostics
        growths += result.growths
        batch_compile_s += result.compile_s
        jax.block_until_ready(batch_state)
        batch_time = time.perf_counter() - start
        if repetition > 0:
            single_seconds.append(single_time)
            batch_seconds.append(batch_time)
            loads.append(load_average())
        single_rebuilds = [int(d.rebuilds) for d in outputs]
        batch_rebuilds = np.asarray(batch_diagnostics.rebuilds).tolist()

    comparisons = [
        compare_states(member, single, bed.side_m, bed.mean_radius_m)
        for member, single in zip(unstack(batch_state, size), singles)
    ]

    # the naive vmap: one short chunk from the final batch state, after its compilation
    naive = None
    if naive_steps > 0:
        naive_chunk = naive_batch_chunk(system, naive_steps, batch_state, batch_laws, particles)
        compiled, naive_compile_s = naive_chunk.compiled, naive_chunk.compile_s
        compiled(batch_state, batch_laws, particles)[0].motion.position_m.block_until_ready()  # warm
        start = time.perf_counter()
        naive_state, _, naive_diagnostics = compiled(batch_state, batch_laws, particles)
        jax.block_until_ready(naive_state)
        naive_time = time.perf_counter() - start
        shared = batch_chunk(system, naive_steps, batch_state, batch_laws, particles).compiled
        shared(batch_state, batch_laws, particles)[0].motion.position_m.block_until_ready()
        start = time.perf_counter()
        shared_state, _, _ = shared(batch_state, batch_laws, particles)
        jax.block_until_ready(shared_state)
        shared_time = time.perf_counter() - start
        naive = {
            "steps": naive_steps,
            "compile_s": naive_compile_s,
            "particle_steps_per_s": size * count * naive_steps / naive_time,
            "shared_particle_steps_per_s_same_chunk": size * count * naive_steps / shared_time,
            "memory_MiB": memory_MiB(compiled),
            "load_average": load_average(),
            "comparison_with_shared": summarize_comparison(
                [compare_states(a, b, bed.side_m, bed.mean_radius_m) for a, b in zip(unstack(naive_state, size), unstack(shared_state, size))]
            ),
        }

    single_rate = work / statistics.median(single_seconds)
    batch_rate = work / statistics.median(batch_seconds)
    return {
        "count": count,
        "steps": steps,
        "repetitions": repetitions,
        "ratios": list(ratios),
        "single": {
            "compile_s": single_compile_s,
            "seconds": single_seconds,
            "particle_steps_per_s": single_rate,
            "memory_MiB": memory["single"],
            "rebuilds_per_member": single_rebuilds,
            "pair_capacity": [s.contact_list.pair_capacity for s in single_systems],
        },
        "shared": {
            "compile_s": batch_compile_s,
            "seconds": batch_seconds,
            "particle_steps_per_s": batch_rate,
            "memory_MiB": memory["shared"],
            "rebuilds_per_member": batch_rebuilds,
            "growths": growths,
            "pair_capacity": system.contact_list.pair_capacity,
        },
        "batch_over_single_rate": batch_rate / single_rate,
        "per_repetition_ratio": [s / b for s, b in zip(single_seconds, batch_seconds)],
        "load_averages": loads,
        "comparison": summarize_comparison(comparisons),
        "naive": naive,
        "peak_rss_MiB": peak_rss_MiB(),
        "backend": jax.default_backend(),
    }


def overflow_check(count: int, steps: int, chunks: int, ratios, speed_m_per_s: float = 0.1, seed: int = 7) -> dict:
    """Batch and single runs of a stirred bed whose capacities start at what the first build needed."""
    bed = settled("luding", count)
    laws = [luding_law(adhesive_over_elastic=r) for r in ratios]
    size = len(laws)
    particles = bed.particles()
    velocity = np.random.default_rng(seed).normal(0.0, speed_m_per_s / math.sqrt(3.0), (count, 3))
    probe = engine.initialize(bed.system, laws[0], particles, bed.position_m, velocity)
    # one pair slot too few for the first build (initialize overflows: `initialize_batch` and run_chunk's
    # re-initialization grow it), the cells exactly as full as at the first build (a later build overflows)
    tight = dataclasses.replace(
        bed.system.contact_list,
        pair_capacity=int(probe.contacts.needed_pairs) - 1,
        cell_capacity=int(probe.contacts.needed_per_cell),
    )
    start_system = dataclasses.replace(bed.system, contact_list=tight)
    states = [engine.initialize(start_system, law, particles, bed.position_m, velocity) for law in laws]
    start_batch = initialize_batch(start_system, laws, particles, bed.position_m, velocity)
    system, batch_state = start_batch.system, start_batch.state
    initial_growth = system.contact_list.pair_capacity
    batch_laws = stack(laws)
    singles, single_systems = list(states), [start_system] * size
    growths = 0
    for _ in range(chunks):
        result = run_batch_chunk(system, batch_state, batch_laws, particles, steps)
        system, batch_state, diagnostics = result.system, result.state, result.diagnostics
        growths += result.growths
        for b in range(size):
            single_systems[b], singles[b], _, _ = run_chunk(single_systems[b], singles[b], laws[b], particles, steps)
    comparisons = [
        compare_states(member, single, bed.side_m, bed.mean_radius_m)
        for member, single in zip(unstack(batch_state, size), singles)
    ]
    return {
        "steps": steps * chunks,
        "rms_start_speed_m_per_s": speed_m_per_s,
        "start_pair_capacity": tight.pair_capacity,
        "start_cell_capacity": tight.cell_capacity,
        "batch_pair_capacity_after_initialize": initial_growth,
        "batch_initial_growths": start_batch.growths,
        "batch_growths": growths,
        "batch_pair_capacity": system.contact_list.pair_capacity,
        "batch_cell_capacity": system.contact_list.cell_capacity,
        "single_pair_capacities": [s.contact_list.pair_capacity for s in single_systems],
        "single_cell_capacities": [s.contact_list.cell_capacity for s in single_systems],
        "rebuilds_per_member": np.asarray(diagnostics.rebuilds).tolist(),
        "comparison": summarize_comparison(comparisons),
        "load_average": load_average(),
    }


def format_table(result: dict) -> str:
    lines = [
        f"batch of {len(result['ratios'])} (kc/k2 = {', '.join(f'{r:g}' for r in result['ratios'])}), "
        f"N = {result['count']}, {result['steps']} steps per chunk, backend {result['backend']}",
        f"{'run':<28}{'p-steps/s':>11}{'compile s':>11}{'XLA MiB':>9}{'builds so far':>17}",
    ]
    lines.append("-" * len(lines[-1]))
    single, shared, naive = result["single"], result["shared"], result["naive"]
    lines.append(
        f"{str(len(result['ratios'])) + ' single runs, one by one':<28}{single['particle_steps_per_s']:>11.3g}{single['compile_s']:>11.1f}"
        f"{single['memory_MiB']:>9.0f}{str(sorted(set(single['rebuilds_per_member']))):>17}"
    )
    lines.append(
        f"{'vmap batch, shared rebuild':<28}{shared['particle_steps_per_s']:>11.3g}{shared['compile_s']:>11.1f}"
        f"{shared['memory_MiB']:>9.0f}{str(sorted(set(shared['rebuilds_per_member']))):>17}"
    )
    if naive is not None:
        lines.append(
            f"{'vmap batch, naive':<28}{naive['particle_steps_per_s']:>11.3g}{naive['compile_s']:>11.1f}"
            f"{naive['memory_MiB']:>9.0f}{'(every step)':>17}"
            f"   [{naive['steps']} steps; shared on the same chunk {naive['shared_particle_steps_per_s_same_chunk']:.3g}]"
        )
    lines.append(
        f"batch/single rate: {result['batch_over_single_rate']:.3f} (per repetition "
        f"{', '.join(f'{r:.3f}' for r in result['per_repetition_ratio'])}); load {'; '.join(result['load_averages'])}"
    )
    c = result["comparison"]
    lines.append(
        f"batch vs single final states: {c['members_bitwise_equal']}/{c['members']} bitwise equal; "
        f"max |dx|/a = {c['position_max_over_mean_radius']:.2g}, max |dv|/|v|max = {c['velocity_max_relative']:.2g}, "
        f"springs {c.get('spring_max_relative', math.nan):.2g}, delta_max {c.get('max_overlap_max_relative', math.nan):.2g}"
    )
    overflow = result.get("overflow_check")
    if overflow is not None:
        c = overflow["comparison"]
        lines.append(
            f"overflow check ({overflow['steps']} steps, stirred): pairs {overflow['start_pair_capacity']} -> batch "
            f"{overflow['batch_pair_capacity']}, singles {sorted(set(overflow['single_pair_capacities']))}; cells "
            f"{overflow['start_cell_capacity']} -> batch {overflow['batch_cell_capacity']} ({overflow['batch_growths']} "
            f"growths in chunks), singles {sorted(set(overflow['single_cell_capacities']))};\n    "
            f"{c['members_bitwise_equal']}/{c['members']} bitwise, max |dx|/a = {c['position_max_over_mean_radius']:.2g}; "
            f"load {overflow['load_average']}"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--count", type=int, default=2000)
    parser.add_argument("--steps", type=int, default=1000)
    parser.add_argument("--repetitions", type=int, default=3)
    parser.add_argument("--ratios", type=float, nargs="+", default=list(PAPER_RATIOS))
    parser.add_argument("--naive-steps", type=int, default=50, help="steps of the timed naive-vmap chunk (0: skip)")
    parser.add_argument("--overflow-check", type=int, default=3, metavar="CHUNKS",
                        help="chunks of --overflow-steps of the stirred tight-capacity check (0: skip)")
    parser.add_argument("--overflow-steps", type=int, default=200)
    args = parser.parse_args(argv)
    result = timed_comparison(args.count, args.steps, args.repetitions, tuple(args.ratios), args.naive_steps)
    if args.overflow_check > 0:
        result["overflow_check"] = overflow_check(args.count, args.overflow_steps, args.overflow_check, tuple(args.ratios))
        result["peak_rss_MiB"] = peak_rss_MiB()
    print(format_table(result))
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
