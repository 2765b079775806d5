"""Is a ring cell's termination locus monotonic in kc/k2 and μ? The Eq. 5 fits of a `jdem sweep` grid, step by step.

    .venv/bin/python experiments/grid_monotonicity.py --name "study cell" --name "calibration cell" grid_study/ grid_g5/

For each `jdem sweep --locus-from` folder (its `loci.csv`: one Eq. 5 fit per member, μ* and c2 at p_f with
their standard errors), the grid's tables of μ* and c2 over (kc/k2, μ), and every step between neighbours
of the grid where a response falls as a parameter rises: μ* as μ rises (at each kc/k2) and as kc/k2 rises (at
each μ), c2 as kc/k2 rises. A step's size is given in its standard error √(e₁² + e₂²) (the members are
independent runs from one packing); a fall beyond `--beyond` (default 2) of them counts as non-monotonic. A
bulk material's locus rises with both: friction and adhesion both strengthen it (docs/calibration.md, "The
calibration cells"). With two sweeps over the same grid, the last table gives the cells' differences member by
member, in standard errors. `--out FILE` also writes the whole report as Markdown.
"""

from __future__ import annotations

import argparse
import csv
import math
import sys
from pathlib import Path

RESPONSES = (("friction", "friction_error", "μ*", "{:.3f}"), ("cohesion_Pa", "cohesion_error_Pa", "c2 (Pa)", "{:.1f}"))


def read_grid(folder: Path) -> dict[tuple[float, float], dict[str, float]]:
    """{(kc/k2, μ): the member's fit} from `folder/loci.csv` (the members without a fit left out)."""
    path = folder / "loci.csv"
    if not path.is_file():
        raise SystemExit(f"{path}: not found (run `jdem sweep ... --locus-from T --out {folder}` first)")
    grid = {}
    with path.open() as stream:
        for row in csv.DictReader(stream):
            if row["problem"]:
                continue
            key = (float(row["adhesive_over_elastic"]), float(row["friction_coefficient"]))
            grid[key] = {name: float(row[name]) for name in ("friction", "friction_error", "cohesion_Pa", "cohesion_error_Pa")}
    return grid


def table(grid: dict, value: str, error: str | None, form: str) -> list[str]:
    """A Markdown table of `value` (± `error` unless None) with kc/k2 down and μ across."""
    adhesions, frictions = sorted({k for k, _ in grid}), sorted({m for _, m in grid})
    lines = ["| kc/k2 \\ μ | " + " | ".join(f"{m:g}" for m in frictions) + " |", "|---|" + "---|" * len(frictions)]
    for k in adhesions:
        cells = ["–" if (k, m) not in grid else form.format(grid[(k, m)][value])
                 + ("" if error is None else f" ± {form.format(grid[(k, m)][error])}") for m in frictions]
        lines.append(f"| {k:g} | " + " | ".join(cells) + " |")
    return lines


def neighbour_steps(grid: dict, along: int):
    """The pairs (lower, higher) of grid neighbours along parameter `along` (0: kc/k2, 1: μ), the other fixed."""
    axes = [sorted({key[i] for key in grid}) for i in range(2)]
    for other in axes[1 - along]:
        line = [key for key in (((v, other) if along == 0 else (other, v)) for v in axes[along]) if key in grid]
        yield from zip(line, line[1:])


def falls(grid: dict, value: str, error: str, along: int, beyond: float) -> list[tuple[tuple, tuple, float, float]]:
    """Every step between grid neighbours along parameter `along` where `value` falls by more than `beyond`
    standard errors: (from, to, the change, the change in standard errors)."""
    found = []
    for low, high in neighbour_steps(grid, along):
        change = grid[high][value] - grid[low][value]
        step_error = math.hypot(grid[high][error], grid[low][error])
        if step_error > 0.0 and change / step_error < -beyond:
            found.append((low, high, change, change / step_error))
    return found


def report(grids: list[tuple[str, dict]], beyond: float) -> list[str]:
    lines: list[str] = []
    for name, grid in grids:
        lines += [f"## {name}: {len(grid)} members", ""]
        for value, error, label, form in RESPONSES:
            lines += [f"{label}:", "", *table(grid, value, error, form), ""]
        checks = [("μ*", "friction", "friction_error", 1, "μ"), ("μ*", "friction", "friction_error", 0, "kc/k2"),
                  ("c2", "cohesion_Pa", "cohesion_error_Pa", 0, "kc/k2")]
        for label, value, error, along, parameter in checks:
            found = falls(grid, value, error, along, beyond)
            steps = sum(1 for _ in neighbour_steps(grid, along))
            lines.append(f"- {label} as {parameter} rises: {len(found)} of {steps} steps fall by more than {beyond:g} standard errors"
                         + ("" if not found else ": " + "; ".join(
                             f"({a[0]:g}, {a[1]:g}) → ({b[0]:g}, {b[1]:g}) {change:+.3g} ({size:+.1f} se)" for a, b, change, size in found)))
        lines.append("")
    if len(grids) == 2:
        (first_name, first), (second_name, second) = grids
        shared = {key: None for key in first if key in second}
        lines += [f"## {second_name} − {first_name}, in standard errors", ""]
        for value, error, label, _ in RESPONSES:
            differences = {key: (second[key][value] - first[key][value]) / math.hypot(second[key][error], first[key][error]) for key in shared}
            lines += [f"{label}:", "", *table({key: {"d": d} for key, d in differences.items()}, "d", None, "{:+.1f}"), ""]
    return lines


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("sweeps", type=Path, nargs="+", help="one or two `jdem sweep --locus-from` folders")
    parser.add_argument("--name", action="append", default=[], help="a sweep's name in the report (in order; default its folder)")
    parser.add_argument("--beyond", type=float, default=2.0, help="a fall counts beyond this many standard errors (default 2)")
    parser.add_argument("--out", type=Path, help="also write the report to this Markdown file")
    args = parser.parse_args(argv)
    if len(args.sweeps) > 2:
        parser.error(f"sweeps: {len(args.sweeps)} given, one or two allowed")
    if len(args.name) > len(args.sweeps):
        parser.error(f"--name: {len(args.name)} names for {len(args.sweeps)} sweeps")
    names = args.name + [str(folder) for folder in args.sweeps[len(args.name):]]
    text = "\n".join(report([(name, read_grid(folder)) for name, folder in zip(names, args.sweeps)], args.beyond)) + "\n"
    print(text)
    if args.out is not None:
        args.out.write_text(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
