"""jdem's engine against the brute-force numpy reference (`reference_dem.py`), issue 3.

Set-up: 200 polydisperse spheres (spec §1 radii) in a box periodic in x and y
(10 mm × 10 mm) on a bottom plane wall, under gravity, with the paper's full
Luding law (k1/k2 = 1/5, kc/k2 = 1/5, μ = 0.01, γn = 0.002 kg/s, γt = γn/4),
dt = t_c/50. The spheres start from a random packing (volume fraction ≈ 0.56)
compressed by 4 % in radius, so they start overlapping by up to ≈ 0.08 a and
relax, with random velocities (rms 1 cm/s) and spins: over 2,000 steps the
contacts go through first loading, the limit branch, un/reloading, the
adhesive branch and sliding, the packing opens and re-forms contacts, and the
contact list is rebuilt many times (skin 50 µm).

jdem (cell list, skin, sorted slots, re-keyed history) and the reference (all
pairs every step, history in a dict keyed by (i, j)) are compared after every
chunk of 250 steps. Position errors are taken through the minimum image and
measured relative to the box width.

Measured (float64, this machine): positions agree to 2.8e-13 of the box
width (2.8e-15 m) after 2,000 steps, growing slowly from 7e-15 after the first
chunk; velocities to 2e-11 and spins to 3e-12 of their largest value; the
pair δ_max to 2.7e-11 and ξ to 3.0e-11 of their largest values, the wall
contacts' to 5e-13 and 1.2e-11; the touching pairs agree exactly. The
agreement does not need the same summation order: the reference scatters
pair forces in key order and jdem in slot order, and its arithmetic differs
(k* = k1 + (k2 − k1)² δ_max/(k2 δ_f) in jdem, k1 + (k2 − k1) δ_max/δ* here).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from engine_helpers import (
    COMPRESSED_BOX_WIDTH_M,
    GRAVITY_M_PER_S2,
    Scene,
    compressed_box_scene,
    history_errors,
    run_chunks,
    touching_pair_history,
    wall_history_dict,
)
from reference_dem import ReferencePlane, ReferenceSimulation

PARTICLE_COUNT = 200
BOX_WIDTH_M = COMPRESSED_BOX_WIDTH_M
COMPRESSION = 0.04  # the packing is overlap-free for radii a (1 − 0.04)
SPEED_M_PER_S = 0.01
SKIN_M = 5e-5
STEPS_PER_CHUNK = 250
NUM_CHUNKS = 8  # 2,000 steps
POSITION_TOLERANCE = 1e-10  # |Δx| / box width (issue 3)
VELOCITY_TOLERANCE = 1e-8  # |Δv| / max |v|
HISTORY_TOLERANCE = 1e-8  # |Δδ_max| / max δ_max and |Δξ| / max |ξ|


@dataclasses.dataclass
class ChunkComparison:
    """Differences after one chunk."""

    step: int
    position_error: float  # max |Δx| / box width
    velocity_error: float  # max |Δv| / max |v|
    angular_velocity_error: float  # max |Δω| / max |ω|
    jdem_pairs: set
    reference_pairs: set
    rebuilds: int


@dataclasses.dataclass
class Comparison:
    scene: Scene
    reference: ReferenceSimulation
    chunks: list[ChunkComparison]
    final_state: object


def _minimum_image_difference(a: np.ndarray, b: np.ndarray, size: np.ndarray, periodic: np.ndarray) -> np.ndarray:
    difference = a - b
    return difference - np.where(periodic, size * np.round(difference / size), 0.0)


def _relative_max(difference: np.ndarray, scale: np.ndarray) -> float:
    return float(np.max(np.abs(difference)) / np.max(np.abs(scale)))


@pytest.fixture(scope="module")
def comparison() -> Comparison:
    scene = compressed_box_scene(PARTICLE_COUNT, COMPRESSION, SPEED_M_PER_S, SKIN_M)
    position, velocity, angular_velocity = scene.position_m, scene.velocity_m_per_s, scene.angular_velocity_rad_per_s
    box_lower, box_upper, periodic = scene.system.space.lower, scene.system.space.upper, scene.system.space.periodic
    reference = ReferenceSimulation(
        scene.radius_m,
        scene.mass_kg,
        scene.inertia_kg_m2,
        position,
        velocity,
        angular_velocity,
        scene.parameters.reference_law(),
        scene.system.time_step_s,
        GRAVITY_M_PER_S2,
        box_lower,
        np.subtract(box_upper, box_lower),
        periodic,
        (ReferencePlane((0.0, 0.0, 0.0), (0.0, 0.0, 1.0)),),
    )
    size, periodic_axes = np.subtract(box_upper, box_lower), np.asarray(periodic)
    chunks: list[ChunkComparison] = []

    def compare(system, state, network, diagnostics) -> None:
        reference.run(STEPS_PER_CHUNK)
        motion = state.motion
        position_difference = _minimum_image_difference(np.asarray(motion.position_m), reference.x, size, periodic_axes)
        chunks.append(
            ChunkComparison(
                step=int(state.step),
                position_error=float(np.max(np.abs(position_difference)) / BOX_WIDTH_M),
                velocity_error=_relative_max(np.asarray(motion.velocity_m_per_s) - reference.v, reference.v),
                angular_velocity_error=_relative_max(np.asarray(motion.angular_velocity_rad_per_s) - reference.w, reference.w),
                jdem_pairs=set(touching_pair_history(state)),
                reference_pairs=set(reference.pair_history),
                rebuilds=int(diagnostics.rebuilds),
            )
        )

    _, final_state = run_chunks(scene, NUM_CHUNKS, STEPS_PER_CHUNK, compare)
    return Comparison(scene, reference, chunks, final_state)


def _check_run_is_long_dense_and_rebuilds_the_contact_list(comparison: Comparison) -> None:
    """≥ 2,000 steps, ≥ 150 touching pairs throughout, several contact-list rebuilds."""
    assert comparison.chunks[-1].step >= 2000
    assert min(len(chunk.reference_pairs) for chunk in comparison.chunks) >= 150
    assert comparison.chunks[-1].rebuilds >= 5


def _check_run_visits_every_branch_of_the_contact_law(comparison: Comparison) -> None:
    """Loading, the limit branch, unloading, adhesion and sliding each occur in ≥ 1,000 contact-steps."""
    counts = comparison.reference.branch_counts
    for branch in ("loading", "limit", "unloading", "adhesive", "sliding"):
        assert counts[branch] >= 1000, (branch, dict(counts))


def _check_motion_agrees(comparison: Comparison) -> None:
    """After every chunk: max |Δx| / box width ≤ 1e-10 (issue 3); |Δv|, |Δω| ≤ 1e-8 of their largest value."""
    for chunk in comparison.chunks:
        assert chunk.position_error <= POSITION_TOLERANCE, chunk
        assert chunk.velocity_error <= VELOCITY_TOLERANCE, chunk
        assert chunk.angular_velocity_error <= VELOCITY_TOLERANCE, chunk


def _check_touching_pairs_agree(comparison: Comparison) -> None:
    """After every chunk jdem holds a history for exactly the pairs the reference finds touching."""
    for chunk in comparison.chunks:
        assert chunk.jdem_pairs == chunk.reference_pairs, (chunk.step, chunk.jdem_pairs ^ chunk.reference_pairs)


def _check_history_agrees(comparison: Comparison) -> None:
    """At the end, every surviving pair and wall contact's δ_max and ξ agree with the reference's dicts."""
    jdem_history = touching_pair_history(comparison.final_state)
    assert set(jdem_history) == set(comparison.reference.pair_history)
    max_overlap_error, spring_error = history_errors(jdem_history, comparison.reference.pair_history)
    assert max_overlap_error <= HISTORY_TOLERANCE and spring_error <= HISTORY_TOLERANCE, (max_overlap_error, spring_error)
    jdem_wall, reference_wall = wall_history_dict(comparison.final_state, 0), comparison.reference.wall_history[0]
    assert len(reference_wall) >= 3 and set(jdem_wall) == set(reference_wall)
    max_overlap_error, spring_error = history_errors(jdem_wall, reference_wall)
    assert max_overlap_error <= HISTORY_TOLERANCE and spring_error <= HISTORY_TOLERANCE, (max_overlap_error, spring_error)


def test_engine_agrees_with_brute_force_reference(comparison: Comparison) -> None:
    """One test (one fixture computation under pytest-xdist) running each check in turn."""
    _check_run_is_long_dense_and_rebuilds_the_contact_list(comparison)
    _check_run_visits_every_branch_of_the_contact_law(comparison)
    _check_motion_agrees(comparison)
    _check_touching_pairs_agree(comparison)
    _check_history_agrees(comparison)
