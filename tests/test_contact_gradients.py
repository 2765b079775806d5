"""Gradients through the contact law and whole collisions: finite, and equal to central finite differences.

`jax.grad` with respect to a `ContactLaw` returns a `ContactLaw` of
gradients, one per parameter. The collisions chosen here keep every step on
the same branch and the same in/out-of-contact side under the finite
difference perturbation (checked), so the step-discrete quantity is smooth.
"""

from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import PAIR_LIMIT_MAX_OVERLAP_M, RADIUS_M, collision_config, paper_law

from jdem.scenarios.collision import CollisionConfig, outgoing_normal_speed, simulate_collision
from jdem.contact.geometry import sphere_sphere_kinematics
from jdem.contact.history import ContactHistory
from jdem.contact.law import ContactLaw
from jdem.pytree import replace

RELATIVE_STEP = 1e-5  # central differences: truncation ~1e-10, rounding ~1e-10 relative at this step


def set_parameter(law: ContactLaw, name: str, value: jax.Array | float) -> ContactLaw:
    """`law` with one parameter replaced; names as in the spec (k1, k2, kc, gamma_n, mu)."""
    part, field = PARAMETERS[name]
    return replace(law, **{part: replace(getattr(law, part), **{field: value})})


PARAMETERS = {
    "k1": ("spring", "plastic_stiffness_N_per_m"),
    "k2": ("spring", "elastic_stiffness_N_per_m"),
    "kc": ("adhesion", "adhesive_stiffness_N_per_m"),
    "gamma_n": ("dashpot", "viscosity_kg_per_s"),
    "mu": ("tangential", "friction_coefficient"),
}


def outgoing_tangential_velocity(law: ContactLaw, config: CollisionConfig) -> jax.Array:
    """Tangential (y) relative velocity of the centres after the run (m/s)."""
    motion, _ = simulate_collision(law, config)
    return motion.velocity_m_per_s[0, 1] - motion.velocity_m_per_s[1, 1]


def check_gradient(
    config: CollisionConfig, name: str, outgoing: Callable[[ContactLaw, CollisionConfig], jax.Array]
) -> None:
    """jax.grad of `outgoing(law, config)` with respect to parameter `name` equals a central difference."""
    law = paper_law(0.2, normal_viscosity_kg_per_s=0.002)
    value = float(getattr(getattr(law, PARAMETERS[name][0]), PARAMETERS[name][1]))

    def speed_and_branches(parameter: jax.Array) -> tuple[jax.Array, jax.Array]:
        perturbed = set_parameter(law, name, parameter)
        return outgoing(perturbed, config), simulate_collision(perturbed, config)[1].branch

    evaluate = jax.jit(jax.value_and_grad(speed_and_branches, has_aux=True))  # one compilation for all three points
    (_, branches), gradient = evaluate(value)
    step = RELATIVE_STEP * value
    (upper, upper_branches), _ = evaluate(value + step)
    (lower, lower_branches), _ = evaluate(value - step)
    np.testing.assert_array_equal(upper_branches, branches)  # the same branch (and contact) at every step
    np.testing.assert_array_equal(lower_branches, branches)
    finite_difference = (float(upper) - float(lower)) / (2.0 * step)
    assert np.isfinite(float(gradient)) and float(gradient) != 0.0
    assert float(gradient) == pytest.approx(finite_difference, rel=1e-5)


@pytest.mark.parametrize("name", ["k1", "k2", "kc", "gamma_n"])
def test_gradient_of_the_outgoing_normal_speed(name: str) -> None:
    check_gradient(collision_config(0.1, 0.002), name, outgoing_normal_speed)


def test_gradient_of_the_outgoing_tangential_velocity_with_respect_to_mu() -> None:
    check_gradient(collision_config(0.1, 0.002, impact_angle_deg=45.0), "mu", outgoing_tangential_velocity)


def total_response(law: ContactLaw, separation_m: jax.Array, velocity_i: jax.Array, spring_m: jax.Array) -> jax.Array:
    """A scalar touching every output of one contact evaluation (force, history), for gradient checks."""
    kinematics = sphere_sphere_kinematics(
        separation_m, RADIUS_M, RADIUS_M, velocity_i, jnp.zeros(3), jnp.array([0.0, 0.0, 30.0]), jnp.zeros(3)
    )
    history = ContactHistory(max_overlap_m=jnp.asarray(0.0), tangential_spring_m=spring_m)
    forces = law.evaluate(kinematics, history, 1e-6)
    return (
        jnp.sum(forces.force_on_i_N(kinematics.normal))
        + 1e3 * forces.history.max_overlap_m
        + 1e3 * jnp.sum(forces.history.tangential_spring_m)
    )


response_gradients = jax.jit(jax.grad(total_response, argnums=(0, 1, 2, 3)))

SEPARATIONS = {
    "contact onset, delta = 0": np.array([2.0 * RADIUS_M, 0.0, 0.0]),
    "zero separation, x_i = x_j": np.zeros(3),
}
VELOCITIES = {"at rest": np.zeros(3), "moving": np.array([-0.1, 0.05, 0.02])}
SPRINGS = {"no spring": np.zeros(3), "loaded spring": np.array([0.0, 1e-6, -2e-6])}


@pytest.mark.parametrize("separation", list(SEPARATIONS))
@pytest.mark.parametrize("velocity", list(VELOCITIES))
@pytest.mark.parametrize("spring", list(SPRINGS))
def test_no_gradient_is_nan_at_degenerate_contacts(separation: str, velocity: str, spring: str) -> None:
    gradients = response_gradients(
        paper_law(0.2, normal_viscosity_kg_per_s=0.002), jnp.asarray(SEPARATIONS[separation]), jnp.asarray(VELOCITIES[velocity]), jnp.asarray(SPRINGS[spring])
    )
    for leaf in jax.tree.leaves(gradients):
        assert np.all(np.isfinite(np.asarray(leaf)))


def test_gradient_of_the_force_inside_a_contact_matches_finite_differences() -> None:
    """d f / d x at a generic contact, so that the degenerate cases above are not finite by being constant."""
    law = paper_law(0.2, normal_viscosity_kg_per_s=0.002)
    spring, velocity = jnp.asarray(SPRINGS["loaded spring"]), jnp.asarray(VELOCITIES["moving"])
    separation = np.array([2.0 * RADIUS_M - 0.5 * PAIR_LIMIT_MAX_OVERLAP_M, 0.0, 0.0])
    response: Callable[[jax.Array], jax.Array] = jax.jit(lambda x: total_response(law, x, velocity, spring))
    gradient = np.asarray(jax.grad(response)(jnp.asarray(separation)))
    step = 1e-10
    for axis in range(3):
        offset = np.zeros(3)
        offset[axis] = step
        finite_difference = (float(response(separation + offset)) - float(response(separation - offset))) / (2.0 * step)
        assert gradient[axis] == pytest.approx(finite_difference, rel=1e-5, abs=1e-9 * np.max(np.abs(gradient)))


def test_with_adhesion_and_friction_replaces_only_kc_and_mu():
    from jdem.contact.law import luding_law

    law = luding_law(adhesive_over_elastic=0.2, friction_coefficient=0.01)
    changed = law.with_adhesion_and_friction(123.0, 0.4)
    assert float(changed.adhesion.adhesive_stiffness_N_per_m) == 123.0
    assert float(changed.tangential.friction_coefficient) == 0.4
    assert changed.spring == law.spring and changed.dashpot == law.dashpot
    assert changed.tangential.stiffness_N_per_m == law.tangential.stiffness_N_per_m
    assert changed.coulomb_reference == law.coulomb_reference
