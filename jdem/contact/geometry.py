"""Contact geometry (spec section 2): from particle states to `ContactKinematics`, and back to torques.

All functions take batches of contacts (leading axes `...`) and are pure.
The separation vector is supplied by the caller, so that periodic images and
rotated sector images are handled by the space (`jdem.simulate.space`), not here.
"""

from __future__ import annotations

import jax.numpy as jnp
from jax import Array

from jdem.contact.history import ContactKinematics
from jdem.safe_math import safe_norm, safe_unit


def sphere_sphere_kinematics(
    separation_m: Array,
    radius_i_m: Array,
    radius_j_m: Array,
    velocity_i: Array,
    velocity_j: Array,
    angular_velocity_i: Array,
    angular_velocity_j: Array,
) -> ContactKinematics:
    """Kinematics of sphere i against sphere j.

    Args:
        separation_m: x_i − x_j (m), shape (..., 3) (the image of j nearest to i).
        radius_i_m: a_i (m), shape (...,).
        radius_j_m: a_j (m), shape (...,).
        velocity_i: (m/s), shape (..., 3), in i's frame.
        velocity_j: (m/s), shape (..., 3), in i's frame.
        angular_velocity_i: (rad/s), shape (..., 3), in i's frame.
        angular_velocity_j: (rad/s), shape (..., 3), in i's frame.
    """
    distance = safe_norm(separation_m)
    normal = safe_unit(separation_m)
    overlap = radius_i_m + radius_j_m - distance
    effective_diameter = 2.0 * radius_i_m * radius_j_m / (radius_i_m + radius_j_m)
    lever_i = (radius_i_m - 0.5 * overlap)[..., None]
    lever_j = (radius_j_m - 0.5 * overlap)[..., None]
    relative_velocity = (
        velocity_i
        - velocity_j
        - lever_i * jnp.cross(angular_velocity_i, normal)
        - lever_j * jnp.cross(angular_velocity_j, normal)
    )
    return _split_velocity(overlap, normal, effective_diameter, relative_velocity)


def sphere_wall_kinematics(
    distance_to_wall_m: Array,
    wall_normal: Array,
    radius_m: Array,
    velocity: Array,
    angular_velocity: Array,
    wall_velocity_at_contact: Array,
) -> ContactKinematics:
    """Kinematics of a sphere against a wall.

    Args:
        distance_to_wall_m: distance from the centre to the wall surface (m), shape (...,).
        wall_normal: the wall's unit normal at the closest point, pointing towards the sphere, (..., 3).
        radius_m: a_i (m), shape (...,).
        velocity: the sphere's velocity (m/s), shape (..., 3).
        angular_velocity: the sphere's angular velocity (rad/s), shape (..., 3).
        wall_velocity_at_contact: the wall's surface velocity at the contact point (m/s), (..., 3).
    """
    overlap = radius_m - distance_to_wall_m
    lever = (radius_m - 0.5 * overlap)[..., None]
    relative_velocity = velocity - lever * jnp.cross(angular_velocity, wall_normal) - wall_velocity_at_contact
    return _split_velocity(overlap, wall_normal, 2.0 * radius_m, relative_velocity)


def _split_velocity(overlap: Array, normal: Array, effective_diameter: Array, velocity: Array) -> ContactKinematics:
    normal_velocity = jnp.sum(velocity * normal, axis=-1)
    return ContactKinematics(
        overlap_m=overlap,
        normal=normal,
        effective_diameter_m=effective_diameter,
        normal_velocity_m_per_s=normal_velocity,
        tangential_velocity_m_per_s=velocity - normal_velocity[..., None] * normal,
    )


def contact_torque(radius_m: Array, overlap_m: Array, normal: Array, force_on_i_N: Array) -> Array:
    """Torque (N m) about a particle's centre of a force applied at the contact point.

    For particle i, pass (a_i, δ, n, F); for particle j, pass (a_j, δ, n, F) as
    well: the lever of j is +(a_j − δ/2) n and it receives −F, which gives the
    same expression −(a − δ/2) n × F. Shapes: (...,), (...,), (..., 3), (..., 3).
    """
    return -(radius_m - 0.5 * overlap_m)[..., None] * jnp.cross(normal, force_on_i_N)


def axial_moment_Nm(position_m: Array, force_N: Array, torque_Nm: Array) -> Array:
    """z component of the moment about the z axis of forces (N, 3) acting on particles at `position_m`
    with contact torques `torque_Nm` about their centres: (x × F)_z + T_z, shape (N,) (N m)."""
    return position_m[:, 0] * force_N[:, 1] - position_m[:, 1] * force_N[:, 0] + torque_Nm[:, 2]
