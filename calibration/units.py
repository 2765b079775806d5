"""From a tester's units to the model's: a stress scale that keeps the dimensionless groups.

A ring shear tester measures kPa on µm powders; the model's stresses are tens to hundreds of Pa
on mm grains. The contact model (jdem.contact.law: linear springs k1, k2, kc in N/m, friction
μ) has no stress of its own, so its locus is a function of dimensionless groups only, and a
target maps to the model by the stress scale that keeps them:

- kc/k2, k1/k2, μ: dimensionless already; unchanged by the mapping (they are what is fitted).
- σ a / k2: a contact's force scale is the spring force k2 δ with an overlap δ that is a
  fraction of the radius a (δ/a is what the stress sets), so F ~ k2 a; a stress is a force per
  area, σ ~ F / a² ~ k2 / a; hence σ a / k2 is dimensionless ([Pa · m / (N/m)] = [N/m² · m² / N]
  = 1): it is the typical relative overlap δ/a at that stress.

A point measured at σ_phys on particles of radius a_phys with contact stiffness k2_phys is the
point of the model (a_model, k2_model) at

    σ_model = σ_phys × (a_phys / a_model) × (k2_model / k2_phys),

for pressures, shear stresses and their standard deviations alike (one factor: the locus's
shape in σ a / k2 is kept, and τ/p is unchanged). `StressScaling.from_particles` builds that
factor; `from_factor` takes a stress scale the user knows (e.g. from spec §5's unit system
m_u, x_u, t_u, where a stress is m_u / (x_u t_u²)); `identity` is a target in the model's own
units, which needs no option. Nothing is rescaled silently: a `Target` carries the description
of every scaling applied (`Target.scalings`) and the caller prints and records it.

What this does not keep: groups that involve the mass or time (the inertial number
γ̇ d √(ρ/p), gravity ρ g a / σ, the restitution set by the damping) are not matched by a stress
scale; the mapping assumes the quasi-static regime of the termination locus, where they do not
matter (a small inertial number in both the test and the model).

This module imports no JAX.
"""

from __future__ import annotations

import dataclasses
import math

from jdem.errors import ConfigError

from calibration.targets import Target
from calibration.tester_targets import AnyTarget


def _positive(name: str, value: float, unit: str) -> float:
    try:
        number = float(value)
    except (TypeError, ValueError):
        raise ConfigError(name, value, f"a finite number > 0 ({unit})") from None
    if not (math.isfinite(number) and number > 0.0):
        raise ConfigError(name, value, f"a finite number > 0 ({unit})")
    return number


@dataclasses.dataclass(frozen=True)
class StressScaling:
    """σ_model = factor × σ_target, with what was done in words and the inputs it came from.

    Attributes:
        factor: the stress scale factor (dimensionless), finite and > 0.
        description: one line saying what was done (printed by the caller and recorded in its output).
        inputs: (name, value) of the numbers the factor came from, for the output's record.
    """

    factor: float
    description: str
    inputs: tuple[tuple[str, float], ...] = ()

    def __post_init__(self) -> None:
        object.__setattr__(self, "factor", _positive("stress scale factor", self.factor, "dimensionless"))

    @classmethod
    def identity(cls) -> StressScaling:
        """The target is in the model's units: nothing is scaled."""
        return cls(1.0, "target in the model's units: not scaled")

    @classmethod
    def from_factor(cls, factor: float) -> StressScaling:
        """A stress scale given by the user: σ_model = factor × σ_target."""
        value = _positive("stress scale factor", factor, "dimensionless")
        return cls(value, f"stresses multiplied by the given scale factor {value:.6g}", (("factor", value),))

    @classmethod
    def from_particles(
        cls,
        radius_phys_m: float,
        stiffness_phys_N_per_m: float,
        radius_model_m: float,
        stiffness_model_N_per_m: float,
    ) -> StressScaling:
        """The scale that keeps σ a / k2: factor = (a_phys / a_model) × (k2_model / k2_phys).

        Args:
            radius_phys_m: the tested particles' radius a_phys (m).
            stiffness_phys_N_per_m: their contact stiffness k2_phys (N/m).
            radius_model_m: the model's particle radius a_model (m).
            stiffness_model_N_per_m: the model's k2 (N/m).
        """
        a_phys = _positive("radius_phys_m", radius_phys_m, "m")
        k_phys = _positive("stiffness_phys_N_per_m", stiffness_phys_N_per_m, "N/m")
        a_model = _positive("radius_model_m", radius_model_m, "m")
        k_model = _positive("stiffness_model_N_per_m", stiffness_model_N_per_m, "N/m")
        factor = (a_phys / a_model) * (k_model / k_phys)
        text = (
            f"stresses multiplied by {factor:.6g} = (a_phys {a_phys:.6g} m / a_model {a_model:.6g} m)"
            f" x (k2_model {k_model:.6g} N/m / k2_phys {k_phys:.6g} N/m), keeping stress x radius / k2"
        )
        inputs = (
            ("radius_phys_m", a_phys),
            ("stiffness_phys_N_per_m", k_phys),
            ("radius_model_m", a_model),
            ("stiffness_model_N_per_m", k_model),
        )
        return cls(factor, text, inputs)

    def inverse(self) -> StressScaling:
        """The scaling back (factor 1 / factor)."""
        return StressScaling(1.0 / self.factor, f"undo: stresses multiplied by {1.0 / self.factor:.6g}", self.inputs)


def scaled(target: AnyTarget, scaling: StressScaling) -> AnyTarget:
    """`target` with pressures, shear stresses and their standard deviations multiplied by `scaling.factor` (a tester
    target's every stress, `calibration.tester_targets`; its bulk density as it is).

    The scaling's description is appended to the target's `scalings` (the identity appends nothing).
    """
    if scaling.factor == 1.0 and not scaling.inputs:
        return target
    factor = scaling.factor
    if not isinstance(target, Target):
        return target.scaled_by(factor, scaling.description)
    return dataclasses.replace(
        target,
        pressure_Pa=target.pressure_Pa * factor,
        shear_stress_Pa=target.shear_stress_Pa * factor,
        shear_stress_sd_Pa=None if target.shear_stress_sd_Pa is None else target.shear_stress_sd_Pa * factor,
        scalings=(*target.scalings, scaling.description),
    )
