"""A completed ring-cell sweep's window t ≥ start, cut into two halves of equal time, for the sweep scripts
(`sweep_separability.py`, `sweep_density.py`)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

from jdem.analysis.locus import scaled_min_strain_rate_per_s
from jdem.runs.sweep import Member, SweepPaths, recorded_plan


@dataclasses.dataclass(frozen=True)
class SweepHalves:
    """The sweep's paths, its members that did not fault, γ̇_c of its cell (1/s) and the halves' bounds (s):
    start_s–middle_s and middle_s–end_s, end_s the run's duration."""

    paths: SweepPaths
    members: tuple[Member, ...]
    min_rate_per_s: float
    start_s: float
    middle_s: float
    end_s: float


def sweep_halves(folder: Path, start_s: float) -> SweepHalves:
    plan = recorded_plan(folder)
    ring = plan.config.ring
    paths = SweepPaths(folder)
    end_s = plan.config.run.duration_s
    return SweepHalves(
        paths=paths,
        members=tuple(member for member in plan.members if not paths.member(member).fault.exists()),
        min_rate_per_s=scaled_min_strain_rate_per_s(ring.rotation_frequency_per_s, ring.split_radius_m),
        start_s=start_s,
        middle_s=0.5 * (start_s + end_s),
        end_s=end_s,
    )
