"""`jdem contacts RUN.h5 --r R0:R1 --z Z1,Z2,... --plot fig3.png`: force–overlap statistics (paper Fig. 3).

Takes every touching contact (particle–particle, including those with wall
particles; analytic-wall contacts are not recorded) whose contact point
c = x_i − (a_i − δ/2) n lies at R0 ≤ r ≤ R1 and within ±dz/2 of a height
z_k (`--dz`, default 2 mm), in the last snapshot or, with `--from T`, in every
snapshot at t ≥ T. n is the unit vector from j (its image nearest i, across
the periodic seam) to i. Prints the number of contacts, the mean overlap and
the mean normal force at each height (the paper's Fig. 3a: 0.85, 1.9, 3.2,
4.0 × 10⁻⁵ m and 0.45, 0.81, 1.14, 1.40 mN for kc/k2 = 1/10 at p ≈ 100 to
400 N/m²), and the contacts' history at each height: the mean largest overlap δ_max,
the mean overlap over the overlap f̄_n/k1 that first loading gives the mean force (1 if
every contact sat on its first-loading branch; the paper's Fig. 3a gives 1.9, 2.3, 2.8, 2.9
for k1 = 100 N/m), and the shares of the contacts on each branch of the normal law
(first loading, un- and reloading, limit, adhesive); `--plot` draws them in the force–overlap plane with the branch
lines of the run's contact law (`jdem.plots.contacts`).

Errors (a missing or corrupt file, not a ring-cell run, bad ranges, heights
closer than dz, a start time outside the run, no contact in the ranges, an
existing output without `--force`) are one line on stderr and exit code 2, and
nothing is written.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
from pathlib import Path
from typing import Iterable

import numpy as np

from jdem.cli.options import parse_floats
from jdem.contact.history import NormalBranch
from jdem.errors import ConfigError
from jdem.runs.paths import check_output_path
from jdem.runs.ring_run import check_time_in_run, ring_run, run_time_range
from jdem.runs.run_file import RunFile, Snapshot, open_run
from jdem.simulate.space import Space

DEFAULT_SLICE_THICKNESS_M = 2e-3
MILLIMETRES_PER_M = 1e3
MILLINEWTONS_PER_N = 1e3


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "contacts",
        help="force-overlap statistics of the contacts in a radial range at a few heights (paper Fig. 3)",
        description="Every contact of a ring-cell run whose contact point lies in a radial range, at a few heights, "
        "as a point in the force-overlap plane with the contact law's branches (paper Fig. 3); prints the mean "
        "overlap and force per height.",
    )
    parser.add_argument("run", type=Path, help="the run file (HDF5) of a ring-cell run")
    parser.add_argument("--r", dest="radius_range", required=True, metavar="R0:R1", help="radial range of the contact points (m), e.g. 0.075:0.080")
    parser.add_argument("--z", dest="heights", required=True, metavar="Z1,Z2,...", help="heights of the contact points (m), e.g. 8e-3,15e-3")
    parser.add_argument(
        "--dz", type=float, default=DEFAULT_SLICE_THICKNESS_M, metavar="DZ",
        help=f"take contact points within +-DZ/2 of each height (m); default {DEFAULT_SLICE_THICKNESS_M:g}",
    )
    parser.add_argument("--from", dest="start_s", type=float, metavar="T", help="use every snapshot at t >= T (s); default the last snapshot")
    parser.add_argument("--plot", type=Path, metavar="PNG", help="draw the force-overlap statistics to this PNG file")
    parser.add_argument("--force", action="store_true", help="overwrite an existing PNG")
    parser.set_defaults(handler=handle)


@dataclasses.dataclass(frozen=True)
class HeightContacts:
    """The contacts selected at one height, K rows.

    Attributes:
        height_m: z_k (m).
        overlap_m: (K,) δ (m).
        normal_force_N: (K,) f_n (N), repulsive positive.
        effective_diameter_m: (K,) d_eff = 2 a_i a_j/(a_i + a_j) (m).
        max_overlap_m: (K,) δ_max, the largest overlap the contact has had (m).
        branch: (K,) `jdem.contact.history.NormalBranch` of the normal law the contact is on.
    """

    height_m: float
    overlap_m: np.ndarray
    normal_force_N: np.ndarray
    effective_diameter_m: np.ndarray
    max_overlap_m: np.ndarray
    branch: np.ndarray

    @property
    def count(self) -> int:
        return int(self.overlap_m.size)


def parse_radius_range(text: str) -> tuple[float, float]:
    """`R0:R1` (m) with 0 ≤ R0 < R1; raises `ConfigError` naming --r."""
    parts = text.split(":")
    try:
        low, high = (float(part) for part in parts)
    except ValueError:
        raise ConfigError("--r", text, "a range R0:R1 in m, e.g. 0.075:0.080") from None
    if not (math.isfinite(high) and 0.0 <= low < high):
        raise ConfigError("--r", text, "a range R0:R1 in m with 0 <= R0 < R1")
    return low, high


def parse_heights(text: str, thickness_m: float) -> np.ndarray:
    """The heights of `--z` (m), ≥ 0 and at least `thickness_m` apart; raises `ConfigError`."""
    if not 0.0 < thickness_m < math.inf:
        raise ConfigError("--dz", thickness_m, "a slice thickness > 0 (m)")
    heights = np.asarray(parse_floats("--z", text))
    if np.any(heights < 0.0):
        raise ConfigError("--z", text, "heights >= 0 (m) above the bottom")
    spacing = np.diff(np.sort(heights))
    if spacing.size and spacing.min() < thickness_m:
        raise ConfigError("--dz", thickness_m, f"at most the smallest spacing of the --z heights ({spacing.min():.6g} m), so that slices do not overlap")
    return heights


def contact_points_m(space: Space, position_m: np.ndarray, radius_m: np.ndarray, pairs: np.ndarray, overlap_m: np.ndarray) -> np.ndarray:
    """(K, 3) contact points c = x_i − (a_i − δ/2) n, n from j's image nearest i to i (m), in i's frame."""
    first, second = pairs[:, 0], pairs[:, 1]
    position_i = position_m[first]
    image_j, _ = space.image(position_i, position_m[second])
    separation = position_i - np.asarray(image_j)
    normal = separation / np.linalg.norm(separation, axis=-1, keepdims=True)
    return position_i - (radius_m[first] - 0.5 * overlap_m)[:, None] * normal


def select_contacts(
    snapshots: Iterable[Snapshot], space: Space, radius_m: np.ndarray, radius_range_m: tuple[float, float],
    heights_m: np.ndarray, thickness_m: float,
) -> list[HeightContacts]:
    """The contacts of `snapshots` whose contact point lies in `radius_range_m` and |z − z_k| ≤ thickness/2, per height."""
    chosen: list[list[tuple[np.ndarray, ...]]] = [[] for _ in heights_m]
    low, high = radius_range_m
    for snapshot in snapshots:
        contacts = snapshot.contacts
        point = contact_points_m(space, snapshot.position_m, radius_m, contacts.pairs, contacts.overlap_m)
        radial = np.hypot(point[:, 0], point[:, 1])
        in_range = (radial >= low) & (radial <= high)
        radius_i, radius_j = radius_m[contacts.pairs[:, 0]], radius_m[contacts.pairs[:, 1]]
        effective = 2.0 * radius_i * radius_j / (radius_i + radius_j)
        for rows, height in zip(chosen, heights_m):
            rows_here = in_range & (np.abs(point[:, 2] - height) <= 0.5 * thickness_m)
            rows.append((contacts.overlap_m[rows_here], contacts.normal_force_N[rows_here], effective[rows_here],
                         contacts.max_overlap_m[rows_here], contacts.branch[rows_here]))
    return [
        HeightContacts(float(height), *(np.concatenate(columns) for columns in zip(*rows)))
        for rows, height in zip(chosen, heights_m)
    ]


def chosen_snapshots(run: RunFile, start_s: float | None) -> np.ndarray:
    """The last snapshot, or every snapshot at t ≥ `start_s` (s); raises `ConfigError` for a start outside the run."""
    if start_s is None:
        return np.array([run.snapshot_count - 1])
    check_time_in_run("--from", run, start_s)
    return np.flatnonzero(run.time_s >= min(start_s, float(run.time_s[-1])))


def time_span(times_s: np.ndarray) -> str:
    """"t = T s" for one snapshot, "t = T0 to T1 s" for several."""
    return f"t = {times_s[0]:.4g} s" if times_s.size == 1 else f"t = {times_s[0]:.4g} to {times_s[-1]:.4g} s"


def handle(args: argparse.Namespace) -> int:
    if args.plot is not None:
        check_output_path("--plot", args.plot, args.force, ".png")
    radius_range = parse_radius_range(args.radius_range)
    heights = parse_heights(args.heights, args.dz)
    with open_run(args.run) as run:
        cell = ring_run(run)
        indices = chosen_snapshots(run, args.start_s)
        radius = run.radius_m
        space = cell.geometry.space(float(np.max(radius)), float(np.max(heights)))
        snapshots = (run.snapshot(int(index)) for index in indices)
        selected = select_contacts(snapshots, space, radius, radius_range, heights, args.dz)
        times = run.time_s[indices]
        span = run_time_range(run)
    low, high = radius_range
    where = f"contact points at {low * MILLIMETRES_PER_M:.4g} <= r <= {high * MILLIMETRES_PER_M:.4g} mm within +-{0.5 * args.dz * MILLIMETRES_PER_M:.3g} mm of each height"
    if sum(height.count for height in selected) == 0:
        geometry = cell.geometry
        raise ConfigError(
            "--r/--z", f"{args.radius_range} {args.heights}", "ranges that hold contacts",
            f"no contacts with {where} in {indices.size} snapshot(s) (the cell: {geometry.inner_radius_m:g} <= r <= "
            f"{geometry.outer_radius_m:g} m)",
        )
    print(f"ring-cell run {args.run}: {indices.size} snapshot(s), {time_span(times)} (the run: {span}); {where}")
    print(f"{'z (mm)':>8} {'contacts':>9} {'mean overlap (m)':>17} {'mean f_n (mN)':>14}")
    for height in selected:
        if height.count:
            overlap, force = f"{np.mean(height.overlap_m):.4g}", f"{np.mean(height.normal_force_N) * MILLINEWTONS_PER_N:.4g}"
        else:
            overlap = force = "-"
        print(f"{height.height_m * MILLIMETRES_PER_M:>8.4g} {height.count:>9} {overlap:>17} {force:>14}")
    law = cell.config.contact.law()
    plastic_stiffness_N_per_m = float(law.spring.plastic_stiffness_N_per_m)
    branches = (NormalBranch.LOADING, NormalBranch.UNLOADING, NormalBranch.LIMIT, NormalBranch.ADHESIVE)
    print(f"history (k1 = {plastic_stiffness_N_per_m:.4g} N/m): mean delta / (mean f_n / k1) is 1 if every contact is on first loading")
    print(f"{'z (mm)':>8} {'mean delta_max (m)':>19} {'delta/(f_n/k1)':>15} {'first loading / un- and reloading / limit / adhesive (%)':>57}")
    for height in selected:
        if not height.count:
            continue
        ratio = np.mean(height.overlap_m) / (np.mean(height.normal_force_N) / plastic_stiffness_N_per_m)
        shares = " / ".join(f"{100 * np.mean(height.branch == branch):.0f}" for branch in branches)
        print(f"{height.height_m * MILLIMETRES_PER_M:>8.4g} {np.mean(height.max_overlap_m):>19.4g} {ratio:>15.3g} {shares:>57}")
    if args.plot is not None:
        # matplotlib is imported only when a plot is asked for: it costs every other run its start-up time
        from jdem.plots.contacts import save_contact_statistics_png
        from jdem.plots.force_overlap import ForceOverlapCurve

        drawn = [height for height in selected if height.count]
        clouds = [
            ForceOverlapCurve(f"z = {h.height_m * MILLIMETRES_PER_M:.3g} mm ({h.count})", h.overlap_m, h.normal_force_N)
            for h in drawn
        ]
        effective_diameter = float(np.mean(np.concatenate([height.effective_diameter_m for height in drawn])))
        title = (
            f"{args.run.name}: {time_span(times)}, {low * MILLIMETRES_PER_M:.4g} <= r <= "
            f"{high * MILLIMETRES_PER_M:.4g} mm, mean d_eff = {effective_diameter * MILLIMETRES_PER_M:.3g} mm; large markers: means"
        )
        save_contact_statistics_png(args.plot, clouds, law, effective_diameter, title)
        print(f"wrote {args.plot}")
    return 0
