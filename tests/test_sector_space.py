"""The periodic sector space (`PeriodicSector`, Φ = 90°) across its seam φ = 0 / φ = Φ (issue 3, spec §7).

A stack of two spheres (a = 1 mm, 25 mm from the axis) moves in +φ at
0.1 m/s on a bottom PlaneWall under gravity: the bottom sphere slides on the
wall (μ = 0.5, so it spins up and its wall spring carries a history), the top
sphere leans 0.1 mm ahead and is dragged by the pair contact (pair spring with
a history, normal force from its weight, adhesion kc = k2/5). The stack starts
just before the seam φ = Φ: the top sphere (index 0, the pair's first) goes
through first, so for about 1 ms the pair contact straddles the seam (found
through the rotated image), then the bottom sphere (index 1) follows with its
live wall contact.

The same stack rotated by θ = −45° (into the middle of the sector, where
nothing crosses) is the comparison: in exact arithmetic the seam run is the
interior run rotated back, sphere by sphere, by −θ and, for spheres that went
through the seam, by a further −Φ. So after every chunk of 500 steps

- positions, velocities, angular velocities and accelerations (force/m + g,
  torque/I) map by those rotations, and speeds are equal;
- the contact's normal and tangential force magnitudes agree;
- the pair spring ξ (stored in the first sphere's frame) and the wall springs
  map by their owner's rotation, δ_max agrees;
- the contact list is rebuilt as often in both runs (a crossing of the seam is not a move:
  the list's reference positions turn with the spheres),

to round-off: positions to 1e-12 of their scale, the rest to 1e-9 of their
largest value (measured: ≤ 6e-15 and ≤ 7e-11). Before the fix in
`jdem.simulate.engine._wrap` (wall springs were not rotated when a sphere wrapped) the
bottom sphere's wall spring kept pointing in its pre-wrap direction and every
quantity differed at order one after its crossing.
"""

from __future__ import annotations

import dataclasses
import math

import jax.numpy as jnp
import numpy as np

from engine_helpers import DENSITY_KG_PER_M3, GRAVITY_M_PER_S2, LawParameters, Scene, contact_history_dict, make_scene
from jdem.simulate.engine import SimulationState, run_chunk
from jdem.simulate.space import PeriodicSector, rotation_about_z
from jdem.simulate.walls import PlaneWall

SECTOR_RAD = 0.5 * math.pi
INTERIOR_TURN_RAD = -0.25 * math.pi  # θ: the seam configuration rotated into the middle of the sector
STACK_RADIUS_M = 25e-3  # distance of the stack from the axis
RADIUS_M = 1e-3
ARC_OF_BOTTOM_M = -0.3e-3  # the bottom sphere's centre this far (along the arc) before the seam φ = Φ
TOP_OFFSET_M = 0.1e-3  # the top sphere leans this far ahead (+φ), so the pair straddles the seam for ~1 ms
SPEED_M_PER_S = 0.1  # along +φ, both spheres, no spin: the bottom one slides on the wall
PARAMETERS = dataclasses.replace(LawParameters.paper(kc_over_k2=1.0 / 5.0), friction_coefficient=0.5)
STEPS_PER_CHUNK = 500
NUM_CHUNKS = 6
POSITION_TOLERANCE = 1e-12  # of the largest coordinate
TOLERANCE = 1e-9  # of the largest value of a velocity, acceleration or spring
TOP, BOTTOM = 0, 1


def _rotate(vectors: np.ndarray, angle_rad) -> np.ndarray:
    return np.asarray(rotation_about_z(jnp.asarray(vectors), jnp.asarray(angle_rad)))


def _stack_unwrapped() -> tuple[np.ndarray, np.ndarray]:
    """Positions and velocities (2, 3) of the top and bottom spheres, φ measured across the seam.

    Overlaps start at their static values under gravity (pair m g/k1, wall 2 m g/k1).
    """
    mass = 4.0 / 3.0 * math.pi * RADIUS_M**3 * DENSITY_KG_PER_M3
    weight = mass * -GRAVITY_M_PER_S2[2]
    pair_overlap, wall_overlap = weight / PARAMETERS.k1_N_per_m, 2.0 * weight / PARAMETERS.k1_N_per_m
    phi_bottom = SECTOR_RAD + ARC_OF_BOTTOM_M / STACK_RADIUS_M
    phi = np.array([phi_bottom + 2.0 * math.asin(0.5 * TOP_OFFSET_M / STACK_RADIUS_M), phi_bottom])
    bottom_z = RADIUS_M - wall_overlap
    z = np.array([bottom_z + math.sqrt((2.0 * RADIUS_M - pair_overlap) ** 2 - TOP_OFFSET_M**2), bottom_z])
    position = np.stack([STACK_RADIUS_M * np.cos(phi), STACK_RADIUS_M * np.sin(phi), z], axis=-1)
    velocity = SPEED_M_PER_S * np.stack([-np.sin(phi), np.cos(phi), np.zeros(2)], axis=-1)
    return position, velocity


def _scene(turn_rad: float) -> Scene:
    position, velocity = (_rotate(vectors, turn_rad) for vectors in _stack_unwrapped())
    space = PeriodicSector(SECTOR_RAD, 10e-3, 40e-3, -2e-3, 6e-3)
    wall = PlaneWall((0.0, 0.0, 0.0), (0.0, 0.0, 1.0))
    radius = np.full(2, RADIUS_M)
    return make_scene(space, (wall,), GRAVITY_M_PER_S2, PARAMETERS, radius, position, velocity, skin_m=2e-4)


@dataclasses.dataclass(frozen=True)
class Snapshot:
    state: SimulationState
    network: object


def _run(scene: Scene) -> list[Snapshot]:
    system, state, snapshots = scene.system, scene.initial, [Snapshot(scene.initial, None)]
    for _ in range(NUM_CHUNKS):
        system, state, network, _ = run_chunk(system, state, scene.law, scene.particles, STEPS_PER_CHUNK)
        snapshots.append(Snapshot(state, network))
    return snapshots


def _to_interior_turns(state: SimulationState) -> np.ndarray:
    """Per particle, the angle (rad) that maps the seam run's vectors onto the interior run's."""
    position = np.asarray(state.motion.position_m)
    through_seam = np.arctan2(position[:, 1], position[:, 0]) < 0.5 * SECTOR_RAD
    return INTERIOR_TURN_RAD + np.where(through_seam, SECTOR_RAD, 0.0)


def _assert_maps(seam, interior, turns, what: str, tolerance: float) -> None:
    """`seam` vectors (..., 3) rotated by `turns` equal `interior` to `tolerance` of the largest |component|."""
    mapped, interior = _rotate(np.asarray(seam), turns), np.asarray(interior)
    error = np.max(np.abs(mapped - interior))
    assert error <= tolerance * np.max(np.abs(interior)), (what, error, np.max(np.abs(interior)))


def _assert_close(seam, interior, what: str) -> None:
    """Scalars equal to TOLERANCE of the largest |value|."""
    seam, interior = np.asarray(seam), np.asarray(interior)
    assert np.max(np.abs(seam - interior)) <= TOLERANCE * np.max(np.abs(interior)), (what, seam, interior)


def _check_stack_crosses_the_seam_with_live_springs(seam: list[Snapshot]) -> None:
    """Neither sphere is through at the start, the pair straddles the seam after chunk 1, both are through
    at the end; the pair spring and the bottom sphere's wall spring are live at every later chunk."""
    through = [(_to_interior_turns(snapshot.state) - INTERIOR_TURN_RAD) > 0.0 for snapshot in seam]
    assert list(through[0]) == [False, False]
    assert list(through[1]) == [True, False]
    assert list(through[-1]) == [True, True]
    for snapshot in seam[1:]:
        history = contact_history_dict(snapshot.state.contacts)
        assert set(history) == {(TOP, BOTTOM)} and np.linalg.norm(history[TOP, BOTTOM][1]) > 1e-8
        wall_spring = np.asarray(snapshot.state.wall_history[0].tangential_spring_m)
        assert np.linalg.norm(wall_spring[BOTTOM]) > 1e-8


def _check_motion_and_forces_map(seam: Snapshot, interior: Snapshot, turns: np.ndarray) -> None:
    """x, v, ω and the accelerations (force/m + g, torque/I) map by the rotations; speeds are equal."""
    names = ("position_m", "velocity_m_per_s", "angular_velocity_rad_per_s", "acceleration_m_per_s2", "angular_acceleration_rad_per_s2")
    for name in names:
        tolerance = POSITION_TOLERANCE if name == "position_m" else TOLERANCE
        _assert_maps(getattr(seam.state.motion, name), getattr(interior.state.motion, name), turns, name, tolerance)
    for name in ("velocity_m_per_s", "angular_velocity_rad_per_s"):
        speeds = [np.linalg.norm(np.asarray(getattr(s.state.motion, name)), axis=-1) for s in (seam, interior)]
        _assert_close(*speeds, f"|{name}|")


def _check_contact_force_magnitudes_agree(seam: Snapshot, interior: Snapshot) -> None:
    """The pair's |f_n| and |f_t| (across the seam after chunk 1) equal the interior pair's."""
    for field in ("normal_force_N", "tangential_force_N"):
        touching = [np.asarray(getattr(s.network, field))[np.asarray(s.network.overlap_m) > 0.0] for s in (seam, interior)]
        magnitudes = [np.abs(force) if force.ndim == 1 else np.linalg.norm(force, axis=-1) for force in touching]
        assert magnitudes[0].size == 1
        _assert_close(*magnitudes, field)


def _check_springs_map(seam: Snapshot, interior: Snapshot, turns: np.ndarray) -> None:
    """δ_max equal; ξ rotated with the sphere that owns it (the pair's first sphere; the wall contact's sphere)."""
    seam_history, interior_history = contact_history_dict(seam.state.contacts), contact_history_dict(interior.state.contacts)
    assert set(seam_history) == set(interior_history)
    for (i, j), (max_overlap, spring) in seam_history.items():
        _assert_close(max_overlap, interior_history[i, j][0], f"pair δ_max {(i, j)}")
        _assert_maps(spring, interior_history[i, j][1], turns[i], f"pair spring {(i, j)}", TOLERANCE)
    seam_wall, interior_wall = seam.state.wall_history[0], interior.state.wall_history[0]
    _assert_close(seam_wall.max_overlap_m, interior_wall.max_overlap_m, "wall δ_max")
    _assert_maps(seam_wall.tangential_spring_m, interior_wall.tangential_spring_m, turns, "wall spring", TOLERANCE)


def test_seam_run_is_the_interior_run_rotated() -> None:
    """Run both stacks; after every chunk each check above holds. (One test: the runs are computed once.)"""
    seam_run, interior_run = _run(_scene(0.0)), _run(_scene(INTERIOR_TURN_RAD))
    _check_stack_crosses_the_seam_with_live_springs(seam_run)
    for chunk, (seam, interior) in enumerate(zip(seam_run, interior_run)):
        # a sphere's crossing of the seam is not a move: the list is rebuilt as often as the interior run's
        assert int(seam.state.contacts.rebuilds) == int(interior.state.contacts.rebuilds), chunk
        turns = _to_interior_turns(seam.state)
        _check_motion_and_forces_map(seam, interior, turns)
        _check_springs_map(seam, interior, turns)
        if chunk > 0:
            _check_contact_force_magnitudes_agree(seam, interior)


def test_rotation_by_turns_and_nearest_image_match_the_trigonometric_ones() -> None:
    """`PeriodicSector.rotate` (cosine and sine of Φ taken on the host, turns in {−1, 0, 1}) equals the rotation
    by turns·Φ, and `image` picks the nearest of j rotated by −Φ, 0, Φ, with its turns (pairs across the seam
    included)."""
    angle = math.radians(30.0)
    space = PeriodicSector(angle, 0.01, 0.05, 0.0, 0.02)
    rng = np.random.default_rng(5)
    radius, phi = rng.uniform(0.02, 0.03, (2, 400)), rng.uniform(0.0, angle, (2, 400))
    phi[0, :100], phi[1, :100] = rng.uniform(0.0, 0.02, (2, 100)) * [[1.0], [-1.0]] + [[0.0], [angle]]  # across the seam
    points = np.stack([radius * np.cos(phi), radius * np.sin(phi), rng.uniform(0.0, 0.02, (2, 400))], axis=-1)
    turns = rng.integers(-1, 2, 400).astype(np.int8)
    rotated = np.asarray(space.rotate(jnp.asarray(points[1]), jnp.asarray(turns)))
    np.testing.assert_allclose(rotated, _rotate(points[1], turns * angle), rtol=0, atol=1e-17)
    image, image_turns = (np.asarray(value) for value in space.image(jnp.asarray(points[0]), jnp.asarray(points[1])))
    candidates = np.stack([_rotate(points[1], k * angle) for k in (-1, 0, 1)])
    nearest = np.argmin(np.sum((points[0][None] - candidates) ** 2, axis=-1), axis=0)
    np.testing.assert_array_equal(image_turns, nearest - 1)
    assert np.sum(image_turns == -1) >= 90  # the seam pairs meet through the image turned back by Φ
    np.testing.assert_allclose(image, candidates[nearest, np.arange(400)], rtol=0, atol=1e-17)
