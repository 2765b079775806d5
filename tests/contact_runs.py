"""Tiny synthetic ring-cell run files with hand-placed particles and contacts of known forces (no simulation).

The cell is that of `ring_helpers` (Ri = 10 mm, Rs = 20 mm, Ro = 26 mm, a 60°
sector); pairs are placed from the contact point they should have, so that
the expected selections and averages are known in closed form.
"""

from __future__ import annotations

import math

import numpy as np
from ring_helpers import RING_TABLE, SECTOR_ANGLE_RAD, write_run  # noqa: F401  (re-exported for the CLI tests)

from jdem.runs.run_file import Contacts

ADHESIVE_TABLE = {**RING_TABLE, "contact": {"adhesive_over_elastic": 0.1}}  # k1/k2 = 0.2 (default): χ_f = 4/11


def cylindrical_point(radius_m: float, angle_rad: float, height_m: float) -> np.ndarray:
    """(3,) Cartesian position of (r, φ, z)."""
    return np.array([radius_m * math.cos(angle_rad), radius_m * math.sin(angle_rad), height_m])


def wrapped(position_m: np.ndarray) -> np.ndarray:
    """A position turned about z into the sector 0 ≤ φ < Φ (as run files store them)."""
    angle = math.atan2(position_m[1], position_m[0]) % SECTOR_ANGLE_RAD
    return cylindrical_point(math.hypot(position_m[0], position_m[1]), angle, position_m[2])


def pair_around(contact_point_m: np.ndarray, normal: np.ndarray, overlap_m: float, radius_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Centres (x_i, x_j) of two spheres of radius a overlapping by δ at the contact point c, n from j to i.

    x_i = c + (a − δ/2) n, x_j = c − (a − δ/2) n, both wrapped into the sector.
    """
    lever = (radius_m - 0.5 * overlap_m) * np.asarray(normal) / np.linalg.norm(normal)
    return wrapped(contact_point_m + lever), wrapped(contact_point_m - lever)


def contacts(pairs: list[tuple[int, int]], overlap_m: list[float], normal_force_N: list[float]) -> Contacts:
    """Touching contacts with the given pairs, overlaps (m) and normal forces (N); no tangential force."""
    count = len(pairs)
    return Contacts(
        pairs=np.asarray(pairs, np.int32).reshape(count, 2),
        normal_force_N=np.asarray(normal_force_N, np.float64),
        tangential_force_N=np.zeros((count, 3)),
        overlap_m=np.asarray(overlap_m, np.float64),
        max_overlap_m=np.asarray(overlap_m, np.float64),
        branch=np.ones(count, np.int8),
    )

