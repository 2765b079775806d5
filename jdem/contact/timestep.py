"""Collision time and time step (spec section 6)."""

from __future__ import annotations

import math

from jdem.errors import ConfigError

DEFAULT_STEPS_PER_COLLISION = 50  # dt = t_c / 50 (MercuryDPM's rule)
MIN_STEPS_PER_COLLISION = 10  # dt > t_c / 10 is an error


def collision_time_s(stiffness_N_per_m: float, normal_viscosity_kg_per_s: float, reduced_mass_kg: float) -> float:
    """t_c = π / sqrt(k/m_red − (γn/(2 m_red))²) (s) of a linear damped oscillator.

    Raises `ConfigError` if the contact is over-damped (no collision time).
    """
    radicand = stiffness_N_per_m / reduced_mass_kg - (normal_viscosity_kg_per_s / (2.0 * reduced_mass_kg)) ** 2
    if radicand <= 0.0:
        raise ConfigError(
            "normal_viscosity_kg_per_s",
            normal_viscosity_kg_per_s,
            f"< 2 sqrt(k2 m_red) = {2.0 * math.sqrt(stiffness_N_per_m * reduced_mass_kg):.4g} (the contact is over-damped)",
        )
    collision_time = math.pi / math.sqrt(radicand)
    if not 0.0 < collision_time < math.inf:  # k/m_red overflowed (or underflowed): no usable time step
        allowed = (
            f"a stiffness with a positive finite collision time for m_red = {reduced_mass_kg:g} kg "
            f"(t_c = {collision_time:g} s)"
        )
        raise ConfigError("elastic_stiffness_N_per_m", stiffness_N_per_m, allowed)
    return collision_time


def sphere_mass_kg(radius_m: float, density_kg_per_m3: float) -> float:
    return 4.0 / 3.0 * math.pi * radius_m**3 * density_kg_per_m3


def check_time_step(time_step_s: float, collision_time: float, parameter: str = "dt") -> None:
    """Raise `ConfigError` unless 0 < dt ≤ t_c/10."""
    limit = collision_time / MIN_STEPS_PER_COLLISION
    if not (0.0 < time_step_s <= limit):
        raise ConfigError(parameter, time_step_s, f"0 < {parameter} <= t_c/10 = {limit:.4g} s (t_c = {collision_time:.4g} s)")
