"""Pair collisions: two spheres, or a sphere and a flat wall (paper Sect. 2.3, Fig. 2).

`simulate_collision` integrates one collision with the contact law and the
velocity-Verlet integrator under `lax.scan`, and is differentiable in the
contact law (`outgoing_normal_speed` is what the gradient tests use).

Set-up: sphere 1 starts at the origin touching its partner (δ = 0) with
relative velocity v_rel at `impact_angle` to the line of centres, in the
centre-of-mass frame. The partner is sphere 2 (same radius) at +x, or a wall
(plane x = a, normal −x, at rest).
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from jdem.config import ContactConfig, ParticlesConfig, check_sphere_mass, param
from jdem.contact.geometry import contact_torque, sphere_sphere_kinematics, sphere_wall_kinematics
from jdem.contact.history import ContactHistory, NormalBranch
from jdem.contact.law import ContactLaw
from jdem.errors import ConfigError
from jdem.simulate.integrator import Motion, velocity_verlet_step
from jdem.pytree import pytree_dataclass, replace
from jdem.contact.timestep import DEFAULT_STEPS_PER_COLLISION, check_time_step, sphere_mass_kg


MAX_COLLISION_STEPS = 1_000_000  # a collision record of this many steps takes about 100 MB


@dataclasses.dataclass(frozen=True)
class CollisionConfig:
    """A pair collision; the contact law and material come from `contact` and `particles`."""

    relative_speed_m_per_s: float = param(0.4, low=0.0, low_open=True, doc="v_rel")
    impact_angle_deg: float = param(0.0, low=0.0, high=90.0, high_open=True, doc="0 = head-on")
    radius_m: float = param(1.1e-3, low=0.0, low_open=True)
    partner: str = param("sphere", choices=("sphere", "wall"))
    time_step_s: float | None = param(None, doc="default t_c/50")
    duration_collision_times: float = param(10.0, low=1.0, doc="simulated time in units of t_c")
    contact: ContactConfig = dataclasses.field(default_factory=ContactConfig)
    particles: ParticlesConfig = dataclasses.field(default_factory=ParticlesConfig)

    @property
    def mass_kg(self) -> float:
        return sphere_mass_kg(self.radius_m, self.particles.density_kg_per_m3)

    @property
    def effective_diameter_m(self) -> float:
        """d_eff of the pair (m): a for two equal spheres, 2a against a wall (spec section 2)."""
        return self.radius_m if self.partner == "sphere" else 2.0 * self.radius_m

    @property
    def reduced_mass_kg(self) -> float:
        return self.mass_kg / 2.0 if self.partner == "sphere" else self.mass_kg

    @property
    def collision_time(self) -> float:
        return self.contact.collision_time_s(self.reduced_mass_kg)

    @property
    def resolved_time_step_s(self) -> float:
        return self.time_step_s if self.time_step_s is not None else self.collision_time / DEFAULT_STEPS_PER_COLLISION

    def check(self, prefix: str = "") -> None:
        """Cross-field checks (`from_mapping` has already checked the nested sections)."""
        if self.contact.model != "luding":
            raise ConfigError("contact.model", self.contact.model, "'luding' for collisions")
        check_sphere_mass("radius_m", self.radius_m, self.radius_m, self.particles.density_kg_per_m3)
        check_time_step(self.resolved_time_step_s, self.collision_time, "time_step_s")
        steps = self.duration_collision_times * self.collision_time / self.resolved_time_step_s
        if steps > MAX_COLLISION_STEPS:  # the record holds every step
            parameter, value = (
                ("duration_collision_times", self.duration_collision_times)
                if self.time_step_s is None
                else ("time_step_s", self.time_step_s)
            )
            allowed = f"at most {MAX_COLLISION_STEPS} steps in all (duration × t_c/dt = {steps:.3g} steps)"
            raise ConfigError(parameter, value, allowed)

    @property
    def num_steps(self) -> int:
        return int(math.ceil(self.duration_collision_times * self.collision_time / self.resolved_time_step_s))


@pytree_dataclass
class CollisionRecord:
    """Per-step record of a collision, shape (steps,) unless noted."""

    time_s: Array
    overlap_m: Array
    normal_force_N: Array
    tangential_force_N: Array  # |f_t|
    branch: Array
    max_overlap_m: Array
    normal_velocity_m_per_s: Array
    tangential_velocity_m_per_s: Array  # |v_t| at the contact point


@dataclasses.dataclass(frozen=True)
class CollisionSummary:
    """What `jdem collide` prints: δ_max reached, restitution and separation."""

    max_overlap_m: float
    restitution: float  # −v_n(out)/v_n(in); nan if the pair never separated
    separated: bool
    contact_duration_s: float


def _initial_motion(config: CollisionConfig) -> Motion:
    angle = math.radians(config.impact_angle_deg)
    relative_velocity = config.relative_speed_m_per_s * np.array([math.cos(angle), math.sin(angle), 0.0])
    a = config.radius_m
    if config.partner == "sphere":
        position = np.array([[0.0, 0.0, 0.0], [2.0 * a, 0.0, 0.0]])
        velocity = np.stack([0.5 * relative_velocity, -0.5 * relative_velocity])
    else:
        position = np.zeros((1, 3))
        velocity = relative_velocity[None, :]
    zeros = np.zeros_like(position)
    return Motion(jnp.asarray(position), jnp.asarray(velocity), jnp.asarray(zeros), jnp.asarray(zeros), jnp.asarray(zeros))


def simulate_collision(
    law: ContactLaw, config: CollisionConfig, num_steps: int | None = None
) -> tuple[Motion, CollisionRecord]:
    """Integrate the collision; returns the final motion and the per-step record. Jittable in `law`."""
    num_steps = config.num_steps if num_steps is None else num_steps
    dt = config.resolved_time_step_s
    radius, mass = config.radius_m, config.mass_kg
    inertia = 0.4 * mass * radius**2
    is_pair = config.partner == "sphere"

    def contact_kinematics(motion: Motion):
        x, v, w = motion.position_m, motion.velocity_m_per_s, motion.angular_velocity_rad_per_s
        if is_pair:
            return sphere_sphere_kinematics(x[0] - x[1], radius, radius, v[0], v[1], w[0], w[1])
        wall_normal = jnp.array([-1.0, 0.0, 0.0])
        return sphere_wall_kinematics(radius - x[0, 0], wall_normal, radius, v[0], w[0], jnp.zeros(3))

    def accelerate(motion: Motion, history: ContactHistory):
        kinematics = contact_kinematics(motion)
        forces = law.evaluate(kinematics, history, dt)
        force = forces.force_on_i_N(kinematics.normal)
        torque = contact_torque(radius, kinematics.overlap_m, kinematics.normal, force)
        sign = jnp.array([1.0, -1.0])[: motion.position_m.shape[0], None]
        motion = replace(
            motion,
            acceleration_m_per_s2=sign * force / mass,
            angular_acceleration_rad_per_s2=jnp.broadcast_to(torque / inertia, motion.position_m.shape),
        )
        return motion, (kinematics, forces)

    def step(carry, step_index):
        motion, history = carry
        motion, (kinematics, forces) = velocity_verlet_step(motion, lambda m: accelerate(m, history), dt)
        record = CollisionRecord(
            time_s=(step_index + 1) * dt,
            overlap_m=kinematics.overlap_m,
            normal_force_N=forces.normal_force_N,
            tangential_force_N=jnp.linalg.norm(forces.tangential_force_N),
            branch=forces.branch,
            max_overlap_m=forces.history.max_overlap_m,
            normal_velocity_m_per_s=kinematics.normal_velocity_m_per_s,
            tangential_velocity_m_per_s=jnp.linalg.norm(kinematics.tangential_velocity_m_per_s),
        )
        return (motion, forces.history), record

    initial = (_initial_motion(config), ContactHistory.zeros())
    (motion, _), record = jax.lax.scan(step, initial, jnp.arange(num_steps))
    return motion, record


def relative_normal_velocity(motion: Motion, partner: str) -> Array:
    """v_n of the pair along x (the initial line of centres), negative when approaching."""
    v = motion.velocity_m_per_s[:, 0]
    return -(v[0] - v[1]) if partner == "sphere" else -v[0]


def outgoing_normal_speed(law: ContactLaw, config: CollisionConfig, num_steps: int | None = None) -> Array:
    """Normal relative speed after the run (m/s), positive when separating; differentiable in `law`."""
    motion, _ = simulate_collision(law, config, num_steps)
    return relative_normal_velocity(motion, config.partner)


def summarize(config: CollisionConfig, record: CollisionRecord) -> CollisionSummary:
    """δ_max, restitution and separation from a record (host-side numpy).

    δ_max is the largest overlap reached, not the history variable, which is
    capped at δ* on the limit branch.
    """
    overlap = np.asarray(record.overlap_m)
    touching = np.flatnonzero(overlap > 0.0)
    max_overlap = float(np.max(overlap))
    incoming = config.relative_speed_m_per_s * math.cos(math.radians(config.impact_angle_deg))
    if touching.size == 0:
        return CollisionSummary(max_overlap, math.nan, True, 0.0)
    last = touching[-1]
    separated = bool(last + 1 < overlap.size and overlap[last + 1] <= 0.0)
    if not separated:
        return CollisionSummary(max_overlap, math.nan, False, math.nan)
    outgoing = float(np.asarray(record.normal_velocity_m_per_s)[last + 1])
    dt = config.resolved_time_step_s
    return CollisionSummary(max_overlap, outgoing / incoming, True, float((last - touching[0] + 1) * dt))


def branch_names(branch: np.ndarray) -> list[str]:
    return [NormalBranch(int(b)).name.lower() for b in branch]

