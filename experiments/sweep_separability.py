"""Which members of a ring-cell sweep can a locus tell apart? The misfit of each member's locus to every other's.

    .venv/bin/python experiments/sweep_separability.py sweep/ --from 0.5

For every completed member of the `jdem sweep` in the folder, the window t ≥ `--from` (to the end) is split
into two halves of equal time. Member j's second-half locus (its bins at γ̇ ≥ γ̇_c with p > 0, averaged into
`--target-bins` pressure groups and given relative standard deviations, as `jdem calibrate` treats a
target: `calibration.targets.binned`, `calibration.objective.with_relative_uncertainty`) is the target;
the table gives the misfit of member i's first-half locus to it (`calibration.objective.locus_misfit`,
the objective of `jdem calibrate --start-sweep`'s ranking). The diagonal (a member against itself,
independent halves) is the noise floor of the misfit at that averaging time: two members whose
misfits to each other are near their diagonals give loci the objective cannot tell apart, and a
calibration between them has no direction. Results: docs/calibration.md, "Identifiability" (the full
table: docs/notes/2026-12-20-calibration-identifiability.md).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

import jdem  # noqa: F401  (float64)
from jdem.analysis.locus import locus_bins, select_locus_points
from jdem.runs.run_averaging import default_window_fields
from jdem.runs.run_file import open_run

from calibration.objective import locus_misfit, with_relative_uncertainty
from calibration.targets import Target, binned
from sweep_halves import sweep_halves


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("sweep", type=Path, help="a completed jdem sweep of a ring cell")
    parser.add_argument("--from", dest="start_s", type=float, required=True, help="the window's start (s)")
    parser.add_argument("--target-bins", type=int, default=8, help="pressure groups of the target locus (default 8)")
    args = parser.parse_args()

    sweep = sweep_halves(args.sweep, args.start_s)
    paths, members, min_rate = sweep.paths, sweep.members, sweep.min_rate_per_s
    start_s, middle_s, end_s = sweep.start_s, sweep.middle_s, sweep.end_s
    first, targets = [], []
    for member in members:
        with open_run(paths.member(member).run) as run:
            first.append(locus_bins(default_window_fields(run, start_s, middle_s), min_rate))
            points = select_locus_points(default_window_fields(run, middle_s, end_s), min_rate)
        compressive = points.pressure_Pa > 0.0
        target = Target(points.pressure_Pa[compressive], np.abs(points.shear_stress_Pa[compressive]))
        targets.append(with_relative_uncertainty(binned(target, args.target_bins)))
    print(f"misfit of member i's locus over {start_s:g}-{middle_s:g} s (rows) to member j's over "
          f"{middle_s:g}-{end_s:g} s (columns); bins at >= {min_rate:.3g} 1/s")
    labels = [f"({member.config.contact.adhesive_over_elastic:g}, {member.config.contact.friction_coefficient:g})" for member in members]
    print("| kc/k2, mu | " + " | ".join(labels) + " |")
    print("|---|" + "---:|" * len(labels))
    for label, bins in zip(labels, first):
        misfits = [float(locus_misfit(bins, target)[0]) for target in targets]
        print(f"| {label} | " + " | ".join(f"{value:.3f}" for value in misfits) + " |")


if __name__ == "__main__":
    main()
