"""Shared set-ups and measurements for the engine tests (SI units throughout).

- `LawParameters`: one set of contact parameters that builds both jdem's
  `ContactLaw` and the brute-force `reference_dem.ReferenceLaw`;
- `polydisperse_radii_m`, `random_packing_m`: spec §1 radii and a random
  non-overlapping (or, with `shrink`, compressed) packing made in plain numpy;
- `Scene`: a system, particles, law and initial state ready to run; `compressed_box_scene`, the
  engine tests' compressed 200-sphere box;
- `run_chunks`: chunks through `jdem.simulate.engine.run_chunk` (overflow growth included);
- measurements on a state: touching-pair history, momenta, elastic energy.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Callable

import numpy as np

from jdem.contact import HystereticSpring, LinearAdhesion, NormalDashpot, TangentialSpring
from jdem.contact.law import ContactLaw
from jdem.simulate.contact_list import ContactList, ContactListSpec
from jdem.simulate.engine import ChunkDiagnostics, ContactNetwork, SimulationState, System, initialize, run_chunk
from jdem.simulate.particles import Particles, make_particles, sample_radii_m
from jdem.simulate.space import PeriodicBox, Space
from jdem.contact.timestep import collision_time_s
from jdem.simulate.walls import PlaneWall, Wall
from reference_dem import ReferenceLaw

DENSITY_KG_PER_M3 = 2000.0  # spec §1
MEAN_RADIUS_M = 1.1e-3  # a0, spec §1
MIN_OVER_MAX_RADIUS = 0.5  # spec §1
GRAVITY_M_PER_S2 = (0.0, 0.0, -9.81)
NO_GRAVITY = (0.0, 0.0, 0.0)


@dataclasses.dataclass(frozen=True)
class LawParameters:
    """Contact parameters (spec §3-5). k1 = k2 gives a linear elastic normal spring."""

    k1_N_per_m: float
    k2_N_per_m: float
    kc_N_per_m: float
    gamma_n_kg_per_s: float
    kt_N_per_m: float
    gamma_t_kg_per_s: float
    friction_coefficient: float
    plastic_depth_ratio: float = 0.05

    @staticmethod
    def paper(kc_over_k2: float = 1.0 / 5.0) -> "LawParameters":
        """The paper's parameters (Sect. 2.2): k2 = 500 N/m, k1 = k2/5, kt = k2/25, μ = 0.01, γn = 0.002 kg/s, γt = γn/4."""
        k2, gamma_n = 500.0, 0.002
        return LawParameters(k2 / 5.0, k2, kc_over_k2 * k2, gamma_n, k2 / 25.0, gamma_n / 4.0, 0.01)

    @staticmethod
    def elastic(stiffness_N_per_m: float = 500.0) -> "LawParameters":
        """k1 = k2, kc = 0, no damping, no friction: a conservative contact."""
        return LawParameters(stiffness_N_per_m, stiffness_N_per_m, 0.0, 0.0, stiffness_N_per_m / 25.0, 0.0, 0.0)

    def jdem_law(self) -> ContactLaw:
        """jdem's `ContactLaw` (Coulomb limit against the repulsive part f_n + kc δ, the spec default)."""
        return ContactLaw(
            spring=HystereticSpring(self.k1_N_per_m, self.k2_N_per_m, self.plastic_depth_ratio),
            adhesion=LinearAdhesion(self.kc_N_per_m),
            dashpot=NormalDashpot(self.gamma_n_kg_per_s),
            tangential=TangentialSpring(self.kt_N_per_m, self.gamma_t_kg_per_s, self.friction_coefficient),
        )

    def reference_law(self) -> ReferenceLaw:
        return ReferenceLaw(
            k1_N_per_m=self.k1_N_per_m,
            k2_N_per_m=self.k2_N_per_m,
            kc_N_per_m=self.kc_N_per_m,
            plastic_depth_ratio=self.plastic_depth_ratio,
            gamma_n_kg_per_s=self.gamma_n_kg_per_s,
            kt_N_per_m=self.kt_N_per_m,
            gamma_t_kg_per_s=self.gamma_t_kg_per_s,
            friction_coefficient=self.friction_coefficient,
        )

    def collision_time_s(self, radius_m: np.ndarray) -> float:
        """t_c of the stiffest (k2), lightest pair, m_red = m_min/2 (spec §6)."""
        lightest = 4.0 / 3.0 * math.pi * float(np.min(radius_m)) ** 3 * DENSITY_KG_PER_M3
        return collision_time_s(self.k2_N_per_m, self.gamma_n_kg_per_s, 0.5 * lightest)


def polydisperse_radii_m(count: int, seed: int) -> np.ndarray:
    """Radii uniform in [a_min, a_max], mean a0 = 1.1 mm, a_min/a_max = 1/2 (spec §1)."""
    return sample_radii_m(count, MEAN_RADIUS_M, MIN_OVER_MAX_RADIUS, seed)


def random_packing_m(
    radius_m: np.ndarray,
    lower_m: tuple[float, float, float],
    upper_m: tuple[float, float, float],
    periodic: tuple[bool, bool, bool],
    seed: int,
    shrink: float = 0.0,
    tolerance: float = 1e-3,
    max_iterations: int = 5000,
) -> np.ndarray:
    """Random positions (N, 3) in the box, overlap-free for radii a (1 − shrink).

    Uniform random centres are pushed apart pair by pair (minimum image along
    the periodic axes, centres kept at least a radius inside the faces of the
    other axes) until no overlap of the shrunk spheres exceeds
    `tolerance` a_min. With `shrink` > 0 the true spheres overlap by up to
    ≈ 2 shrink a: a compressed packing. Raises `RuntimeError` if the
    volume fraction is too high to converge.
    """
    rng = np.random.default_rng(seed)
    lower, upper = np.asarray(lower_m, float), np.asarray(upper_m, float)
    periodic_axes = np.asarray(periodic, bool)
    size = upper - lower
    radius = np.asarray(radius_m, float) * (1.0 - shrink)
    low = np.where(periodic_axes, lower, lower + radius[:, None])
    high = np.where(periodic_axes, upper, upper - radius[:, None])
    position = low + rng.uniform(size=(radius.size, 3)) * (high - low)
    for _ in range(max_iterations):
        separation = position[:, None, :] - position[None, :, :]
        separation -= np.where(periodic_axes, size * np.round(separation / size), 0.0)
        distance = np.sqrt(np.sum(separation**2, axis=-1))
        np.fill_diagonal(distance, np.inf)
        overlap = np.maximum(radius[:, None] + radius[None, :] - distance, 0.0)
        if overlap.max() < tolerance * radius.min():
            return position
        position = position + 0.3 * np.sum((overlap / distance)[:, :, None] * separation, axis=1)
        position = np.where(periodic_axes, lower + np.mod(position - lower, size), np.clip(position, low, high))
    raise RuntimeError(f"random_packing_m did not converge: largest overlap {overlap.max():.3g} m")


def random_velocities(count: int, speed_m_per_s: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Gaussian velocities (N, 3) of rms component `speed_m_per_s`, and angular velocities of rms speed/a0."""
    rng = np.random.default_rng(seed)
    return speed_m_per_s * rng.normal(size=(count, 3)), speed_m_per_s / MEAN_RADIUS_M * rng.normal(size=(count, 3))


@dataclasses.dataclass(frozen=True)
class Scene:
    """Everything needed to run a simulation, and its initial state.

    Attributes:
        system, particles, law, initial: as for `jdem.simulate.engine.run_chunk`.
        parameters: the `LawParameters` the law came from.
        position_m, velocity_m_per_s, angular_velocity_rad_per_s: the initial conditions (N, 3) as given.
    """

    system: System
    particles: Particles
    law: ContactLaw
    parameters: LawParameters
    initial: SimulationState
    position_m: np.ndarray
    velocity_m_per_s: np.ndarray
    angular_velocity_rad_per_s: np.ndarray

    @property
    def radius_m(self) -> np.ndarray:
        return np.asarray(self.particles.radius_m)

    @property
    def mass_kg(self) -> np.ndarray:
        return np.asarray(self.particles.mass_kg)

    @property
    def inertia_kg_m2(self) -> np.ndarray:
        return np.asarray(self.particles.inertia_kg_m2)


def make_scene(
    space: Space,
    walls: tuple[Wall, ...],
    gravity_m_per_s2: tuple[float, float, float],
    parameters: LawParameters,
    radius_m: np.ndarray,
    position_m: np.ndarray,
    velocity_m_per_s: np.ndarray | None = None,
    angular_velocity_rad_per_s: np.ndarray | None = None,
    skin_m: float = 1e-4,
    pair_capacity: int | None = None,
    cell_capacity: int = 32,
    steps_per_collision: float = 50.0,
) -> Scene:
    """A `Scene` with dt = t_c/`steps_per_collision` and, by default, an ample pair capacity (16 N)."""
    count = radius_m.shape[0]
    velocity = np.zeros((count, 3)) if velocity_m_per_s is None else np.asarray(velocity_m_per_s, float)
    angular = np.zeros((count, 3)) if angular_velocity_rad_per_s is None else np.asarray(angular_velocity_rad_per_s, float)
    spec = ContactListSpec(
        skin_m=skin_m,
        max_radius_m=float(np.max(radius_m)),
        pair_capacity=16 * count if pair_capacity is None else pair_capacity,
        cell_capacity=cell_capacity,
    )
    dt = parameters.collision_time_s(radius_m) / steps_per_collision
    system = System(space, tuple(walls), tuple(gravity_m_per_s2), dt, spec)
    particles = make_particles(radius_m, DENSITY_KG_PER_M3)
    law = parameters.jdem_law()
    initial = initialize(system, law, particles, position_m, velocity, angular)
    return Scene(system, particles, law, parameters, initial, np.asarray(position_m, float), velocity, angular)


COMPRESSED_BOX_WIDTH_M = 10e-3  # periodic in x and y: 3 cells of the 2.98 mm cutoff
COMPRESSED_PACKING_HEIGHT_M = 25e-3
COMPRESSED_PERIODIC = (True, True, False)


def compressed_box_scene(count: int = 200, compression: float = 0.04, speed_m_per_s: float = 0.01, skin_m: float = 5e-5) -> Scene:
    """The engine tests' 200-sphere scene: a random packing compressed by `compression` (overlap-free
    for radii a (1 − compression)) in a 10 × 10 mm box periodic in x and y, random velocities and
    spins, gravity, a bottom plane wall, the paper's law with kc/k2 = 1/5."""
    radius = polydisperse_radii_m(count, seed=3)
    upper = (COMPRESSED_BOX_WIDTH_M, COMPRESSED_BOX_WIDTH_M, COMPRESSED_PACKING_HEIGHT_M)
    position = random_packing_m(radius, (0.0, 0.0, 0.0), upper, COMPRESSED_PERIODIC, seed=1, shrink=compression)
    velocity, angular_velocity = random_velocities(count, speed_m_per_s, seed=5)
    box_upper = (COMPRESSED_BOX_WIDTH_M, COMPRESSED_BOX_WIDTH_M, COMPRESSED_PACKING_HEIGHT_M + 2e-3)
    return make_scene(
        PeriodicBox((0.0, 0.0, -1e-3), box_upper, COMPRESSED_PERIODIC),
        (PlaneWall((0.0, 0.0, 0.0), (0.0, 0.0, 1.0)),),
        GRAVITY_M_PER_S2,
        LawParameters.paper(kc_over_k2=1.0 / 5.0),
        radius,
        position,
        velocity,
        angular_velocity,
        skin_m=skin_m,
    )

Observer = Callable[[System, SimulationState, ContactNetwork, ChunkDiagnostics], None]


def run_chunks(
    scene: Scene, num_chunks: int, steps_per_chunk: int, observe: Observer | None = None
) -> tuple[System, SimulationState]:
    """Run `num_chunks` chunks from the scene's initial state via `run_chunk`, calling `observe` after each."""
    system, state = scene.system, scene.initial
    for _ in range(num_chunks):
        system, state, network, diagnostics = run_chunk(system, state, scene.law, scene.particles, steps_per_chunk)
        if observe is not None:
            observe(system, state, network, diagnostics)
    return system, state


def contact_history_dict(contacts: ContactList) -> dict[tuple[int, int], tuple[float, np.ndarray]]:
    """{(i, j): (δ_max (m), ξ (3,) (m))} of the pair slots with a contact history (δ_max > 0)."""
    pairs = np.asarray(contacts.pairs)
    max_overlap = np.asarray(contacts.history.max_overlap_m)
    spring = np.asarray(contacts.history.tangential_spring_m)
    keep = np.asarray(contacts.valid) & (max_overlap > 0.0)
    return {(int(i), int(j)): (float(m), s) for (i, j), m, s in zip(pairs[keep], max_overlap[keep], spring[keep])}


def touching_pair_history(state: SimulationState) -> dict[tuple[int, int], tuple[float, np.ndarray]]:
    """`contact_history_dict` of the state's contact list: the touching pairs and their history."""
    return contact_history_dict(state.contacts)


def history_errors(
    actual: dict[tuple, tuple[float, np.ndarray]], expected: dict[tuple, tuple[float, np.ndarray]]
) -> tuple[float, float]:
    """Largest |Δδ_max| and |Δξ| over common keys, each relative to the largest |δ_max|, |ξ| of `expected`."""
    keys = sorted(expected)
    max_overlap_scale = max(abs(expected[key][0]) for key in keys)
    spring_scale = max(float(np.max(np.abs(expected[key][1]))) for key in keys)
    max_overlap_error = max(abs(actual[key][0] - expected[key][0]) for key in keys)
    spring_error = max(float(np.max(np.abs(actual[key][1] - expected[key][1]))) for key in keys)
    return max_overlap_error / max_overlap_scale, spring_error / spring_scale


def wall_history_dict(state: SimulationState, wall_index: int) -> dict[int, tuple[float, np.ndarray]]:
    """{particle: (δ_max, ξ)} of the particles with a contact history on wall `wall_index`."""
    history = state.wall_history[wall_index]
    max_overlap = np.asarray(history.max_overlap_m)
    spring = np.asarray(history.tangential_spring_m)
    return {int(i): (float(max_overlap[i]), spring[i]) for i in np.flatnonzero(max_overlap > 0.0)}


def linear_momentum_kg_m_per_s(particles: Particles, state: SimulationState) -> np.ndarray:
    """Σ m v (3,)."""
    return np.sum(np.asarray(particles.mass_kg)[:, None] * np.asarray(state.motion.velocity_m_per_s), axis=0)


def angular_momentum_kg_m2_per_s(particles: Particles, state: SimulationState) -> np.ndarray:
    """Σ m x × v + I ω about the origin (3,)."""
    mass = np.asarray(particles.mass_kg)[:, None]
    position, velocity = np.asarray(state.motion.position_m), np.asarray(state.motion.velocity_m_per_s)
    spin = np.asarray(particles.inertia_kg_m2)[:, None] * np.asarray(state.motion.angular_velocity_rad_per_s)
    return np.sum(mass * np.cross(position, velocity) + spin, axis=0)


def kinetic_energy_J(particles: Particles, state: SimulationState) -> float:
    """Translational + rotational kinetic energy (J), in numpy."""
    velocity = np.asarray(state.motion.velocity_m_per_s)
    angular = np.asarray(state.motion.angular_velocity_rad_per_s)
    translational = 0.5 * np.asarray(particles.mass_kg) * np.sum(velocity**2, axis=-1)
    rotational = 0.5 * np.asarray(particles.inertia_kg_m2) * np.sum(angular**2, axis=-1)
    return float(np.sum(translational + rotational))


def free_space_overlaps_m(position_m: np.ndarray, radius_m: np.ndarray) -> np.ndarray:
    """Overlaps δ > 0 of all touching pairs i < j in free space (brute force)."""
    separation = position_m[:, None, :] - position_m[None, :, :]
    overlap = radius_m[:, None] + radius_m[None, :] - np.sqrt(np.sum(separation**2, axis=-1))
    upper = np.triu(np.ones(overlap.shape, bool), k=1)
    return overlap[upper & (overlap > 0.0)]


def plane_overlaps_m(position_m: np.ndarray, radius_m: np.ndarray, point_m, normal) -> np.ndarray:
    """Overlaps δ > 0 of the spheres touching the plane through `point_m` with unit `normal`."""
    overlap = radius_m - (position_m - np.asarray(point_m, float)) @ np.asarray(normal, float)
    return overlap[overlap > 0.0]
