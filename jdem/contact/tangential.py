"""Tangential part: a linear spring with history, a dashpot and a Coulomb limit (spec section 4)."""

from __future__ import annotations

import jax.numpy as jnp
from jax import Array

from jdem.pytree import pytree_dataclass
from jdem.safe_math import safe_divide, safe_norm, safe_reciprocal, safe_unit


def project_to_tangent_plane(spring_m: Array, normal: Array) -> Array:
    """Remove the normal component of ξ and rescale it to its previous length.

    Shapes: spring_m (..., 3), normal (..., 3) unit vectors.
    """
    projected = spring_m - jnp.sum(spring_m * normal, axis=-1, keepdims=True) * normal
    return projected * safe_divide(safe_norm(spring_m), safe_norm(projected))[..., None]


@pytree_dataclass
class TangentialSpring:
    """Tangential spring-dashpot with a Coulomb sliding limit.

    Attributes:
        stiffness_N_per_m: kt ≥ 0.
        viscosity_kg_per_s: γt ≥ 0.
        friction_coefficient: μ ≥ 0 (static = dynamic).
    """

    stiffness_N_per_m: Array | float
    viscosity_kg_per_s: Array | float
    friction_coefficient: Array | float

    def respond(
        self,
        spring_m: Array,
        normal: Array,
        tangential_velocity_m_per_s: Array,
        friction_normal_force_N: Array,
        time_step_s: Array | float,
    ) -> tuple[Array, Array, Array]:
        """Advance ξ by one step and return (f_t (..., 3) N, new ξ (..., 3) m, sliding (...,) bool).

        `friction_normal_force_N` is the non-negative normal force that the
        Coulomb limit f_C = μ · friction_normal_force_N refers to.
        """
        kt, gamma_t = self.stiffness_N_per_m, self.viscosity_kg_per_s
        spring = project_to_tangent_plane(spring_m, normal) + tangential_velocity_m_per_s * time_step_s
        trial_force = -kt * spring - gamma_t * tangential_velocity_m_per_s
        coulomb_limit = self.friction_coefficient * friction_normal_force_N
        trial_magnitude = safe_norm(trial_force)
        sliding = trial_magnitude > coulomb_limit
        sliding_force = coulomb_limit[..., None] * safe_unit(trial_force)
        force = jnp.where(sliding[..., None], sliding_force, trial_force)
        sliding_spring = -(sliding_force + gamma_t * tangential_velocity_m_per_s) * safe_reciprocal(kt)
        spring = jnp.where(sliding[..., None], sliding_spring, spring)
        return force, spring, sliding
