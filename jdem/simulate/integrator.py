"""Time integration: velocity Verlet (kick–drift–kick) for translations and rotations.

One step of length dt:

    v ← v + a dt/2,  ω ← ω + α dt/2          (half kick with the previous accelerations)
    x ← x + v dt                             (drift)
    a, α ← forces(x, v, ω) / (m, I)          (one force evaluation, with the half-step velocities)
    v ← v + a dt/2,  ω ← ω + α dt/2          (half kick)

For position-dependent forces this is the symplectic, time-reversible,
second-order velocity Verlet scheme; velocity-dependent (viscous) forces see
the half-step velocity, as in LAMMPS/LIGGGHTS. Spheres have isotropic inertia,
so no orientation is integrated: the tangential spring ξ carries the rotational
history. Fixed particles have zero inverse mass and inertia; their prescribed
kinematics are imposed by the caller.
"""

from __future__ import annotations

from typing import Callable, TypeVar

from jax import Array

from jdem.pytree import pytree_dataclass, replace

Aux = TypeVar("Aux")


@pytree_dataclass
class Motion:
    """Kinematic state of N spheres. Shapes (N, 3), float64.

    Attributes:
        position_m: centres (m).
        velocity_m_per_s: velocities (m/s).
        angular_velocity_rad_per_s: angular velocities (rad/s).
        acceleration_m_per_s2: accelerations from the last force evaluation (m/s²).
        angular_acceleration_rad_per_s2: angular accelerations from the last force evaluation (rad/s²).
    """

    position_m: Array
    velocity_m_per_s: Array
    angular_velocity_rad_per_s: Array
    acceleration_m_per_s2: Array
    angular_acceleration_rad_per_s2: Array


def half_kick(motion: Motion, time_step_s: Array | float) -> Motion:
    half = 0.5 * time_step_s
    return replace(
        motion,
        velocity_m_per_s=motion.velocity_m_per_s + half * motion.acceleration_m_per_s2,
        angular_velocity_rad_per_s=motion.angular_velocity_rad_per_s + half * motion.angular_acceleration_rad_per_s2,
    )


def drift(motion: Motion, time_step_s: Array | float) -> Motion:
    return replace(motion, position_m=motion.position_m + time_step_s * motion.velocity_m_per_s)


def velocity_verlet_step(
    motion: Motion,
    accelerate: Callable[[Motion], tuple[Motion, Aux]],
    time_step_s: Array | float,
) -> tuple[Motion, Aux]:
    """One kick–drift–kick step.

    `accelerate(motion)` evaluates the forces at the drifted positions and
    half-step velocities and returns the motion with new accelerations (and
    with any positions or velocities it prescribes, e.g. of fixed particles or
    after a periodic wrap), plus auxiliary output (contact history, ...).
    """
    motion = drift(half_kick(motion, time_step_s), time_step_s)
    motion, aux = accelerate(motion)
    return half_kick(motion, time_step_s), aux
