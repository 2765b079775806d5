"""Conservation laws of the engine (issue 3): energy with elastic contacts, linear and angular momentum.

Energy. A dilute gas (64 polydisperse spheres, volume fraction 0.1, rms
velocity component 0.3 m/s, random spins) in a 16 mm box of six plane walls,
with an elastic contact law: k1 = k2 = 500 N/m (the `HystereticSpring` with
equal stiffnesses, so δ* = ∞ and k* = k1), kc = 0, γn = γt = 0, μ = 0. The
total energy is

    E = Σ ½ m v² + Σ ½ I ω² + Σ_pairs ½ k δ² + Σ_wall contacts ½ k δ²,

computed in numpy from the state every 100 steps (at dt = t_c/50). Over 10⁴
steps at dt = t_c/50 its error max |E − E0|/E0 must stay below 1e-4
(measured: 3.4e-5; 3.3e-5 to 5.4e-5 over five seeds).

Order. Velocity Verlet is second order, but a contact's force has a kink at
δ = 0, so every collision leaves a net energy error ∝ dt² whose sign and size
depend on where within a step the contact opens and closes. In a chaotic gas
those phases differ between runs at different dt, so max |E − E0| of a single
run is a sum of random-signed terms and its ratio between two dt is noisy
(measured apparent orders from 0.9 to 3.2). The robust measure of the same
scaling is the rms of the energy change over fixed intervals of simulated time
(the rate at which the error random-walks, plus the in-contact deviation); it is
measured for dt = t_c/25, t_c/50, t_c/100 over the same simulated time, and the
order is the least-squares slope of log(rms) against log(dt). Measured: 1.90
for this gas (1.78 to 2.13 over five seeds, where the slope of the single-run
max |E − E0| ranged from 1.61 to 2.27).

Momentum. With the full Luding law (friction, viscosity, adhesion on):
Σ m v is conserved to round-off in a periodic box without walls or gravity,
and Σ m x × v + I ω about the origin is conserved to round-off in free space.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from engine_helpers import (
    NO_GRAVITY,
    LawParameters,
    Scene,
    angular_momentum_kg_m2_per_s,
    free_space_overlaps_m,
    kinetic_energy_J,
    linear_momentum_kg_m_per_s,
    make_scene,
    plane_overlaps_m,
    polydisperse_radii_m,
    random_packing_m,
    random_velocities,
    run_chunks,
)
from jdem.simulate.space import FreeSpace, PeriodicBox
from jdem.simulate.walls import PlaneWall

# --- energy
GAS_COUNT = 64
GAS_BOX_M = 16e-3
GAS_SPEED_M_PER_S = 0.3
STIFFNESS_N_PER_M = 500.0
STEPS_PER_COLLISION = (25, 50, 100)  # dt = t_c / these
SAMPLES = 100  # energy samples over the run, at the same simulated times for every dt
STEPS_AT_T_C_OVER_50 = 10_000
ENERGY_TOLERANCE = 1e-4


@dataclasses.dataclass(frozen=True)
class EnergyRun:
    """Total energy (J) at t = 0 and after each of `SAMPLES` equal intervals; dt (s) and contacts seen."""

    time_step_s: float
    energy_J: np.ndarray
    mean_contacts: float

    @property
    def max_relative_error(self) -> float:
        return float(np.max(np.abs(self.energy_J - self.energy_J[0])) / self.energy_J[0])

    @property
    def rms_relative_change_per_interval(self) -> float:
        return float(np.sqrt(np.mean(np.diff(self.energy_J) ** 2)) / self.energy_J[0])


def _box_walls(size_m: float) -> tuple[PlaneWall, ...]:
    """Six plane walls enclosing [0, size]³, normals pointing inwards."""
    lower = [PlaneWall((0.0, 0.0, 0.0), tuple(np.eye(3)[axis])) for axis in range(3)]
    upper = [PlaneWall(tuple(size_m * np.eye(3)[axis]), tuple(-np.eye(3)[axis])) for axis in range(3)]
    return tuple(lower + upper)


def total_energy_J(scene: Scene, state) -> float:
    """Kinetic + rotational + elastic energy ½ k δ² of all pair and wall contacts (J), brute force."""
    position, radius = np.asarray(state.motion.position_m), scene.radius_m
    overlaps = [free_space_overlaps_m(position, radius)]
    overlaps += [plane_overlaps_m(position, radius, wall.point_m, wall.normal) for wall in scene.system.walls]
    elastic = 0.5 * STIFFNESS_N_PER_M * sum(float(np.sum(delta**2)) for delta in overlaps)
    return kinetic_energy_J(scene.particles, state) + elastic


def _run_gas(steps_per_collision: int) -> EnergyRun:
    radius = polydisperse_radii_m(GAS_COUNT, seed=31)
    position = random_packing_m(radius, (0.0,) * 3, (GAS_BOX_M,) * 3, (False,) * 3, seed=32)
    velocity, angular_velocity = random_velocities(GAS_COUNT, GAS_SPEED_M_PER_S, seed=33)
    scene = make_scene(
        FreeSpace((0.0,) * 3, (GAS_BOX_M,) * 3),
        _box_walls(GAS_BOX_M),
        NO_GRAVITY,
        LawParameters.elastic(STIFFNESS_N_PER_M),
        radius,
        position,
        velocity,
        angular_velocity,
        skin_m=3e-4,
        pair_capacity=2 * GAS_COUNT,  # a dilute gas has few candidates; small buffers keep the 35,000 steps fast
        cell_capacity=6,
        steps_per_collision=steps_per_collision,
    )
    energy, contacts = [total_energy_J(scene, scene.initial)], []

    def sample(system, state, network, diagnostics) -> None:
        energy.append(total_energy_J(scene, state))
        contacts.append(int(diagnostics.contact_count) + int(diagnostics.wall_contact_count))

    total_steps = STEPS_AT_T_C_OVER_50 * steps_per_collision // 50
    run_chunks(scene, SAMPLES, total_steps // SAMPLES, sample)
    return EnergyRun(scene.system.time_step_s, np.asarray(energy), float(np.mean(contacts)))


def test_energy_conserved_to_1e_4_and_error_shrinks_at_second_order() -> None:
    """At t_c/50 (10⁴ steps): max |E − E0|/E0 < 1e-4. Over t_c/25, /50, /100: slope of log(rms energy
    change per interval) against log(dt) in [1.7, 2.3]. (One test: the three runs are computed once.)"""
    runs = {steps: _run_gas(steps) for steps in STEPS_PER_COLLISION}
    assert runs[50].mean_contacts > 1.0  # a collisional gas, not free flight
    assert runs[50].max_relative_error < ENERGY_TOLERANCE, runs[50].max_relative_error
    time_steps = np.array([runs[steps].time_step_s for steps in STEPS_PER_COLLISION])
    changes = np.array([runs[steps].rms_relative_change_per_interval for steps in STEPS_PER_COLLISION])
    order = np.polyfit(np.log(time_steps), np.log(changes), 1)[0]
    assert 1.7 <= order <= 2.3, (order, changes)
    assert runs[100].max_relative_error < runs[25].max_relative_error


# --- momentum
PACKING_COUNT = 64
PACKING_BOX_M = 9.5e-3  # 3 cells of the 3.03 mm cutoff
MOMENTUM_SPEED_M_PER_S = 0.05
MOMENTUM_STEPS_PER_CHUNK = 250
MOMENTUM_CHUNKS = 8
ROUND_OFF = 1e-13  # relative to Σ m |v| (linear) or Σ (m |x × v| + I |ω|) (angular)


def _compressed_packing(periodic: tuple[bool, bool, bool], lower_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Radii and positions of a random packing (volume fraction ≈ 0.45) compressed by 3 % in radius."""
    radius = polydisperse_radii_m(PACKING_COUNT, seed=41)
    upper = lower_m + PACKING_BOX_M
    position = random_packing_m(radius, (lower_m,) * 3, (upper,) * 3, periodic, seed=42, shrink=0.03)
    return radius, position


@dataclasses.dataclass(frozen=True)
class MomentumRun:
    """A momentum (3,) at t = 0 and after each chunk, the magnitude its round-off is relative to,
    the mean number of touching pairs, and whether any tangential spring was loaded at the end."""

    initial: np.ndarray
    history: np.ndarray
    scale: float
    mean_contacts: float
    friction_engaged: bool

    @property
    def relative_error(self) -> float:
        return float(np.max(np.abs(self.history - self.initial)) / self.scale)


def _run_momentum(space, radius: np.ndarray, position: np.ndarray, measure, scale) -> MomentumRun:
    """Run the packing with random velocities and spins (no walls, no gravity, paper law), measuring
    `measure(particles, state)` after each chunk; `scale(scene, state)` sets the round-off scale."""
    velocity, angular_velocity = random_velocities(PACKING_COUNT, MOMENTUM_SPEED_M_PER_S, seed=43)
    scene = make_scene(
        space, (), NO_GRAVITY, LawParameters.paper(), radius, position, velocity, angular_velocity,
        pair_capacity=6 * PACKING_COUNT, cell_capacity=12,
    )
    values, contacts = [], []

    def sample(system, state, network, diagnostics) -> None:
        values.append(measure(scene.particles, state))
        contacts.append(int(diagnostics.contact_count))

    _, final = run_chunks(scene, MOMENTUM_CHUNKS, MOMENTUM_STEPS_PER_CHUNK, sample)
    tangential = np.abs(np.asarray(final.contacts.history.tangential_spring_m)).max()
    initial = measure(scene.particles, scene.initial)
    return MomentumRun(initial, np.asarray(values), scale(scene, scene.initial), float(np.mean(contacts)), tangential > 0.0)


def test_linear_momentum_conserved_in_periodic_box() -> None:
    """Σ m v is constant to round-off: every pair force acts equal and opposite."""
    radius, position = _compressed_packing((True, True, True), 0.0)
    space = PeriodicBox((0.0,) * 3, (PACKING_BOX_M,) * 3)

    def speed_scale(scene, state) -> float:
        return float(np.sum(scene.mass_kg * np.linalg.norm(np.asarray(state.motion.velocity_m_per_s), axis=-1)))

    run = _run_momentum(space, radius, position, linear_momentum_kg_m_per_s, speed_scale)
    assert run.mean_contacts > 50 and run.friction_engaged
    assert run.relative_error < ROUND_OFF, run.relative_error


def test_angular_momentum_conserved_in_free_space() -> None:
    """Σ m x × v + I ω about the origin is constant to round-off, friction on (torques balance the pair moments)."""
    half = 0.5 * PACKING_BOX_M
    radius, position = _compressed_packing((False, False, False), -half)
    space = FreeSpace((-2.0 * half,) * 3, (2.0 * half,) * 3)

    def moment_scale(scene, state) -> float:
        motion = state.motion
        orbital = scene.mass_kg * np.linalg.norm(np.cross(np.asarray(motion.position_m), np.asarray(motion.velocity_m_per_s)), axis=-1)
        spin = scene.inertia_kg_m2 * np.linalg.norm(np.asarray(motion.angular_velocity_rad_per_s), axis=-1)
        return float(np.sum(orbital + spin))

    run = _run_momentum(space, radius, position, angular_momentum_kg_m2_per_s, moment_scale)
    assert run.mean_contacts > 50 and run.friction_engaged
    assert run.relative_error < ROUND_OFF, run.relative_error
