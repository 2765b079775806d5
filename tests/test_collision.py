"""Pair collisions (paper Sect. 2.3, spec sections 3 and 5) against closed forms of the energy balance.

Without viscosity, each branch of the law is a linear spring, so δ_max, the
restitution and whether the pair separates follow from energy conservation on
each branch (`helpers.ElasticPlasticRebound`).
"""

from __future__ import annotations

import math

import jax
import numpy as np
import pytest
from helpers import (
    K1_N_PER_M,
    K2_N_PER_M,
    PAPER_ADHESION_RATIOS,
    PLASTIC_DEPTH_RATIO,
    ElasticPlasticRebound,
    collide,
    collision_config,
    effective_diameter_m,
    paper_collision,
    paper_law,
    reduced_mass_kg,
    stack_laws,
    unloading_stiffness,
)

from jdem.scenarios.collision import CollisionConfig, relative_normal_velocity, simulate_collision, summarize
from jdem.simulate.integrator import Motion

BELOW_LIMIT = [("sphere", 0.04), ("sphere", 0.1), ("sphere", 0.2), ("wall", 0.1), ("wall", 0.25)]


@pytest.mark.parametrize(("partner", "speed"), BELOW_LIMIT)
def test_max_overlap_without_viscosity_is_v_sqrt_m_red_over_k1(partner: str, speed: float) -> None:
    _, _, summary = paper_collision(speed, partner=partner)
    assert summary.max_overlap_m == pytest.approx(speed * math.sqrt(reduced_mass_kg(partner) / K1_N_PER_M), rel=5e-4)


@pytest.mark.parametrize(("partner", "speed"), BELOW_LIMIT)
def test_restitution_without_adhesion_and_viscosity_is_sqrt_k1_over_k_star(partner: str, speed: float) -> None:
    _, _, summary = paper_collision(speed, adhesive_over_elastic=0.0, partner=partner)
    max_overlap = speed * math.sqrt(reduced_mass_kg(partner) / K1_N_PER_M)
    limit_max_overlap = K2_N_PER_M / (K2_N_PER_M - K1_N_PER_M) * PLASTIC_DEPTH_RATIO * effective_diameter_m(partner)
    k_star = unloading_stiffness(max_overlap, limit_max_overlap)
    assert summary.restitution == pytest.approx(math.sqrt(K1_N_PER_M / k_star), rel=5e-4)


@pytest.mark.parametrize("adhesive_over_elastic", [0.0, 0.2])
def test_restitution_is_one_for_equal_stiffnesses(adhesive_over_elastic: float) -> None:
    _, _, summary = collide(collision_config(0.3), paper_law(adhesive_over_elastic, plastic_over_elastic=1.0))
    assert summary.restitution == pytest.approx(1.0, rel=1e-3)
    assert summary.max_overlap_m == pytest.approx(0.3 * math.sqrt(reduced_mass_kg("sphere") / K2_N_PER_M), rel=5e-4)


@pytest.mark.parametrize(
    ("partner", "speed", "adhesive_over_elastic"),
    [("sphere", 0.04, 0.2), ("sphere", 0.1, 0.2), ("sphere", 0.1, 0.4), ("wall", 0.1, 1.0), ("sphere", 0.4, 0.2), ("wall", 0.8, 0.4)],
)
def test_restitution_with_adhesion_matches_the_energy_balance(partner: str, speed: float, adhesive_over_elastic: float) -> None:
    rebound = ElasticPlasticRebound(speed, partner, adhesive_over_elastic * K2_N_PER_M)
    _, _, summary = paper_collision(speed, adhesive_over_elastic, partner=partner)
    assert summary.separated
    assert summary.restitution == pytest.approx(rebound.restitution, rel=2e-3)


@pytest.mark.parametrize(("partner", "speed"), [("sphere", 0.4), ("sphere", 0.7), ("wall", 0.8)])
def test_max_overlap_beyond_delta_star_follows_the_limit_branch(partner: str, speed: float) -> None:
    rebound = ElasticPlasticRebound(speed, partner, 0.2 * K2_N_PER_M)
    assert rebound.max_overlap_m > rebound.limit_max_overlap_m
    _, _, summary = paper_collision(speed, partner=partner)
    assert summary.max_overlap_m == pytest.approx(rebound.max_overlap_m, rel=5e-4)


@pytest.mark.parametrize("normal_viscosity", [0.0, 0.002])
@pytest.mark.parametrize("speed", [0.04, 0.1, 0.4])
def test_fig2_collisions_separate(normal_viscosity: float, speed: float) -> None:
    """The pair collisions of the paper's Fig. 2 (kc/k2 = 1/5) end with separation (paper Sect. 2.3)."""
    _, _, summary = paper_collision(speed, 0.2, normal_viscosity)
    assert summary.separated
    assert 0.0 < summary.restitution < 1.0


SEPARATION_SPEEDS = [0.03, 0.1, 0.2, 0.3, 0.5, 0.8]
CLEAR_MARGIN = 0.03  # cases whose outgoing energy is within 3 % of the incoming one of zero are not judged


@pytest.mark.parametrize("partner", ["sphere", "wall"])
@pytest.mark.parametrize("speed", SEPARATION_SPEEDS)
def test_separation_follows_the_energy_balance(partner: str, speed: float) -> None:
    """Separation iff the energy returned exceeds the adhesive well, k*(δ_max − δ0)² > k* kc δ0²/(k* + kc).

    The paper says that all collisions end with separation; that holds for its
    Fig. 2 speeds, but the law captures pairs at intermediate speeds for
    kc/k2 ≥ 1/10 (the "second sticking regime" of Singh, Magnanimo & Luding,
    arXiv:1503.03720). All six paper adhesions are run at once with `vmap`.
    """
    config = collision_config(speed, partner=partner, duration_collision_times=20.0)
    laws = stack_laws([paper_law(ratio) for ratio in PAPER_ADHESION_RATIOS])
    _, records = jax.vmap(simulate_collision, in_axes=(0, None))(laws, config)
    judged = 0
    for index, ratio in enumerate(PAPER_ADHESION_RATIOS):
        rebound = ElasticPlasticRebound(speed, partner, ratio * K2_N_PER_M)
        if abs(rebound.outgoing_energy_J) < CLEAR_MARGIN * rebound.kinetic_energy_J:
            continue
        summary = summarize(config, jax.tree.map(lambda leaf: leaf[index], records))
        assert summary.separated == rebound.separates, f"kc/k2 = {ratio}"
        judged += 1
    assert judged >= 4


def collision_energy_loss_J(config: CollisionConfig) -> tuple[float, float]:
    """(work of the normal contact force ∫ f_n dδ over the recorded path, loss of kinetic energy) in J.

    The work uses the trapezoidal rule on (δ_k, f_k), from the first contact at
    δ = 0 to the first step after separation.
    """
    motion, record, summary = collide(config, paper_law(0.2, config.contact.normal_viscosity_kg_per_s))
    assert summary.separated
    overlap = np.concatenate([[0.0], np.asarray(record.overlap_m)])
    force = np.concatenate([[0.0], np.asarray(record.normal_force_N)])
    end = np.flatnonzero(overlap > 0.0)[-1] + 2
    work = np.sum(0.5 * (force[1:end] + force[: end - 1]) * np.diff(overlap[:end]))
    outgoing = float(relative_normal_velocity(motion, config.partner))
    loss = 0.5 * config.reduced_mass_kg * (config.relative_speed_m_per_s**2 - outgoing**2)
    return work, loss


@pytest.mark.parametrize("speed", [0.1, 0.4])
def test_work_of_the_contact_force_equals_the_loss_of_kinetic_energy(speed: float) -> None:
    """Velocity Verlet's energy balance with viscosity: Σ f_k (δ_{k+1} − δ_{k−1})/2 is the kinetic energy lost."""
    work, loss = collision_energy_loss_J(collision_config(speed, 0.002))
    assert work == pytest.approx(loss, rel=1e-9)


def test_energy_loss_converges_to_the_closed_form_as_dt_shrinks() -> None:
    """The work done equals the loss at every dt, and the loss converges to E_in − E_out of the exact
    (continuous-time) collision about as dt² (0.4 m/s: loading, limit and adhesive branches; kc/k2 = 1/5, no viscosity)."""
    speed = 0.4
    rebound = ElasticPlasticRebound(speed, "sphere", 0.2 * K2_N_PER_M)
    exact = rebound.kinetic_energy_J - rebound.outgoing_energy_J
    collision_time = collision_config(speed).collision_time
    steps = np.array([25, 50, 100, 200, 400, 800])
    errors = []
    for count in steps:
        config = collision_config(speed, time_step_s=collision_time / count, duration_collision_times=4.0)
        work, loss = collision_energy_loss_J(config)
        assert work == pytest.approx(loss, rel=1e-9)
        errors.append(abs(loss / exact - 1.0))
    order = -np.polyfit(np.log(steps), np.log(errors), 1)[0]
    assert order > 1.5, f"errors {errors}"
    assert errors[-1] < 1e-5


def tangential_relative_velocity(motion: Motion) -> float:
    """y component of v_1 − v_2 (m/s), along the tangential part of the initial relative velocity."""
    velocity = np.asarray(motion.velocity_m_per_s)
    return float(velocity[0, 1] - velocity[1, 1])


def test_friction_slows_the_sliding_and_spins_the_spheres() -> None:
    """Oblique collision: with μ = 0 no torque acts; with μ > 0 friction opposes the sliding and spins both spheres alike."""
    config = collision_config(0.1, 0.002, impact_angle_deg=40.0)
    frictionless, _, frictionless_summary = collide(config, paper_law(0.2, 0.002, friction_coefficient=0.0))
    frictional, _, frictional_summary = collide(config, paper_law(0.2, 0.002, friction_coefficient=0.01))
    assert frictionless_summary.separated and frictional_summary.separated
    np.testing.assert_allclose(frictionless.angular_velocity_rad_per_s, 0.0, atol=1e-12)
    spin = np.asarray(frictional.angular_velocity_rad_per_s)
    assert spin[0, 2] != 0.0 and spin[0, 2] == pytest.approx(spin[1, 2], rel=1e-12)
    assert 0.0 < tangential_relative_velocity(frictional) < tangential_relative_velocity(frictionless)
