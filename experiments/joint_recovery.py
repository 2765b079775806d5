"""Recovery of known (kc/k2, μ) from a tester's data set and a termination locus, against the locus alone.

For each pair (kc/k2, μ) the targets are made by the forward model from its own runs:

- the termination locus: `jdem run` of the locus cell (`--locus-cell`, default experiments/ring_calibration_g5.toml)
  at the pair for `--locus-duration` (default 2.0 s; snapshots every 0.05 s), `jdem fields --from 0.4`, `jdem locus`
  (the recovery table's targets in docs/calibration.md; with `--scaled-threshold` the locus bins at the calibration
  windows' γ̇_c, `jdem locus --scaled-paper-threshold`, instead of the paper's 0.08 1/s);
- the tester's data set: `jdem shear-test experiments/shear_tester.toml` at the pair, at two pre-shear stresses
  (300 and 150 Pa, four yield points each at 0.2, 0.4, 0.6 and 0.8 of it), the two `yield_locus.csv` joined
  into one (yield points, pre-shear points and ρ_b, with their errors).

The targets are made on fills of another seed than the calibration's cells (`--target-seed`, default 2), so
that a calibration at the truth does not reproduce a target's own sample. Then two calibrations from the same
start (`--start`, default kc/k2 = 0.2, μ = 0.3, away from every pair):
`jdem calibrate` with the locus and the tester's data (`--tester-config experiments/shear_tester.toml`), and with
the locus alone (`--methods`; the tester's samples fresh from the fill each iteration, `--tester-history`, from
`--tester-samples` fills in turn).
Each step is skipped where its output exists, so an interrupted study continues. The summary
(`summary.md`, `summary.json` in `--out`) gives per pair and method the values found with their standard errors,
the errors in % and in standard errors, the part of each standard error that is between samples (the
calibration's check on `--sample-checks` other fills, `calibration.sample_check`), the iterations, the cost in
forward-run equivalents, the wall time, the condition number of the joint information and the report's verdict.

    .venv/bin/python experiments/joint_recovery.py --out recovery/ --only 0.3,0.2 0.6,0.5 1.0,0.15 --jobs 2
    .venv/bin/python experiments/joint_recovery.py --out recovery_carried/ --tester-history carried --target-seed 1
    .venv/bin/python experiments/joint_recovery.py --out recovery_study/ --locus-cell experiments/ring_calibration_study.toml \
        --locus-duration 1.5 --scaled-threshold --methods locus_alone
"""

from __future__ import annotations

import argparse
import concurrent.futures
import json
import subprocess
import sys
import time
from pathlib import Path

from jdem.scenarios import load_config_table, parse_config

sys.path.insert(0, str(Path(__file__).resolve().parent))
from paper_study import seed_config  # noqa: E402

REPOSITORY = Path(__file__).resolve().parents[1]
LOCUS_CELL = REPOSITORY / "experiments" / "ring_calibration_g5.toml"  # the default locus cell
TESTER = REPOSITORY / "experiments" / "shear_tester.toml"
PAIRS = ((0.3, 0.2), (0.6, 0.5), (1.0, 0.15), (0.1, 0.3), (0.4, 0.1), (0.05, 0.05))
PRESHEAR_STRESSES_PA = (300.0, 150.0)
YIELD_FRACTIONS = (0.2, 0.4, 0.6, 0.8)


def jdem(*arguments: str, log: Path) -> None:
    """`python -m jdem ARGUMENTS`, its output appended to `log`; raises on a non-zero exit."""
    with log.open("a") as stream:
        stream.write(f"$ jdem {' '.join(arguments)}\n")
        stream.flush()
        code = subprocess.call([sys.executable, "-m", "jdem", *arguments], stdout=stream, stderr=subprocess.STDOUT)
    if code != 0:
        raise RuntimeError(f"jdem {' '.join(arguments)} exited with {code} (see {log})")


def contact(pair: tuple[float, float], seed: int) -> list[str]:
    """The `--set` options of a target's run: the pair, and the fill's seed."""
    return ["--set", f"contact.adhesive_over_elastic={pair[0]}", "--set", f"contact.friction_coefficient={pair[1]}",
            "--set", f"run.seed={seed}"]


def targets(folder: Path, pair: tuple[float, float], args: argparse.Namespace, log: Path) -> tuple[Path, Path]:
    """The pair's termination locus and, where the joint calibration is run, its joined yield locus (module doc)."""
    seed = args.target_seed
    locus = folder / "locus.csv"
    if not locus.exists():
        run = folder / "locus_run.h5"
        if not run.exists():
            jdem("run", str(seed_config(args.locus_cell, seed, folder.parent)), *contact(pair, seed), "--set", f"run.duration_s={args.locus_duration:g}",
                 "--set", "run.snapshot_interval_s=0.05", "--out", str(run), "--no-progress", "--force", log=log)
        jdem("fields", str(run), "--from", "0.4", "--out", str(folder / "locus_fields.h5"), "--no-progress", "--force", log=log)
        threshold = ["--scaled-paper-threshold"] if args.scaled_threshold else []
        jdem("locus", str(folder / "locus_fields.h5"), *threshold, "--out", str(locus), log=log)
    joined = folder / "yield.csv"
    if "joint" in args.methods and not joined.exists():
        lines: list[str] = []
        for stress in PRESHEAR_STRESSES_PA:
            test = folder / f"tester_{stress:g}"
            if not (test / "yield_locus.csv").exists():
                points = ",".join(f"{fraction * stress:g}" for fraction in YIELD_FRACTIONS)
                jdem("shear-test", str(TESTER), *contact(pair, seed), "--set", f"program.preshear_stress_Pa={stress}",
                     "--set", f"program.shear_stresses_Pa=[{points}]", "--out", str(test), "--no-progress", "--force", log=log)
            rows = (test / "yield_locus.csv").read_text().splitlines()
            lines += rows if not lines else rows[1:]
        joined.write_text("\n".join(lines) + "\n")
    return locus, joined


def calibrate(folder: Path, name: str, target_files: list[Path], start: tuple[float, float], args: argparse.Namespace, log: Path) -> dict:
    out = folder / name
    result = out / "result.json"
    if not result.exists():
        arguments = ["calibrate", "--config", str(args.locus_cell), "--out", str(out), "--drop-tensile", "--no-progress",
                     "--start", f"kc_over_k2={start[0]},mu={start[1]}", "--iterations", str(args.iterations)]
        for target in target_files:
            arguments += ["--target", str(target)]
        if any(target.name == "yield.csv" for target in target_files):
            arguments += ["--tester-config", str(TESTER), "--tester-history", args.tester_history, "--tester-samples", str(args.tester_samples)]
        arguments += ["--sample-checks", str(args.sample_checks)]
        resume = ["--resume"] if (out / "calibration.checkpoint.h5").exists() else ["--force"]
        jdem(*arguments, *resume, log=log)
    return json.loads(result.read_text())


def study(out: Path, pair: tuple[float, float], args: argparse.Namespace) -> dict:
    folder = out / f"kc{pair[0]:g}_mu{pair[1]:g}"
    folder.mkdir(parents=True, exist_ok=True)
    log = folder / "log.txt"
    began = time.monotonic()
    locus, joined = targets(folder, pair, args, log)
    start = tuple(float(v) for v in args.start.split(","))
    rows = {}
    for name, files in (("joint", [locus, joined]), ("locus_alone", [locus])):
        if name in args.methods:
            rows[name] = calibrate(folder, name, files, start, args, log)
    return {"pair": pair, "wall_s": time.monotonic() - began, "results": rows}


def row(pair: tuple[float, float], method: str, document: dict) -> str:
    cells, between = [], []
    for key, truth in (("adhesive_over_elastic", pair[0]), ("friction_coefficient", pair[1])):
        value, error = document[key]["value"], document[key]["standard_error"]
        cells.append(f"{value:.3g} ± {error:.2g} ({100 * (value - truth) / truth:+.0f} %, {abs(value - truth) / error if error > 0 else float('inf'):.1f} se)")
        sample = document[key].get("sample_error")
        between.append("–" if sample is None else f"{sample:.2g}")
    report = document["identifiability"]
    verdict = "determined" if report["determined"] else "not determined"
    return (
        f"| {pair[0]:g} | {pair[1]:g} | {method} | {cells[0]} | {cells[1]} | {', '.join(between)} | {document['iterations']}"
        f"{', conv.' if document['converged'] else ''} | {document['forward_run_equivalents']:.1f} | {document['wall_s'] / 60:.0f} min"
        f" | {report['joint']['condition_number']:.3g} | {verdict} |"
    )


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--only", nargs="*", help="pairs kc,mu to run (default all of PAIRS)")
    parser.add_argument("--start", default="0.2,0.3", help="the calibrations' start kc,mu (default 0.2,0.3)")
    parser.add_argument("--iterations", type=int, default=15)
    parser.add_argument("--jobs", type=int, default=2, help="pairs at once (default 2)")
    parser.add_argument("--target-seed", type=int, default=2, help="the targets' fill seed (default 2; the cells' is the configs' 1)")
    parser.add_argument("--tester-history", choices=("fresh", "carried"), default="fresh", help="the joint calibration's tester samples")
    parser.add_argument("--tester-samples", type=int, default=1, help="fresh samples from this many fills in turn (default 1)")
    parser.add_argument("--sample-checks", type=int, default=2, help="other samples for the between-sample error (default 2)")
    parser.add_argument("--methods", nargs="+", choices=("joint", "locus_alone"), default=["joint", "locus_alone"])
    parser.add_argument("--locus-cell", type=Path, default=LOCUS_CELL, help="the termination locus's cell, its targets' and the calibrations' (default %(default)s)")
    parser.add_argument("--locus-duration", type=float, default=2.0, help="the locus targets' runs (s, default 2.0; averaged from 0.4 s)")
    parser.add_argument("--scaled-threshold", action="store_true",
                        help="the locus targets' bins at the windows' γ̇_c (`jdem locus --scaled-paper-threshold`), not the paper's 0.08 1/s")
    args = parser.parse_args()
    args.locus_cell = args.locus_cell.resolve()
    if args.locus_duration <= 0.4:
        parser.error(f"--locus-duration: {args.locus_duration:g} s is not above the 0.4 s the fields are averaged from")
    pairs = [tuple(float(v) for v in text.split(",")) for text in args.only] if args.only else list(PAIRS)
    args.out.mkdir(parents=True, exist_ok=True)
    # the calibrations share the locus cell's cached pre-shear: made once here, before they run side by side
    from calibration.start import default_cache_folder, presheared_start

    presheared_start(parse_config(load_config_table(args.locus_cell)), default_cache_folder(), False, print)
    seed_config(args.locus_cell, args.target_seed, args.out)  # written once, before the pairs run side by side
    with concurrent.futures.ThreadPoolExecutor(args.jobs) as pool:
        done = list(pool.map(lambda pair: study(args.out, pair, args), pairs))
    lines = [
        "| kc/k2 | μ | targets | kc/k2 found (error) | μ found (error) | of which between samples | iterations | forward runs | wall | condition | report |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for entry in done:
        for method, document in entry["results"].items():
            lines.append(row(entry["pair"], method.replace("_", " "), document))
    (args.out / "summary.md").write_text("\n".join(lines) + "\n")
    (args.out / "summary.json").write_text(json.dumps(done, indent=1, default=str) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
