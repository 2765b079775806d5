"""The calibration objective: parameter transforms and the misfit of a window's locus to a target.

Pure jax.numpy, jittable, vmappable and differentiable; no files, no host round trip. The
target enters as a `TargetCurve` (its points sorted by pressure, a pytree of arrays), which may
be an argument of a compiled program: one program then serves every target of as many points
(`calibration.optimizer` compiles its differentiated window so). A `Target` is accepted too
and sorted on the host.

**Parameters.** The optimiser works on z = (log kc/k2, logit μ) ∈ R², so that every step gives
kc/k2 > 0 and μ ∈ (0, 1) (`to_unconstrained`, `from_unconstrained`). kc/k2 = 0 (no adhesion)
has no logarithm: `to_unconstrained` floors kc/k2 at `KC_OVER_K2_FLOOR` = 1e-4, i.e. an
adhesive spring 10⁴ times softer than the elastic one, whose pull-off force is negligible
against the contact forces at the locus's pressures; `from_unconstrained` gives exp(z₀) > 0,
which the optimiser may drive below the floor towards 0. μ is clipped into
[`MU_EPSILON`, 1 − `MU_EPSILON`] before the logit. (No value checks: these functions may be
traced; the caller validates the start values on the host.)

**Misfit.** Per bin b of the window's locus (`jdem.analysis.locus.LocusBins`, fixed shape (B,)):

    r_b = (|τ_b| − τ_target(p_b)) / σ_b,      misfit = Σ_b w_b r_b² / Σ_b w_b,

with τ_target the target's |τ| interpolated linearly in its pressure (`jnp.interp`, the target
sorted by pressure), σ_b the target's standard deviation interpolated the same way where the
target gives one, else the scale `scale_Pa`, and w_b = the bin's weight (1 on the locus) times
1 where p_b lies inside the target's pressure range (no extrapolation). The pressure the target
states is compared with the bins' mean stress p as it stands: a target whose
`pressure_kind` is "normal" must be accepted or converted by the caller first (see
`calibration.targets`).
The interpolant goes through every target point: a target of scattered points at close
pressures (the CSV of `jdem locus` on a noisy run) gives a jagged τ_target and a noisy slope in
the gradient through p_b; averaging such a target in pressure bins first is left to the caller.

Why per-bin |τ| against the interpolated target rather than matching the coefficients of Eq. 5
(μ*, c2 at fixed p_f): the coefficients are an ill-conditioned summary of the locus — c2 and
μ* trade off against each other along a valley of near-equal fits (a steeper locus with less
cohesion fits the same points almost as well), so a misfit in coefficient space is flat in one
direction and its gradient noisy, and it throws away where along the locus the points lie and
how many there are. The bins use all of the window's information, every bin counted once; the
weights carry the selection (occupied, γ̇ ≥ γ̇_c, inside the target's range) at a fixed shape,
and `residuals` gives the per-bin vector whose Jacobian makes a Gauss–Newton uncertainty.

**NaN-free.** Bins off the locus (weight 0, possibly with NaN or meaningless p and τ) are
replaced by finite dummies before any arithmetic (the double-`where` of `jdem.safe_math`), and
the mean divides by the count with `safe_divide`: with no usable bin the misfit is 0, its
count 0 and its gradient 0 (not NaN). The caller must look at the count: a zero misfit with
zero bins means no information, not a perfect fit.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from jdem.analysis.locus import LocusBins
from jdem.errors import ConfigError
from jdem.pytree import pytree_dataclass
from jdem.safe_math import safe_divide

from calibration.targets import Target

KC_OVER_K2_FLOOR = 1.0e-4
MU_EPSILON = 1.0e-6


def to_unconstrained(kc_over_k2: Array | float, mu: Array | float) -> Array:
    """z = (log max(kc/k2, floor), logit μ) stacked on a last axis of 2 (μ clipped into (0, 1))."""
    kc = jnp.maximum(jnp.asarray(kc_over_k2, dtype=float), KC_OVER_K2_FLOOR)
    friction = jnp.clip(jnp.asarray(mu, dtype=float), MU_EPSILON, 1.0 - MU_EPSILON)
    return jnp.stack([jnp.log(kc), jnp.log(friction) - jnp.log1p(-friction)], axis=-1)


def from_unconstrained(z: Array) -> tuple[Array, Array]:
    """(kc/k2, μ) = (exp z₀, sigmoid z₁) of z (..., 2)."""
    z = jnp.asarray(z)
    return jnp.exp(z[..., 0]), jax.nn.sigmoid(z[..., 1])


@pytree_dataclass
class TargetCurve:
    """A target's points sorted by pressure (stable), as the objective interpolates them; arrays (P,).

    Attributes:
        pressure_Pa: p of the points, non-decreasing (Pa).
        shear_stress_Pa: their |τ| (Pa).
        sd_Pa: their standard deviations (Pa), or None where the target has none.
    """

    pressure_Pa: Array
    shear_stress_Pa: Array
    sd_Pa: Array | None

    @property
    def count(self) -> int:
        """P."""
        return int(self.pressure_Pa.shape[0])


def target_curve(target: Target) -> TargetCurve:
    """The `TargetCurve` of `target` (sorted on the host)."""
    order = np.argsort(target.pressure_Pa, kind="stable")
    return TargetCurve(
        pressure_Pa=jnp.asarray(target.pressure_Pa[order]),
        shear_stress_Pa=jnp.asarray(np.abs(target.shear_stress_Pa[order])),
        sd_Pa=None if target.shear_stress_sd_Pa is None else jnp.asarray(target.shear_stress_sd_Pa[order]),
    )


def _as_curve(target: Target | TargetCurve) -> TargetCurve:
    """`target` as a `TargetCurve` (a `Target` sorted on the host)."""
    return target if isinstance(target, TargetCurve) else target_curve(target)


def _safe_pressure(target_pressure: Array, pressure_Pa: Array) -> tuple[Array, Array]:
    """(pressure with non-finite entries replaced by the target's smallest, mask of finite ones)."""
    finite = jnp.isfinite(pressure_Pa)
    return jnp.where(finite, pressure_Pa, target_pressure[0]), finite


def target_shear_at(target: Target | TargetCurve, pressure_Pa: Array) -> tuple[Array, Array]:
    """The target's |τ| interpolated linearly at `pressure_Pa` (Pa), and where that is inside its range.

    Returns:
        shear (B,): |τ_target|(p) (Pa), clamped to the end values outside the range.
        inside (B,): float 1.0 where min p_target <= p <= max p_target (and p finite), else 0.0.
    """
    curve = _as_curve(target)
    xp, fp = curve.pressure_Pa, curve.shear_stress_Pa
    pressure, finite = _safe_pressure(xp, jnp.asarray(pressure_Pa))
    inside = finite & (pressure >= xp[0]) & (pressure <= xp[-1])
    return jnp.interp(pressure, xp, fp), jax.lax.stop_gradient(inside.astype(pressure.dtype))


def _check_scale(curve: TargetCurve, scale_Pa: Array | float | None) -> None:
    if curve.count < 1:
        raise ConfigError("target", "no points", "a target with at least one point")
    if scale_Pa is None and curve.sd_Pa is None:
        raise ConfigError("scale_Pa", None, "a stress scale > 0 (Pa) for a target without shear_stress_sd")
    if isinstance(scale_Pa, (int, float)) and not (np.isfinite(scale_Pa) and scale_Pa > 0.0):
        raise ConfigError("scale_Pa", scale_Pa, "a finite stress scale > 0 (Pa)")


def _weights_and_standardised(bins: LocusBins, target: Target | TargetCurve, scale_Pa: Array | float | None) -> tuple[Array, Array]:
    """(w_b, r_b) of every bin, both finite everywhere; r_b is 0 where w_b is 0."""
    curve = _as_curve(target)
    _check_scale(curve, scale_Pa)
    xp, fp, sd = curve.pressure_Pa, curve.shear_stress_Pa, curve.sd_Pa
    pressure, finite_p = _safe_pressure(xp, bins.pressure_Pa)
    shear_raw = bins.shear_stress_Pa
    finite = finite_p & jnp.isfinite(shear_raw) & jnp.isfinite(bins.weight)
    inside = finite & (pressure >= xp[0]) & (pressure <= xp[-1])
    weight = jax.lax.stop_gradient(jnp.where(inside, bins.weight, 0.0))
    used = weight > 0.0
    pressure = jnp.where(used, pressure, xp[0])
    shear = jnp.abs(jnp.where(used, shear_raw, fp[0]))
    expected = jnp.interp(pressure, xp, fp)
    sigma = jnp.interp(pressure, xp, sd) if sd is not None else jnp.broadcast_to(jnp.asarray(scale_Pa, dtype=pressure.dtype), pressure.shape)
    standardised = jnp.where(used, safe_divide(shear - expected, sigma), 0.0)
    return weight, standardised


def residuals(bins: LocusBins, target: Target | TargetCurve, scale_Pa: Array | float | None = None) -> Array:
    """(B,) √w_b r_b: the weighted standardised residual of every bin, 0 off the locus or outside the target.

    Σ residuals² is the χ² of the window (with the target's sd) and `locus_misfit` is
    Σ residuals² / count; the Jacobian of this vector with respect to z gives the Gauss–Newton
    covariance (JᵀJ)⁻¹ (scaled by the misfit where σ_b is `scale_Pa` and not a measured sd).
    """
    weight, standardised = _weights_and_standardised(bins, target, scale_Pa)
    used = weight > 0.0
    root = jnp.where(used, jnp.sqrt(jnp.where(used, weight, 1.0)), 0.0)
    return root * standardised


def bin_weights(bins: LocusBins, target: Target | TargetCurve, scale_Pa: Array | float | None = None) -> Array:
    """(B,) w_b: the bin's locus weight where its p lies inside the target's range, else 0 (no gradient)."""
    return _weights_and_standardised(bins, target, scale_Pa)[0]


def locus_misfit(bins: LocusBins, target: Target | TargetCurve, scale_Pa: Array | float | None = None) -> tuple[Array, Array]:
    """(misfit, count): the weighted mean of r_b² over the usable bins, and Σ w_b (see the module docstring).

    Args:
        bins: the window's `LocusBins` (B,).
        target: the target in the model's units (Pa; `calibration.units.scaled`), or its `TargetCurve`.
        scale_Pa: σ_b where the target has no standard deviation (Pa), e.g. `default_scale_Pa(target)`;
            ignored where it has one.

    Returns:
        misfit: () Σ w r² / Σ w, 0 where no bin is usable (with a zero gradient).
        count: () Σ w, the number of usable bins (no gradient).
    """
    weight, standardised = _weights_and_standardised(bins, target, scale_Pa)
    count = jnp.sum(weight)
    return safe_divide(jnp.sum(weight * standardised**2), count), count


RELATIVE_FLOOR = 0.1


def with_relative_uncertainty(target: Target, floor: float = RELATIVE_FLOOR) -> Target:
    """A target without standard deviations given the assumed s_i = |τ_i| + floor × mean |τ| (Pa).

    With it the misfit weighs relative deviations, so that the low-pressure end of a locus, where
    cohesion shows and |τ| is small, counts as much as the high-pressure end, where friction shows;
    the floor keeps points near τ = 0 from dominating. The step is recorded in `Target.scalings`
    (an assumed uncertainty, not a measured one: the covariance is then scaled by the misfit).
    """
    if target.shear_stress_sd_Pa is not None:
        raise ConfigError("target", "has standard deviations", "a target without shear_stress_sd")
    shear = np.abs(target.shear_stress_Pa)
    sd = shear + floor * default_scale_Pa(target)
    step = f"no standard deviations: relative weights, s = |τ| + {floor:g} × mean |τ| = |τ| + {floor * default_scale_Pa(target):.4g} Pa (assumed)"
    return dataclasses.replace(target, shear_stress_sd_Pa=sd, scalings=(*target.scalings, step))


def default_scale_Pa(target: Target) -> float:
    """A stress scale for a target without standard deviations: the mean |τ| of its points (Pa).

    With it, the misfit is the mean squared relative deviation from the target's typical shear stress.
    """
    scale = float(np.mean(np.abs(target.shear_stress_Pa)))
    if not (np.isfinite(scale) and scale > 0.0):
        raise ConfigError("target shear stress", scale, "a mean |τ| > 0 (Pa) to scale the misfit")
    return scale
