"""Wall time of one whole `jdem calibrate`, this source tree against a baseline tree, in one command.

    git worktree add BEFORE_DIR <commit>          # the tree to compare with, in a new folder
    python -m benchmarks.calibration_time --baseline-tree BEFORE_DIR --out OUT -- \
        --config experiments/ring_calibration_g5.toml --target locus.csv --drop-tensile \
        --start kc_over_k2=0.2,mu=0.3 --iterations 10

The calibration (the arguments after `--`, without `--out`) runs with each tree in turn, `--rounds`
times (default 2), alternating (this tree first), each in a subprocess with that tree first on
`PYTHONPATH` (checked: the subprocess's `jdem` must be that tree's) and its own output folder
(`OUT/<tree>-<round>`, `--force`). A tree's first round compiles its programs (the persistent
compilation cache keeps them for its later rounds), so the later rounds are the steady figures. Per run:
the wall time, the estimate, the iterations and the cost in forward-run equivalents from its
`result.json`; then each tree's fastest run and their ratio, and the load average before and after (the
machine's other jobs slow both trees alike only when the runs alternate). Written to `OUT/summary.json`.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

from benchmarks.prepared import load_average, tree_environment

REPOSITORY = Path(__file__).resolve().parents[1]


def jdem_location(tree: Path) -> Path:
    """The folder of the `jdem` package that a subprocess with `tree` first on the path imports."""
    done = subprocess.run(
        [sys.executable, "-c", "import jdem, pathlib; print(pathlib.Path(jdem.__file__).parent)"],
        env=tree_environment(tree), cwd=tree, capture_output=True, text=True, check=True,
    )
    return Path(done.stdout.strip())


def timed_calibration(tree: Path, arguments: list[str], out: Path) -> dict:
    """Runs `jdem calibrate ARGUMENTS --out OUT --force --no-progress` with `tree`'s jdem; its wall time and result."""
    command = [sys.executable, "-m", "jdem", "calibrate", *arguments, "--out", str(out), "--force", "--no-progress"]
    began = time.perf_counter()
    done = subprocess.run(command, env=tree_environment(tree), cwd=tree, capture_output=True, text=True)
    wall_s = time.perf_counter() - began
    if done.returncode != 0:
        raise RuntimeError(f"{' '.join(command)} (tree {tree}) exited with {done.returncode}:\n{done.stderr[-3000:]}")
    result = json.loads((out / "result.json").read_text())
    return {
        "tree": str(tree), "wall_s": wall_s, "iterations": result["iterations"],
        "forward_run_equivalents": result["forward_run_equivalents"],
        "estimate": {name: result[name]["value"] for name in ("adhesive_over_elastic", "friction_coefficient") if name in result},
    }


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    split = argv.index("--") if "--" in argv else len(argv)
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--baseline-tree", type=Path, required=True, help="the jdem source tree to compare with")
    parser.add_argument("--out", type=Path, required=True, help="a folder for the runs' outputs and the summary")
    parser.add_argument("--rounds", type=int, default=2, help="runs of each tree, alternating (default 2)")
    args = parser.parse_args(argv[:split])
    calibration = argv[split + 1:]
    if not calibration or "--out" in calibration:
        parser.error("give the calibration's arguments after --, without --out")
    if args.rounds < 1:
        parser.error(f"--rounds {args.rounds}: at least 1")
    trees = {"this": REPOSITORY, "baseline": args.baseline_tree.resolve()}
    for name, tree in trees.items():
        found = jdem_location(tree)
        if found != tree / "jdem":
            parser.error(f"the {name} tree {tree}: a subprocess imports jdem from {found}, not from that tree")
    args.out.mkdir(parents=True, exist_ok=True)
    load_start = load_average()
    runs = []
    for round_index in range(args.rounds):
        for name, tree in trees.items():
            run = timed_calibration(tree, calibration, args.out / f"{name}-{round_index + 1}")
            run.update(name=name, round=round_index + 1)
            runs.append(run)
            print(f"round {round_index + 1}, {name} tree: {run['wall_s']:.0f} s, {run['iterations']} iterations, "
                  f"{run['forward_run_equivalents']:.1f} forward runs, estimate {run['estimate']}", flush=True)
    fastest = {name: min(run["wall_s"] for run in runs if run["name"] == name) for name in trees}
    summary = {
        "calibration": calibration, "runs": runs, "fastest_s": fastest,
        "baseline_over_this": fastest["baseline"] / fastest["this"],
        "load_average_start": load_start, "load_average_end": load_average(),
    }
    (args.out / "summary.json").write_text(json.dumps(summary, indent=1) + "\n")
    print(f"fastest: this tree {fastest['this']:.0f} s, baseline {fastest['baseline']:.0f} s "
          f"({summary['baseline_over_this']:.2f}x); load {load_start} -> {summary['load_average_end']}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
