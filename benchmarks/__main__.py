"""Run the benchmarks, each case in its own process, with the peers on the same work; print one table.

    python -m benchmarks                       # settled bed, N = 2,000 / 8,000 / 32,000, float64 and float32, peers
    python -m benchmarks --counts 2000 --steps 10000 --repetitions 3 --json out.json
    python -m benchmarks --no-peers            # jdem alone
    python -m benchmarks --contact-implementations native jax   # the native contact kernels and the JAX law, side by side
    python -m benchmarks --jdem-cores 0 1      # jdem as it runs, and pinned to one core (taskset)
    python -m benchmarks --install-peers       # apt-get install the missing peers first
    python -m benchmarks --counts 1000 2000 8000 98000 --no-peers --rounds 3   # the scaling, interleaved

With ``--rounds R`` every case (and its peers) runs R times, the cases one after another in each
round, so that a slow spell of the shared machine falls on every case alike rather than on the
cases it happens to meet; a last table gives each case's median over the rounds and, per model,
precision and implementation, the spread of the cost per particle-step over the bed sizes (the
dearest over the cheapest).

Particle-steps per second are the median of the timed repetitions after a
compiling (warm-up) run; peak memory is the peak resident set size of the
case's process (for a peer, of its largest process), and "rest" jdem's peak above
JAX's runtime floor (the process's resident set once the runtime is up, before the
case's first array), with its ratio to the peer's whole peak. Peers: LIGGGHTS
(`benchmarks.liggghts`) for the ``linear`` bed with 1 and 2 MPI processes, Yade
(`benchmarks.yade`) for the ``luding`` bed with 1 and 2 OpenMP threads. Each
runs from the bed jdem's case exported (same radii and start positions) for
the same steps; the ratio is jdem / peer. Same-work check
(`benchmarks.same_work`): coordination and bottom-wall pressure after the run,
jdem / peer, flagged (!) where they differ by more than 5 %. The 1-minute load
average at the end of each case is printed with it: these are wall-clock
timings on a shared machine.
"""

from __future__ import annotations

import argparse
import importlib
import itertools
import json
import os
import platform
import statistics
import subprocess
import sys
from pathlib import Path

from jdem.simulate.native_library import CONTACT_IMPLEMENTATIONS

from benchmarks.peers import WORK
from benchmarks.same_work import TOLERANCE, flagged
from benchmarks.settled_bed import ORDERS

# model -> (peer module, its parallelism option)
PEERS = {"linear": ("liggghts", "--processes"), "luding": ("yade", "--threads")}


def load_average() -> float:
    return os.getloadavg()[0]


def run_json(command: list[str], label: dict) -> dict:
    completed = subprocess.run(command, capture_output=True, text=True, check=False)
    if completed.returncode != 0:
        lines = [line for line in completed.stderr.strip().splitlines() if line.strip()]
        return {**label, "error": " | ".join(lines[-3:]), "load_average_1min": load_average()}
    return {**json.loads(completed.stdout.strip().splitlines()[-1]), "load_average_1min": load_average()}


def run_case(
    model: str,
    count: int,
    precision: str,
    implementation: str,
    cores: int | None,
    steps: int,
    repetitions: int,
    export: Path | None,
    order: str,
) -> dict:
    """One jdem case in its own process; `cores`: pinned to the first `cores` CPUs (`taskset`), None: not pinned."""
    pinning = [] if cores is None else ["taskset", "-c", f"0-{cores - 1}"]
    command = [
        *pinning, sys.executable, "-m", "benchmarks.settled_bed",
        "--model", model, "--count", str(count), "--precision", precision, "--contact-implementation", implementation,
        "--steps", str(steps), "--repetitions", str(repetitions), "--order", order,
    ]
    if export is not None:
        command += ["--export", str(export)]
    label = {"model": model, "count": count, "precision": precision, "contact_implementation": implementation}
    return {**run_json(command, label), "pinned_cores": cores}


def run_peer(peer: str, option: str, parallel: int, bed: Path, steps: int, repetitions: int, count: int) -> dict:
    command = [
        sys.executable, "-m", f"benchmarks.{peer}", "--bed", str(bed),
        "--steps", str(steps), "--repetitions", str(repetitions), option, str(parallel),
    ]
    name = f"{peer} {'-np' if peer == 'liggghts' else '-j'} {parallel}"
    return run_json(command, {"peer": name, "count": count})


def available_peers(models: list[str], install: bool) -> dict[str, str]:
    """model -> peer module name, for the peers that are installed (after installing them if asked)."""
    found = {}
    for model in models:
        peer, _ = PEERS[model]
        module = importlib.import_module(f"benchmarks.{peer}")
        if module.find() is None and install:
            print(f"installing {module.PACKAGE} (apt-get) ...", flush=True)
            module.install()
        if module.find() is None:
            print(
                f"skipping the peer {peer} of the {model} bed: not installed "
                f"(apt-get install -y {module.PACKAGE}, or run with --install-peers)",
                flush=True,
            )
            continue
        found[model] = peer
    return found


def _pair(ours, theirs, digits: str) -> str:
    if ours is None or theirs is None:
        return "—"
    mark = "!" if flagged(ours, theirs) else ""
    return f"{ours:{digits}}/{theirs:{digits}}{mark}"


CASE_WIDTH = 26  # "bed/linear (jax, 1 core)" and the like


def cores_label(cores: int) -> str:
    """"1 core", "2 cores"."""
    return f"{cores} core{'s' if cores > 1 else ''}"


def case_label(result: dict) -> str:
    """"bed/linear", with the contact implementation where it is not the native one and the pinned cores where pinned."""
    notes = [] if result["contact_implementation"] == "native" else [result["contact_implementation"]]
    notes += [] if result.get("pinned_cores") is None else [cores_label(result["pinned_cores"])]
    return f"bed/{result['model']}" + (f" ({', '.join(notes)})" if notes else "")


def rest_MiB(result: dict) -> float:
    """A jdem case's peak resident memory above JAX's runtime floor (MiB; `benchmarks.settled_bed.runtime_floor_MiB`)."""
    return result["peak_memory_MiB"] - result.get("runtime_floor_MiB", float("nan"))


def table_rows(result: dict, peers: list[dict]) -> list[str]:
    case = case_label(result)
    head = f"{case:<{CASE_WIDTH}}{result['count']:>7}{result['precision']:>10}"
    if "error" in result:
        return [f"{head}  failed: {result['error']}"]
    jdem_rate = result["particle_steps_per_s"]
    rows = []
    for peer in peers or [None]:
        if peer is None:
            peer_cells = f"{'—':>16}{'—':>11}{'—':>7}{'—':>15}{'—':>14}"
            memory, load = f"{result['peak_memory_MiB']:.0f}/—", f"{result['load_average_1min']:.1f}/—"
            rest = f"{rest_MiB(result):.0f}/—"
        elif "error" in peer:
            rows.append(f"{head}{jdem_rate:>11.3g}  {peer['peer']}: failed: {peer['error']}")
            continue
        else:
            peer_cells = (
                f"{peer['peer']:>16}{peer['particle_steps_per_s']:>11.3g}"
                f"{jdem_rate / peer['particle_steps_per_s']:>7.2f}"
                f"{_pair(result['coordination'], peer['coordination'], '.3f'):>15}"
                f"{_pair(result['wall_pressure_Pa'], peer['wall_pressure_Pa'], '.0f'):>14}"
            )
            memory = f"{result['peak_memory_MiB']:.0f}/{peer['peak_memory_MiB']:.0f}"
            load = f"{result['load_average_1min']:.1f}/{peer['load_average_1min']:.1f}"
            rest = f"{rest_MiB(result):.0f}/{rest_MiB(result) / peer['peak_memory_MiB']:.2f}"
        rows.append(f"{head}{jdem_rate:>11.3g}{peer_cells}{memory:>10}{rest:>11}{load:>10}")
    return rows


def format_table(results: list[dict], peers: dict[tuple[str, int], list[dict]]) -> str:
    header = (
        f"{'case':<{CASE_WIDTH}}{'N':>7}{'precision':>10}{'jdem p-s/s':>11}{'peer':>16}{'peer p-s/s':>11}{'ratio':>7}"
        f"{'coord. j/p':>15}{'p_wall Pa j/p':>14}{'peak MiB':>10}{'rest, /peer':>11}{'load j/p':>10}"
    )
    lines = [header, "-" * len(header)]
    for result in results:
        lines += table_rows(result, peers.get((result["model"], result["count"]), []))
    return "\n".join(lines)


def case_key(result: dict) -> tuple:
    """What makes a jdem case: (model, count, precision, contact implementation, pinned cores)."""
    return (result["model"], result["count"], result["precision"], result["contact_implementation"], result.get("pinned_cores"))


def rounds_summary(rounds: list[list[dict]]) -> list[dict]:
    """Each case's median rate over the rounds that measured it (failed ones left out), in the first round's order.

    `rounds`: per round, its jdem results. Returns per case its key's fields, `rates` (particle-steps/s, one
    per round that measured it), `particle_steps_per_s` (their median) and `us_per_particle_step` (10⁶ / median).
    """
    rates: dict[tuple, list[float]] = {}
    for results in rounds:
        for result in results:
            rates.setdefault(case_key(result), [])
            if "error" not in result:
                rates[case_key(result)].append(result["particle_steps_per_s"])
    summary = []
    for key, measured in rates.items():
        model, count, precision, implementation, cores = key
        median = statistics.median(measured) if measured else None
        summary.append({
            "model": model, "count": count, "precision": precision, "contact_implementation": implementation,
            "pinned_cores": cores, "rates": measured, "particle_steps_per_s": median,
            "us_per_particle_step": None if median is None else 1e6 / median,
        })
    return summary


def cost_spread(summary: list[dict]) -> dict[tuple, float]:
    """Per (model, precision, implementation, pinned cores) measured at two bed sizes or more: the dearest
    median cost per particle-step over the cheapest (1.0: flat)."""
    costs: dict[tuple, list[float]] = {}
    for case in summary:
        if case["us_per_particle_step"] is not None:
            group = (case["model"], case["precision"], case["contact_implementation"], case["pinned_cores"])
            costs.setdefault(group, []).append(case["us_per_particle_step"])
    return {group: max(values) / min(values) for group, values in costs.items() if len(values) > 1}


def peer_medians(rounds: list[dict[tuple[str, int], list[dict]]]) -> dict[tuple[str, int], dict[str, float]]:
    """Per bed (model, count), each peer's median rate over the rounds (failed runs left out)."""
    rates: dict[tuple[str, int], dict[str, list[float]]] = {}
    for peers in rounds:
        for key, runs in peers.items():
            for run in runs:
                if "error" not in run:
                    rates.setdefault(key, {}).setdefault(run["peer"], []).append(run["particle_steps_per_s"])
    return {key: {peer: statistics.median(values) for peer, values in by_peer.items()} for key, by_peer in rates.items()}


def format_summary(summary: list[dict], peers: dict[tuple[str, int], dict[str, float]], rounds: int) -> str:
    """The table of the medians over the rounds, then the spread of the cost over the bed sizes."""
    header = f"{'case':<{CASE_WIDTH}}{'N':>7}{'precision':>10}{'median p-s/s':>13}{'µs/p-step':>10}  rounds (p-s/s); against the peers' medians"
    lines = [f"median over {rounds} rounds", header, "-" * len(header)]
    for case in summary:
        head = f"{case_label(case):<{CASE_WIDTH}}{case['count']:>7}{case['precision']:>10}"
        if case["particle_steps_per_s"] is None:
            lines.append(f"{head}  failed in every round")
            continue
        against = [
            f"{peer} {rate:.3g} (ratio {case['particle_steps_per_s'] / rate:.2f})"
            for peer, rate in peers.get((case["model"], case["count"]), {}).items()
        ]
        lines.append(
            f"{head}{case['particle_steps_per_s']:>13.3g}{case['us_per_particle_step']:>10.3f}  "
            + " ".join(f"{rate:.3g}" for rate in case["rates"]) + ("; " + ", ".join(against) if against else "")
        )
    for (model, precision, implementation, cores), spread in cost_spread(summary).items():
        pinned = "" if cores is None else f", {cores_label(cores)}"
        lines.append(f"cost per particle-step over the bed sizes, bed/{model} {precision} {implementation}{pinned}: dearest / cheapest = {spread:.2f}")
    return "\n".join(lines)


def run_round(args: argparse.Namespace, peer_of: dict[str, str], round_index: int) -> tuple[list[dict], dict[tuple[str, int], list[dict]]]:
    """Every case once, in order, each bed's peers after its first case; each row printed as it comes.

    Returns the jdem results (each with its `round`) and, per bed (model, count), the peers' runs."""
    results: list[dict] = []
    peers: dict[tuple[str, int], list[dict]] = {}
    for model in args.models:
        for count in args.counts:
            cases = itertools.product(args.precisions, args.contact_implementations, args.jdem_cores)
            for precision, implementation, cores in cases:
                key = (model, count)
                # the peers run once per bed and round, from the first case's export (float64, native by default)
                bed = WORK / f"bed_{model}_{count}.npz" if model in peer_of and key not in peers else None
                pinned = cores or None
                result = run_case(model, count, precision, implementation, pinned, args.steps, args.repetitions, bed, args.order)
                results.append({**result, "round": round_index})
                if bed is not None and "error" not in result:
                    peer, option = PEERS[model]
                    peers[key] = [
                        {**run_peer(peer, option, parallel, bed, args.steps, args.repetitions, count), "round": round_index}
                        for parallel in args.peer_parallel
                    ]
                for row in table_rows(result, peers.get(key, [])):
                    print(row, flush=True)
    return results, peers


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks", description="jdem benchmarks, with peers")
    parser.add_argument("--models", nargs="+", default=["linear", "luding"], choices=("linear", "luding"))
    parser.add_argument("--counts", nargs="+", type=int, default=[2000, 8000, 32000],
                        help="bed sizes: 2000 times a square number (the base bed tiled), or below 2000 (a bed poured on its own)")
    parser.add_argument("--precisions", nargs="+", default=["float64", "float32"], choices=("float64", "float32"))
    parser.add_argument("--steps", type=int, default=10_000, help="timed steps per repetition (>= 10^4 for the table)")
    parser.add_argument("--repetitions", type=int, default=3)
    parser.add_argument("--json", type=Path, default=Path("benchmarks/results.json"))
    parser.add_argument(
        "--peers", action=argparse.BooleanOptionalAction, default=True,
        help="run LIGGGHTS (linear) and Yade (luding) on the same beds (default: on)",
    )
    parser.add_argument(
        "--contact-implementations", nargs="+", default=["native"], choices=CONTACT_IMPLEMENTATIONS,
        help="jdem's contact evaluation(s) to time (jdem.simulate.pair_pass): native (the fused kernels, default) and/or jax",
    )
    parser.add_argument(
        "--jdem-cores", nargs="+", type=int, default=[0],
        help="also time jdem pinned to this many cores with taskset (0: not pinned, the default), e.g. 0 1",
    )
    parser.add_argument(
        "--order", choices=ORDERS, default="tiled",
        help="jdem's numbering of the bed's particles (benchmarks.settled_bed): tiled (default), morton (by space, as the peers sort) or random",
    )
    parser.add_argument("--install-peers", action="store_true", help="apt-get install the peers that are missing")
    parser.add_argument(
        "--peer-parallel", nargs="+", type=int, default=[1, 2],
        help="MPI processes (LIGGGHTS) / OpenMP threads (Yade) per peer run (default: 1 2)",
    )
    parser.add_argument(
        "--rounds", type=int, default=1,
        help="run every case (and its peers) this many times, one round of all cases after another, and report the medians",
    )
    args = parser.parse_args(argv)
    if any(not 0 <= cores <= (os.cpu_count() or 1) for cores in args.jdem_cores):
        parser.error(f"--jdem-cores {args.jdem_cores}: each value must be in [0, {os.cpu_count()}] (0: not pinned)")
    if args.rounds < 1:
        parser.error(f"--rounds {args.rounds}: must be at least 1")
    peer_of = available_peers(args.models, args.install_peers) if args.peers else {}
    rounds: list[tuple[list[dict], dict[tuple[str, int], list[dict]]]] = []
    start_load = os.getloadavg()
    for round_index in range(args.rounds):
        if args.rounds > 1:
            print(f"round {round_index + 1} of {args.rounds}", flush=True)
        rounds.append(run_round(args, peer_of, round_index))
    print()
    print(
        f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, {platform.system()}, "
        f"python {platform.python_version()}; load average (1, 5, 15 min) at the start "
        f"{', '.join(f'{v:.1f}' for v in start_load)}, at the end {', '.join(f'{v:.1f}' for v in os.getloadavg())}"
    )
    print(f"same work: '!' marks a jdem/peer difference above {TOLERANCE:.0%}; ratio = jdem / peer particle-steps/s")
    for round_index, (results, peers) in enumerate(rounds):
        if args.rounds > 1:
            print(f"round {round_index + 1} of {args.rounds}")
        print(format_table(results, peers))
    summary = rounds_summary([results for results, _ in rounds])
    if args.rounds > 1:
        print()
        print(format_summary(summary, peer_medians([peers for _, peers in rounds]), args.rounds))
    results = [result for results, _ in rounds for result in results]
    weights = {(r["model"], r["count"]): r["weight_pressure_Pa"] for r in results if "weight_pressure_Pa" in r}
    if weights:
        print("weight / area (the wall pressure of a bed at rest): " + ", ".join(
            f"bed/{model} N={count}: {value:.0f} Pa" for (model, count), value in weights.items()
        ))
    args.json.write_text(
        json.dumps(
            {
                "machine": platform.platform(),
                "load_average_start": start_load,
                "load_average_end": os.getloadavg(),
                "rounds": args.rounds,
                "results": results,
                "peers": [peer for _, peers in rounds for runs in peers.values() for peer in runs],
                "summary": summary,
            },
            indent=2,
        )
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
