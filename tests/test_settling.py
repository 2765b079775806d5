"""A polydisperse bed settles under gravity onto a bottom wall and the wall carries its weight (issue 3).

Set-up: 200 spheres (spec §1 radii) from a random loose packing (volume
fraction 0.55, no overlaps) in a box periodic in x and y (10 mm × 10 mm) above
a PlaneWall at z = 0, gravity 9.81 m/s² down. The contact law is Luding's
(k2 = 500 N/m, k1 = k2/5, kc = k2/5, kt = k2/25) with strong damping so that
the bed comes to rest in a short run: γn = γt = 0.05 kg/s (0.9 of critical for
the lightest pair), μ = 0.5. dt = t_c/50.

"At rest" (documented threshold): the kinetic energy (translational +
rotational) is below 1e-6 · N m̄ g a0, i.e. per particle a millionth of the
work of lifting it by one mean radius (rms speed ~ 1.5e-4 m/s, against the
free-fall scale sqrt(g a0) ≈ 0.1 m/s). Chunks of 2,500 steps run until then,
at most 40 chunks (0.74 s of simulated time); it takes about 0.2 s.

At rest the wall's force, re-evaluated from the state with
`jdem.simulate.engine.wall_forces` (dt = 0, so the history is not advanced), must equal
the bed's weight Σ m g within 1 %.

Measured: at rest after 11 chunks (27,500 steps, 0.21 s), kinetic energy
5.3e-7 N m̄ g a0, wall load 1.00005 of the weight, 480 touching pairs.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from engine_helpers import GRAVITY_M_PER_S2, MEAN_RADIUS_M, LawParameters, make_scene, polydisperse_radii_m, random_packing_m
from jdem.errors import SimulationError
from jdem.simulate.engine import run_chunk, wall_forces
from jdem.simulate.space import PeriodicBox
from jdem.simulate.walls import PlaneWall

COUNT = 200
WIDTH_M = 10e-3
INITIAL_VOLUME_FRACTION = 0.55
STEPS_PER_CHUNK = 2500
MAX_CHUNKS = 40
REST_THRESHOLD = 1e-6  # kinetic energy / (N m̄ g a0)
LOAD_TOLERANCE = 0.01
PARAMETERS = LawParameters(
    k1_N_per_m=100.0,
    k2_N_per_m=500.0,
    kc_N_per_m=100.0,
    gamma_n_kg_per_s=0.05,
    kt_N_per_m=20.0,
    gamma_t_kg_per_s=0.05,
    friction_coefficient=0.5,
)


@dataclasses.dataclass(frozen=True)
class SettledBed:
    """The bed at rest: kinetic energy over N m̄ g a0, wall load over weight, and the state."""

    chunks: int
    relative_kinetic_energy: float
    wall_load_over_weight: float
    chunk_mean_wall_force_over_weight: np.ndarray
    lowest_centre_over_radius: float
    volume_fraction: float
    contacts: int
    wall_contacts: int
    touching_the_wall: int
    scene: object
    system: object
    state: object


@pytest.fixture(scope="module")
def settled_bed() -> SettledBed:
    radius = polydisperse_radii_m(COUNT, seed=61)
    height = float(np.sum(4.0 / 3.0 * np.pi * radius**3)) / (WIDTH_M**2 * INITIAL_VOLUME_FRACTION)
    position = random_packing_m(radius, (0.0,) * 3, (WIDTH_M, WIDTH_M, height), (True, True, False), seed=62)
    space = PeriodicBox((0.0, 0.0, -1e-3), (WIDTH_M, WIDTH_M, height + 1e-3), (True, True, False))
    wall = PlaneWall((0.0, 0.0, 0.0), (0.0, 0.0, 1.0))
    scene = make_scene(space, (wall,), GRAVITY_M_PER_S2, PARAMETERS, radius, position, pair_capacity=4 * COUNT, cell_capacity=10)
    weight_N = float(np.sum(scene.mass_kg)) * -GRAVITY_M_PER_S2[2]
    energy_scale_J = COUNT * float(np.mean(scene.mass_kg)) * -GRAVITY_M_PER_S2[2] * MEAN_RADIUS_M
    system, state = scene.system, scene.initial
    for chunk in range(1, MAX_CHUNKS + 1):
        system, state, network, diagnostics = run_chunk(system, state, scene.law, scene.particles, STEPS_PER_CHUNK)
        if float(diagnostics.kinetic_energy_J) < REST_THRESHOLD * energy_scale_J:
            break
    force = wall_forces(system.walls, scene.law, scene.particles, state.motion, state.wall_history, 0.0).force_N
    z = np.asarray(state.motion.position_m)[:, 2]
    bed_height = float(np.max(z + radius))
    return SettledBed(
        chunks=chunk,
        relative_kinetic_energy=float(diagnostics.kinetic_energy_J) / energy_scale_J,
        wall_load_over_weight=float(np.sum(np.asarray(force)[:, 2])) / weight_N,
        chunk_mean_wall_force_over_weight=np.asarray(diagnostics.wall_force_N)[0] / weight_N,
        lowest_centre_over_radius=float(np.min(z / radius)),
        volume_fraction=float(np.sum(4.0 / 3.0 * np.pi * radius**3)) / (WIDTH_M**2 * bed_height),
        contacts=int(diagnostics.contact_count),
        wall_contacts=int(diagnostics.wall_contact_count),
        touching_the_wall=int(np.sum(radius - z > 0.0)),  # the plane z = 0: a − d > 0 at the last step's positions
        scene=scene,
        system=system,
        state=state,
    )


def test_bed_comes_to_rest_and_the_wall_carries_its_weight(settled_bed: SettledBed) -> None:
    """KE < 1e-6 N m̄ g a0 within 40 chunks; wall load = weight within 1 %; a packing standing on the wall:
    no sphere sank into the wall by 10 % of its radius (measured: 3.6 %), > 2 contacts per sphere."""
    assert settled_bed.relative_kinetic_energy < REST_THRESHOLD, settled_bed
    assert abs(settled_bed.wall_load_over_weight - 1.0) < LOAD_TOLERANCE, settled_bed
    assert settled_bed.lowest_centre_over_radius > 0.9, settled_bed
    assert settled_bed.contacts > 2 * COUNT, settled_bed
    assert 0.45 < settled_bed.volume_fraction < 0.7, settled_bed


def test_chunk_mean_wall_force_is_the_weight_of_the_bed_at_rest(settled_bed: SettledBed) -> None:
    """`ChunkDiagnostics.wall_force_N` (mean over the last chunk's steps) of the one wall: (0, 0, Σ m g) within 1 %."""
    force = settled_bed.chunk_mean_wall_force_over_weight
    assert force.shape == (3,)
    assert abs(force[2] - 1.0) < LOAD_TOLERANCE, force
    assert np.all(np.abs(force[:2]) < LOAD_TOLERANCE), force


def test_the_chunk_counts_the_wall_contacts_of_its_last_step_and_sees_a_nan_that_arose_in_it(settled_bed: SettledBed) -> None:
    """`wall_contact_count` and `nonfinite` are taken once, from the chunk's last state (not reduced at every step):
    the count is that of the spheres touching the wall there (brute force), and a NaN velocity of one sphere at
    the chunk's start, which makes its forces and position NaN in the steps after, is reported (and stops the chunk)."""
    assert settled_bed.wall_contacts == settled_bed.touching_the_wall > 10
    scene, system, state = settled_bed.scene, settled_bed.system, settled_bed.state
    velocity = state.motion.velocity_m_per_s.at[COUNT // 2, 0].set(np.nan)
    broken = dataclasses.replace(state, motion=dataclasses.replace(state.motion, velocity_m_per_s=velocity))
    with pytest.raises(SimulationError, match="NaN"):
        run_chunk(system, broken, scene.law, scene.particles, 50)
