"""Sphere–sphere contacts in one call: kinematics, contact law and torques of a batch of pair slots.

`sphere_pair_response` composes the parts in JAX: `jdem.contact.geometry.sphere_sphere_kinematics`,
`ContactLaw.evaluate` and `contact_torque` for both particles. It is the definition of what a pair
slot does in a step; `jdem.simulate.pair_pass` evaluates it for the engine, in JAX or in the native
kernel that repeats it, and is tested against it.

Shapes: C pair slots, any leading batch axes `...` on every field.
"""

from __future__ import annotations

from jax import Array

from jdem.contact.geometry import contact_torque, sphere_sphere_kinematics
from jdem.contact.history import ContactHistory
from jdem.contact.law import ContactLaw
from jdem.pytree import pytree_dataclass


@pytree_dataclass
class PairSlots:
    """What the pair slots need from the particles, with j seen from i (its image and frame).

    Attributes:
        separation_m: x_i − x_j (m), (C, 3), j's nearest image.
        radius_i_m, radius_j_m: a_i, a_j (m), (C,).
        velocity_i_m_per_s, velocity_j_m_per_s: (m/s), (C, 3), both in i's frame.
        angular_velocity_i_rad_per_s, angular_velocity_j_rad_per_s: (rad/s), (C, 3), both in i's frame.
        active: the slot holds a pair, (C,) bool (an empty slot has no overlap).
        history: the slots' `ContactHistory`, (C,) and (C, 3).
    """

    separation_m: Array
    radius_i_m: Array
    radius_j_m: Array
    velocity_i_m_per_s: Array
    velocity_j_m_per_s: Array
    angular_velocity_i_rad_per_s: Array
    angular_velocity_j_rad_per_s: Array
    active: Array
    history: ContactHistory


@pytree_dataclass
class PairResponse:
    """Forces of the pair slots after one step (all zero where not touching).

    Attributes:
        force_on_i_N: F = f_n n + f_t on particle i (N), (C, 3); j receives −F.
        torque_on_i_Nm, torque_on_j_Nm: the contact torques about each centre (N m), (C, 3), in i's frame.
        overlap_m: δ (m), (C,), −1 for an empty slot.
        normal_force_N: f_n (N), (C,).
        tangential_force_N: f_t on i (N), (C, 3).
        history: the updated `ContactHistory`.
        branch: `NormalBranch` code, (C,) int8.
    """

    force_on_i_N: Array
    torque_on_i_Nm: Array
    torque_on_j_Nm: Array
    overlap_m: Array
    normal_force_N: Array
    tangential_force_N: Array
    history: ContactHistory
    branch: Array


def sphere_pair_response(law: ContactLaw, slots: PairSlots, time_step_s: Array | float) -> PairResponse:
    """The pair slots' response after one step of `time_step_s` (s), composed from the contact parts."""
    kinematics = sphere_sphere_kinematics(
        slots.separation_m,
        slots.radius_i_m,
        slots.radius_j_m,
        slots.velocity_i_m_per_s,
        slots.velocity_j_m_per_s,
        slots.angular_velocity_i_rad_per_s,
        slots.angular_velocity_j_rad_per_s,
    ).only_where(slots.active)
    forces = law.evaluate(kinematics, slots.history, time_step_s)
    force_i = forces.force_on_i_N(kinematics.normal)
    return PairResponse(
        force_on_i_N=force_i,
        torque_on_i_Nm=contact_torque(slots.radius_i_m, kinematics.overlap_m, kinematics.normal, force_i),
        torque_on_j_Nm=contact_torque(slots.radius_j_m, kinematics.overlap_m, kinematics.normal, force_i),
        overlap_m=kinematics.overlap_m,
        normal_force_N=forces.normal_force_N,
        tangential_force_N=forces.tangential_force_N,
        history=forces.history,
        branch=forces.branch,
    )
