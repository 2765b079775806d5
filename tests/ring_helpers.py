"""Synthetic ring-cell run files with a known shear band, written with `jdem.runs.run_file`'s writer (no simulation).

Free particles sit at random in a 60° sector of the cell Ri = 10 mm, Rs = 20 mm,
Ro = 26 mm, at heights up to 12 mm, and turn rigidly about the axis at
ω(r, z) = Ω_o (½ + ½ erf((r − R_c(z))/W(z))) with R_c(z) = Rs − `CENTRE_SLOPE` z
and W(z) = `WIDTH_M` + `WIDTH_SLOPE` z; snapshot k holds them turned by ω t_k
(wrapped into the sector, so some cross the periodic seam) with v = ω ẑ × x.
Fixed particles line the bottom, at rest inside Rs and turning with Ω_o outside.
The closed form here is independent of `jdem.analysis.band_profile`.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from jdem.runs.driver import canonical_config_toml
from jdem.runs.run_file import Contacts, RunHeader, Snapshot, append_snapshot, create_run_file
from jdem.scenarios import parse_config

INNER_RADIUS_M, SPLIT_RADIUS_M, OUTER_RADIUS_M = 0.010, 0.020, 0.026
SECTOR_ANGLE_RAD = math.radians(60.0)
ROTATION_FREQUENCY_PER_S = 0.1
OMEGA_RAD_PER_S = 2.0 * math.pi * ROTATION_FREQUENCY_PER_S
MEAN_RADIUS_M = 1.1e-3
BED_HEIGHT_M = 0.012
CENTRE_SLOPE = 0.5  # the band centre moves inwards by 0.5 mm per mm of height
WIDTH_M, WIDTH_SLOPE = 1.5e-3, 0.1
RING_TABLE = {
    "scenario": "ring_cell",
    "run": {"particle_count": 3000, "duration_s": 1.0},
    "ring": {
        "inner_radius_m": INNER_RADIUS_M,
        "split_radius_m": SPLIT_RADIUS_M,
        "outer_radius_m": OUTER_RADIUS_M,
        "sector_angle_deg": 60.0,
        "rotation_frequency_per_s": ROTATION_FREQUENCY_PER_S,
    },
    "contact": {"adhesive_over_elastic": 0.0},
}
BOX_TABLE = {"run": {"duration_s": 0.01, "particle_count": 8}, "box": {"size_m": [0.012, 0.012, 0.03]}}


def band_centre_m(height_m: np.ndarray) -> np.ndarray:
    return SPLIT_RADIUS_M - CENTRE_SLOPE * height_m


def band_width_m(height_m: np.ndarray) -> np.ndarray:
    return WIDTH_M + WIDTH_SLOPE * height_m


def angular_velocity_rad_per_s(radius_m: np.ndarray, height_m: np.ndarray) -> np.ndarray:
    """ω(r, z) of the synthetic band."""
    argument = (radius_m - band_centre_m(height_m)) / band_width_m(height_m)
    return OMEGA_RAD_PER_S * (0.5 + 0.5 * np.vectorize(math.erf)(argument))


def _no_contacts() -> Contacts:
    return Contacts(
        pairs=np.zeros((0, 2), np.int32),
        normal_force_N=np.zeros(0),
        tangential_force_N=np.zeros((0, 3)),
        overlap_m=np.zeros(0),
        max_overlap_m=np.zeros(0),
        branch=np.zeros(0, np.int8),
    )


def _bottom_layer() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Fixed particles on the bottom: radius (M,), angle (M,), rotation rate (M,)."""
    radius = np.arange(INNER_RADIUS_M + MEAN_RADIUS_M, OUTER_RADIUS_M, 2.0 * MEAN_RADIUS_M)
    rings = [(r, angle) for r in radius for angle in np.arange(0.0, SECTOR_ANGLE_RAD, 2.0 * MEAN_RADIUS_M / r)]
    r, angle = np.array(rings).T
    return r, angle, np.where(r > SPLIT_RADIUS_M, OMEGA_RAD_PER_S, 0.0)


def write_ring_run(path: Path, times_s: np.ndarray, free_count: int = 3000, seed: int = 0, table: dict = RING_TABLE) -> dict:
    """Write a synthetic run file at `path` with snapshots at `times_s`; returns the free particles' truth.

    The truth: "radius_m", "height_m" (free_count,) and "angular_velocity_rad_per_s" (free_count,).
    """
    rng = np.random.default_rng(seed)
    radius = rng.uniform(INNER_RADIUS_M + MEAN_RADIUS_M, OUTER_RADIUS_M - MEAN_RADIUS_M, free_count)
    height = rng.uniform(MEAN_RADIUS_M, BED_HEIGHT_M, free_count)
    start_angle = rng.uniform(0.0, SECTOR_ANGLE_RAD, free_count)
    omega = angular_velocity_rad_per_s(radius, height)
    wall_radius, wall_angle, wall_omega = _bottom_layer()
    all_radius = np.concatenate([radius, wall_radius])
    all_height = np.concatenate([height, np.zeros_like(wall_radius)])
    all_angle = np.concatenate([start_angle, wall_angle])
    all_omega = np.concatenate([omega, wall_omega])
    count = all_radius.size
    snapshots = []
    for time_s in times_s:
        angle = np.mod(all_angle + all_omega * time_s, SECTOR_ANGLE_RAD)
        position = np.stack([all_radius * np.cos(angle), all_radius * np.sin(angle), all_height], axis=-1)
        velocity = all_omega[:, None] * np.stack([-position[:, 1], position[:, 0], np.zeros(count)], axis=-1)
        snapshots.append((float(time_s), position, velocity, _no_contacts()))
    write_run(path, table, np.full(count, MEAN_RADIUS_M), np.full(count, 1e-5), np.arange(count) >= free_count, snapshots)
    return {"radius_m": radius, "height_m": height, "angular_velocity_rad_per_s": omega}


def write_run(
    path: Path,
    table: dict,
    radius_m: np.ndarray,
    mass_kg: np.ndarray,
    fixed: np.ndarray,
    snapshots: list[tuple[float, np.ndarray, np.ndarray, Contacts]],
) -> Path:
    """A run file of the config `table` with snapshots (time s, positions (N, 3), velocities (N, 3), contacts)."""
    header = RunHeader(
        run_id="synthetic",
        scenario=table.get("scenario", "box"),
        config_toml=canonical_config_toml(parse_config(table)),
        jdem_version="test",
        time_step_s=3.6e-6,
        collision_time_s=1.8e-4,
        radius_m=np.asarray(radius_m, np.float64),
        mass_kg=np.asarray(mass_kg, np.float64),
        fixed=np.asarray(fixed, bool),
    )
    for index, (time_s, position, velocity, touching) in enumerate(snapshots):
        snapshot = Snapshot(
            time_s=time_s,
            step=int(round(time_s / header.time_step_s)),
            position_m=np.asarray(position, np.float64),
            velocity_m_per_s=np.asarray(velocity, np.float64),
            angular_velocity_rad_per_s=np.zeros_like(position),
            kinetic_energy_J=0.0,
            contacts=touching,
        )
        if index == 0:
            create_run_file(path, header, snapshot)
        else:
            append_snapshot(path, snapshot)
    return path
