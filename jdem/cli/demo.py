"""`jdem demo`: the main job end to end on a small default, in a few minutes.

A tiny cohesive ring cell (`jdem/presets/demo.toml`: 250 free particles,
H/Rs ≈ 0.5, kc/k2 = 1/5, f_o = 0.2 1/s, 0.4 s of shear) is filled, sheared, averaged into
(r, z) fields, and its termination locus fitted and drawn, by the same
commands a user would type, each printed before it runs:

    jdem run OUT/demo.toml --out OUT/run.h5
    jdem fields OUT/run.h5 --from T/2 --out OUT/fields.h5
    jdem locus OUT/fields.h5 --scaled-paper-threshold --paper-curves --out OUT/locus.csv --plot OUT/locus.png
    jdem snapshot OUT/run.h5 --plot OUT/snapshot.png
    jdem profile OUT/run.h5 --out OUT/profile.csv --plot OUT/profile.png

The strain-rate threshold is the paper's 0.08 1/s scaled by the wall speed at the
split, f_o Rs / (0.01 1/s · 85 mm) (`jdem locus --scaled-paper-threshold`), unless
`--min-strain-rate G` is given. `--set KEY=VALUE`
changes the config as for `jdem run` (it is written to OUT/demo.toml with the
changes); Ctrl-C stops the run with a checkpoint and `jdem demo --resume`
continues it. Existing outputs are not overwritten without `--force`.
"""

from __future__ import annotations

import argparse
import importlib.resources
from pathlib import Path

import tomli_w

from jdem.cli import EXIT_INTERRUPTED
from jdem.cli.options import SET_EXAMPLE, parse_assignment
from jdem.config import with_overrides
from jdem.errors import ConfigError
from jdem.scenarios import load_config_table, parse_config

OUTPUTS = ("demo.toml", "run.h5", "fields.h5", "locus.csv", "locus.png", "snapshot.png", "profile.csv", "profile.png")


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "demo",
        help="fill, shear, average and draw the locus of a tiny cohesive ring cell (a few minutes)",
        description=__doc__.split("\n\n")[1].replace("\n", " "),
    )
    parser.add_argument("--out-dir", type=Path, default=Path("jdem-demo"), help="where the outputs go (default jdem-demo)")
    mode = parser.add_mutually_exclusive_group()
    mode.add_argument("--force", action="store_true", help="overwrite the outputs of an earlier demo")
    mode.add_argument("--resume", action="store_true", help="continue an interrupted demo run, then redo the analysis")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help=f"override a config key ({SET_EXAMPLE})")
    parser.add_argument(
        "--min-strain-rate", type=float, metavar="G", help="locus threshold (1/s); default 0.08 x f_o Rs / (0.01 1/s x 85 mm)"
    )
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
    parser.set_defaults(handler=handle)


def demo_table(assignments: list[str]) -> dict:
    """The packaged demo config with the `--set` assignments applied (validated)."""
    preset = importlib.resources.files("jdem") / "presets" / "demo.toml"
    with importlib.resources.as_file(preset) as path:
        table = with_overrides(load_config_table(path), [(text, *parse_assignment(text)) for text in assignments])
    parse_config(table)  # validate before anything is written
    return table


def _step(number: int, argv: list[str]) -> int:
    from jdem.cli import main

    print(f"[{number}/5] jdem {' '.join(argv)}", flush=True)
    return main(argv)


def handle(args: argparse.Namespace) -> int:
    table = demo_table(args.set)
    config = parse_config(table)
    if config.scenario != "ring_cell":
        raise ConfigError("--set scenario", config.scenario, "ring_cell (the demo is a ring cell)")
    out = args.out_dir
    if out.exists() and not out.is_dir():
        raise ConfigError("--out-dir", str(out), "a directory (it is a file)")
    existing = [name for name in OUTPUTS if (out / name).exists()]
    if existing and not (args.force or args.resume):
        raise ConfigError("--out-dir", str(out), "a directory without earlier demo outputs, or --force / --resume",
                          f"--out-dir {out} already holds {', '.join(existing)} (use --force to overwrite, --resume to continue)")
    if args.resume and not (out / "run.h5").exists():
        raise ConfigError("--resume", str(out / "run.h5"), "an interrupted demo run to continue (none found)")
    if args.min_strain_rate is None:
        threshold = ["--scaled-paper-threshold"]
    elif args.min_strain_rate >= 0.0:
        threshold = ["--min-strain-rate", f"{args.min_strain_rate:g}"]
    else:
        raise ConfigError("--min-strain-rate", args.min_strain_rate, ">= 0 1/s")
    out.mkdir(parents=True, exist_ok=True)
    config_path = out / "demo.toml"
    if not args.resume:
        config_path.write_text(tomli_w.dumps(table))
    run_file, fields_file = str(out / "run.h5"), str(out / "fields.h5")
    progress = ["--no-progress"] if args.no_progress else []
    run_mode = ["--resume"] if args.resume else ["--force"]
    start = f"{config.run.duration_s / 2:g}"
    steps = (
        ["run", str(config_path), "--out", run_file, *run_mode, *progress],
        ["fields", run_file, "--from", start, "--out", fields_file, "--force", *progress],
        ["locus", fields_file, *threshold, "--paper-curves", "--out", str(out / "locus.csv"),
         "--plot", str(out / "locus.png"), "--force"],
        ["snapshot", run_file, "--plot", str(out / "snapshot.png"), "--force"],
        ["profile", run_file, "--from", start, "--out", str(out / "profile.csv"), "--plot", str(out / "profile.png"), "--force"],
    )
    for number, argv in enumerate(steps, start=1):
        code = _step(number, argv)
        if code == EXIT_INTERRUPTED:
            print(f"jdem demo: interrupted; continue with `jdem demo --out-dir {out} --resume`")
            return code
        if code != 0:
            return code
    print(f"jdem demo: done; the locus is {out / 'locus.png'}, the Fig. 4 views {out / 'snapshot.png'}, "
          f"the band profile {out / 'profile.png'}")
    print("  (a tiny cell turning fast for a short time: it demonstrates the pipeline, not the paper's numbers; "
          "those come from experiments/paper_study.py on the study cell)")
    return 0
