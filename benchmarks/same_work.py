"""Same-work check of the peer comparison (issue 6): the bed state every code ends in.

Every code (jdem, LIGGGHTS, Yade) starts from the same exported bed (radii and
settled positions of jdem's case at the start of its timed run, velocities
zero, contact histories empty) and runs the same number of steps (warm-up plus
the timed repetitions). Afterwards two numbers are compared:

- the mean coordination number of the free particles, 2 C / N, with C the
  particle–particle contacts with overlap δ = a_i + a_j − |x_i − x_j| > 0
  (minimum image in x and y). It is computed here, by one function, from each
  code's final positions, so that the definition is the same for all codes;
- the pressure on the bottom wall, the total normal force the bed exerts on
  it divided by the box area (each code reports its own wall force; see the
  peer modules and `benchmarks.settled_bed`).

The bed files (``.npz``) hold ``radius_m`` (N,), ``position_m`` (N, 3) (the
start positions), ``side_m`` (the periodic x and y length) and ``height_m``
(the top of the box), all SI.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

TOLERANCE = 0.05  # relative difference above which the check is flagged
GRAVITY_M_PER_S2 = 9.81


def load_bed(path: Path) -> dict:
    with np.load(path) as data:
        return {key: data[key] for key in data.files}


def coordination_number(position_m: np.ndarray, radius_m: np.ndarray, side_m: float) -> float:
    """2 C / N: mean number of touching particle–particle contacts (δ > 0) per particle.

    The box is periodic in x and y with length `side_m` (both), open in z.
    """
    position = np.array(position_m, dtype=np.float64)
    position[:, :2] = np.mod(position[:, :2], side_m)
    position[:, :2] = np.where(position[:, :2] >= side_m, 0.0, position[:, :2])  # mod can round up to side
    lowest = position[:, 2].min()
    height = position[:, 2].max() - lowest
    position[:, 2] -= lowest
    # z "period" far larger than the bed, so that no pair is found through it
    tree = cKDTree(position, boxsize=(side_m, side_m, 10.0 * height + 1.0))
    pairs = tree.query_pairs(2.0 * float(radius_m.max()), output_type="ndarray")
    if len(pairs) == 0:
        return 0.0
    separation = position[pairs[:, 0]] - position[pairs[:, 1]]
    separation[:, :2] -= side_m * np.round(separation[:, :2] / side_m)
    distance = np.linalg.norm(separation, axis=1)
    touching = np.count_nonzero(distance < radius_m[pairs[:, 0]] + radius_m[pairs[:, 1]])
    return 2.0 * touching / len(radius_m)


def weight_pressure_Pa(radius_m: np.ndarray, side_m: float, density_kg_per_m3: float) -> float:
    """Total weight of the bed over the box area (Pa): the bottom-wall pressure of a bed at rest."""
    mass = density_kg_per_m3 * 4.0 / 3.0 * math.pi * np.sum(np.asarray(radius_m, dtype=np.float64) ** 3)
    return float(mass * GRAVITY_M_PER_S2 / side_m**2)


def relative_difference(ours: float, theirs: float) -> float:
    """|ours − theirs| / |theirs| (inf where theirs is 0 and ours is not)."""
    if theirs == 0.0:
        return 0.0 if ours == 0.0 else math.inf
    return abs(ours - theirs) / abs(theirs)


def flagged(ours: float | None, theirs: float | None, tolerance: float = TOLERANCE) -> bool:
    if ours is None or theirs is None:
        return False
    return relative_difference(ours, theirs) > tolerance
