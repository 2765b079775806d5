"""The ring shear tester's yield locus and its Mohr circles (spec section 10; ASTM D6773, Jenike's ASTM D6128).

A tester reports, for each point of a yield locus, the steady pre-shear (σ_pre, τ_pre) at the consolidation
stress and the peak (σ_sh, τ_sh) on shearing to failure at σ_sh < σ_pre (`YieldPoint`). From them:

- `fit_linear_yield_locus`: the linearized yield locus τ = σ tan φ_lin + τ_c through the points
  (σ_sh, τ_sh), by least squares (weighted by the points' errors where given), with the covariance of
  (tan φ_lin, τ_c).
- `mohr_analysis`: the Mohr circles tangent to that line. A circle of centre c on the σ axis and radius r
  touches it where r = c sin φ_lin + τ_c cos φ_lin. Through the origin (c = r) it gives the unconfined yield
  strength σ_c = 2 τ_c cos φ_lin / (1 − sin φ_lin); through the pre-shear point the major consolidation
  stress σ_1 = c + r (the larger of the two centres), the effective angle of internal friction
  sin φ_e = r / c, and the flow function coefficient ffc = σ_1 / σ_c with its class (Jenike).
- `mohr_uncertainty`: the standard errors of those numbers by linear propagation (a numerical Jacobian) of
  the locus covariance and the pre-shear point's errors.
- `yield_locus_report`: all of it for a list of points, as a JSON-ready dict.

The circle through the pre-shear point exists only where the point lies on or below the line. A point
above it is flagged (`MohrAnalysis.preshear_above_locus`) and given the circle tangent to the line at
σ = σ_pre instead (`mohr_analysis`). Close to the line σ_1 and φ_e depend on τ_pre like a square root
(a point just below the line has its tangent circles far apart), so there the linear propagation of
`mohr_uncertainty` does not hold: its errors are meaningful for a pre-shear point clearly below the line.

numpy, float64; stresses in Pa, angles in degrees, densities in kg/m³.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Sequence

import numpy as np

FLOWABILITY_CLASSES = (  # Jenike's classes of ffc: (lower bound, name), the last bound that ffc reaches
    (-math.inf, "not flowing"),
    (1.0, "very cohesive"),
    (2.0, "cohesive"),
    (4.0, "easy flowing"),
    (10.0, "free flowing"),
)
RELATIVE_STEP = 1e-6  # central differences of `mohr_uncertainty`, relative to each input (or to its error at 0)


@dataclasses.dataclass(frozen=True)
class YieldPoint:
    """One point of a yield locus as a tester reports it (Pa, kg/m³), each with its standard error.

    Attributes:
        preshear_normal_Pa, preshear_normal_error_Pa: σ_pre, measured in the pre-shear before this point.
        preshear_shear_Pa, preshear_shear_error_Pa: τ_pre, the steady shear stress of that pre-shear.
        shear_normal_Pa, shear_normal_error_Pa: σ_sh, the normal stress of the shear to failure.
        shear_Pa, shear_error_Pa: τ_sh, the peak shear stress at failure.
        bulk_density_kg_per_m3, bulk_density_error_kg_per_m3: ρ_b at steady pre-shear.
    """

    preshear_normal_Pa: float
    preshear_normal_error_Pa: float
    preshear_shear_Pa: float
    preshear_shear_error_Pa: float
    shear_normal_Pa: float
    shear_normal_error_Pa: float
    shear_Pa: float
    shear_error_Pa: float
    bulk_density_kg_per_m3: float
    bulk_density_error_kg_per_m3: float


@dataclasses.dataclass(frozen=True)
class LinearYieldLocus:
    """τ = σ tan φ_lin + τ_c fitted to the points (σ_sh, τ_sh).

    Attributes:
        friction_slope: tan φ_lin.
        cohesion_Pa: τ_c (Pa), the intercept at σ = 0.
        covariance: (2, 2) of (tan φ_lin, τ_c), convention in `fit_linear_yield_locus`; NaN for two points
            without errors.
        residual_rms_Pa: sqrt(mean residual²) of τ_sh about the line (Pa, unweighted).
        point_count: points fitted.
    """

    friction_slope: float
    cohesion_Pa: float
    covariance: np.ndarray
    residual_rms_Pa: float
    point_count: int

    @property
    def friction_slope_error(self) -> float:
        """The standard error of tan φ_lin."""
        return math.sqrt(self.covariance[0, 0])

    @property
    def cohesion_error_Pa(self) -> float:
        """The standard error of τ_c (Pa)."""
        return math.sqrt(self.covariance[1, 1])

    def shear_Pa(self, normal_Pa: np.ndarray | float) -> np.ndarray:
        """τ of the line at the normal stresses `normal_Pa` (Pa)."""
        return self.friction_slope * np.asarray(normal_Pa, dtype=np.float64) + self.cohesion_Pa


def _finite_vector(values: np.ndarray | Sequence[float], name: str) -> np.ndarray:
    """`values` as a finite float64 vector (n,); ValueError naming `name` otherwise."""
    vector = np.asarray(values, dtype=np.float64)
    if vector.ndim != 1:
        raise ValueError(f"the {name} must be a vector, got shape {vector.shape}")
    if not np.all(np.isfinite(vector)):
        raise ValueError(f"the {name} must be finite, got {vector}")
    return vector


def fit_linear_yield_locus(
    normal_Pa: np.ndarray | Sequence[float],
    shear_Pa: np.ndarray | Sequence[float],
    shear_error_Pa: np.ndarray | Sequence[float] | None = None,
) -> LinearYieldLocus:
    """The line τ = σ tan φ_lin + τ_c through the yield points (σ_sh, τ_sh) by least squares.

    With errors, weighted least squares (weights 1/err²), else ordinary least squares. With errors the
    covariance of (tan φ_lin, τ_c) is (JᵀWJ)⁻¹ max(1, χ²/(n − 2)), J = [σ, 1] the design matrix,
    W = diag(1/err²) and χ² = Σ W r² the weighted residual sum: the stated errors propagated, enlarged by
    the reduced χ² where the points scatter about the line more than their errors say (a tester's error
    of a point is the noise of that peak, which leaves out how far a straight line misses a yield locus
    that is in fact convex), and never shrunk below them by points that happen to lie close to it. Without
    errors it is s² (JᵀJ)⁻¹ with s² = RSS/(n − 2) (numpy.polyfit(cov=True)). With exactly two points the
    line passes through both (no degree of freedom left): with errors the covariance is (JᵀWJ)⁻¹, without
    it is NaN.

    Args:
        normal_Pa: (n,) σ_sh of the points (Pa), n ≥ 2, at two or more normal stresses.
        shear_Pa: (n,) τ_sh of the points (Pa).
        shear_error_Pa: (n,) the standard errors of τ_sh (Pa), all positive, or None.

    Raises:
        ValueError: fewer than two points, unequal lengths, non-finite values, non-positive errors, or all
            points at one normal stress.
    """
    normal = _finite_vector(normal_Pa, "normal stresses")
    shear = _finite_vector(shear_Pa, "shear stresses")
    if normal.shape != shear.shape:
        raise ValueError(f"{normal.shape[0]} normal stresses but {shear.shape[0]} shear stresses")
    count = normal.shape[0]
    if count < 2:
        raise ValueError(f"a linear yield locus needs at least 2 points, got {count}")
    if np.ptp(normal) == 0.0:
        raise ValueError("a linear yield locus needs points at two or more different normal stresses")
    if shear_error_Pa is None:
        error = np.ones(count)
    else:
        error = _finite_vector(shear_error_Pa, "shear stress errors")
        if error.shape != shear.shape:
            raise ValueError(f"{error.shape[0]} shear stress errors for {count} points")
        if np.any(error <= 0.0):
            raise ValueError(f"the shear stress errors must be positive, got {error}")
    design = np.stack([normal, np.ones(count)], axis=-1)
    whitened = design / error[:, None]
    (slope, cohesion), *_ = np.linalg.lstsq(whitened, shear / error, rcond=None)
    residual = shear - design @ np.array([slope, cohesion])
    unscaled = np.linalg.inv(whitened.T @ whitened)
    reduced_chi_square = float(np.sum((residual / error) ** 2)) / (count - 2) if count > 2 else math.nan
    if shear_error_Pa is not None:
        covariance = unscaled * (max(1.0, reduced_chi_square) if count > 2 else 1.0)
    elif count > 2:
        covariance = unscaled * reduced_chi_square
    else:
        covariance = np.full((2, 2), math.nan)
    return LinearYieldLocus(
        friction_slope=float(slope),
        cohesion_Pa=float(cohesion),
        covariance=covariance,
        residual_rms_Pa=math.sqrt(float(np.mean(residual**2))),
        point_count=count,
    )


@dataclasses.dataclass(frozen=True)
class MohrAnalysis:
    """The Mohr circles of a linearized yield locus and a pre-shear point (`mohr_analysis`).

    Attributes:
        friction_angle_lin_deg: φ_lin, the slope angle of the linearized locus (deg).
        cohesion_Pa: τ_c, its intercept (Pa).
        unconfined_yield_strength_Pa: σ_c (Pa), negative where τ_c is.
        major_consolidation_stress_Pa: σ_1 (Pa).
        consolidation_circle_centre_Pa, consolidation_circle_radius_Pa: c and r of the σ_1 circle (Pa).
        unconfined_circle_centre_Pa: the centre of the σ_c circle, equal to its radius (Pa).
        effective_friction_angle_deg: φ_e (deg); NaN where the σ_1 circle encloses the origin (ffc < 1).
        steady_flow_friction_angle_deg: φ_sf (deg), jdem's definition in `mohr_analysis`.
        flow_function: ffc = σ_1 / σ_c, inf where σ_c ≤ 0.
        flowability: the class of ffc, one of `FLOWABILITY_CLASSES`.
        preshear_above_locus: whether the pre-shear point lies above the line (no tangent circle through it).
    """

    friction_angle_lin_deg: float
    cohesion_Pa: float
    unconfined_yield_strength_Pa: float
    major_consolidation_stress_Pa: float
    consolidation_circle_centre_Pa: float
    consolidation_circle_radius_Pa: float
    unconfined_circle_centre_Pa: float
    effective_friction_angle_deg: float
    steady_flow_friction_angle_deg: float
    flow_function: float
    flowability: str
    preshear_above_locus: bool


def flowability_class(flow_function: float) -> str:
    """Jenike's class of ffc: "not flowing" < 1 ≤ "very cohesive" < 2 ≤ "cohesive" < 4 ≤ "easy flowing" < 10 ≤ "free flowing"."""
    return [name for bound, name in FLOWABILITY_CLASSES if flow_function >= bound][-1]


def mohr_analysis(
    friction_slope: float, cohesion_Pa: float, preshear_normal_Pa: float, preshear_shear_Pa: float
) -> MohrAnalysis:
    """The σ_c and σ_1 Mohr circles of the linearized locus τ = σ tan φ + τ_c and the pre-shear point.

    A circle of centre c and radius r is tangent to the line where r = c sin φ + τ_c cos φ. The σ_c circle
    passes through the origin (c = r): σ_c = 2 τ_c cos φ / (1 − sin φ). The σ_1 circle passes through the
    pre-shear point, (σ_pre − c)² + τ_pre² = r², the quadratic
    cos²φ c² − 2 (σ_pre + sin φ cos φ τ_c) c + σ_pre² + τ_pre² − τ_c² cos²φ = 0, whose discriminant is
    4 cos²φ (τ_l² − τ_pre²) with τ_l = σ_pre tan φ + τ_c the locus at σ_pre. Its larger root is
    c = σ_pre + τ_l tan φ + √(τ_l² − τ_pre²) / cos φ, and σ_1 = c + r, sin φ_e = r / c.

    A pre-shear point above the locus (τ_pre > τ_l) has no tangent circle through it (a negative
    discriminant): the discriminant is clamped at 0, which leaves the circle tangent to the line at
    (σ_pre, τ_l), the one whose (distance to the point)² − r² is smallest, and `preshear_above_locus` is set.
    On the locus (τ_pre = τ_l) that is the circle through the point, unflagged.

    φ_sf, the angle of internal friction at steady-state flow, is jdem's definition: the slope angle of the
    line from the locus's intercept with the σ axis, σ = −τ_c / tan φ, to the pre-shear point,
    tan φ_sf = τ_pre / (σ_pre + τ_c / tan φ) (as atan2, past 90° where σ_pre lies left of the intercept).
    It equals φ_lin when the pre-shear point lies on the locus.

    τ_c may be negative (a fitted intercept a little below 0): σ_c is then negative as well, and as for
    τ_c = 0 (a cohesionless material, σ_c = 0) ffc = inf, "free flowing".

    Args:
        friction_slope: tan φ_lin > 0.
        cohesion_Pa: τ_c (Pa).
        preshear_normal_Pa: σ_pre > 0 (Pa).
        preshear_shear_Pa: τ_pre ≥ 0 (Pa), a magnitude.

    Raises:
        ValueError: a non-finite input, tan φ_lin ≤ 0, σ_pre ≤ 0 or τ_pre < 0.
    """
    inputs = {"tan(phi_lin)": friction_slope, "tau_c": cohesion_Pa, "sigma_pre": preshear_normal_Pa,
              "tau_pre": preshear_shear_Pa}
    for name, value in inputs.items():
        if not math.isfinite(value):
            raise ValueError(f"{name} must be finite, got {value}")
    if friction_slope <= 0.0:
        raise ValueError(f"the locus's slope tan(phi_lin) must be positive, got {friction_slope}")
    if preshear_normal_Pa <= 0.0:
        raise ValueError(f"the pre-shear normal stress sigma_pre must be positive, got {preshear_normal_Pa} Pa")
    if preshear_shear_Pa < 0.0:
        raise ValueError(f"the pre-shear shear stress tau_pre must be >= 0 (a magnitude), got {preshear_shear_Pa} Pa")
    angle = math.atan(friction_slope)
    sine, cosine = math.sin(angle), math.cos(angle)
    unconfined_centre = cohesion_Pa * cosine / (1.0 - sine)
    locus_shear = friction_slope * preshear_normal_Pa + cohesion_Pa
    above = preshear_shear_Pa > locus_shear
    root = 0.0 if above else math.sqrt((locus_shear - preshear_shear_Pa) * (locus_shear + preshear_shear_Pa))
    centre = preshear_normal_Pa + locus_shear * friction_slope + root / cosine
    radius = centre * sine + cohesion_Pa * cosine
    consolidation = centre + radius
    unconfined = 2.0 * unconfined_centre
    effective_sine = radius / centre if centre > 0.0 else math.nan
    flow_function = consolidation / unconfined if unconfined > 0.0 else math.inf
    return MohrAnalysis(
        friction_angle_lin_deg=math.degrees(angle),
        cohesion_Pa=float(cohesion_Pa),
        unconfined_yield_strength_Pa=unconfined,
        major_consolidation_stress_Pa=consolidation,
        consolidation_circle_centre_Pa=centre,
        consolidation_circle_radius_Pa=radius,
        unconfined_circle_centre_Pa=unconfined_centre,
        effective_friction_angle_deg=math.degrees(math.asin(effective_sine)) if 0.0 <= effective_sine <= 1.0 else math.nan,
        steady_flow_friction_angle_deg=math.degrees(
            math.atan2(preshear_shear_Pa, preshear_normal_Pa + cohesion_Pa / friction_slope)
        ),
        flow_function=flow_function,
        flowability=flowability_class(flow_function),
        preshear_above_locus=above,
    )


PROPAGATED_FIELDS = (  # the numbers of MohrAnalysis derived from the inputs, each with an error in MohrUncertainty
    "friction_angle_lin_deg",
    "cohesion_Pa",
    "unconfined_yield_strength_Pa",
    "major_consolidation_stress_Pa",
    "effective_friction_angle_deg",
    "steady_flow_friction_angle_deg",
    "flow_function",
)


@dataclasses.dataclass(frozen=True)
class MohrUncertainty:
    """The standard errors of the numbers of a `MohrAnalysis` (same units; `mohr_uncertainty`).

    Each `<name>_error` is the error of `MohrAnalysis.<name>`; NaN where that number is not finite or not
    differentiable (ffc = inf, φ_e undefined) and where the locus has no covariance (two points, no errors).
    """

    friction_angle_lin_deg_error: float
    cohesion_Pa_error: float
    unconfined_yield_strength_Pa_error: float
    major_consolidation_stress_Pa_error: float
    effective_friction_angle_deg_error: float
    steady_flow_friction_angle_deg_error: float
    flow_function_error: float


def _propagated_numbers(inputs: np.ndarray) -> np.ndarray:
    """(tan φ_lin, τ_c, σ_pre, τ_pre) -> (7,) the `PROPAGATED_FIELDS` of their `mohr_analysis`."""
    analysis = mohr_analysis(*(float(value) for value in inputs))
    return np.array([getattr(analysis, name) for name in PROPAGATED_FIELDS])


def mohr_uncertainty(
    locus: LinearYieldLocus,
    preshear_normal_Pa: float,
    preshear_normal_error_Pa: float,
    preshear_shear_Pa: float,
    preshear_shear_error_Pa: float,
) -> MohrUncertainty:
    """The standard errors of `mohr_analysis` of `locus` and the pre-shear point, by linear propagation.

    The inputs x = (tan φ_lin, τ_c, σ_pre, τ_pre) have the covariance Σ of `locus.covariance` for the first
    two and the independent errors given (Pa, ≥ 0) for the last two; the errors are the square roots of
    the diagonal of J Σ Jᵀ, J the Jacobian of the numbers in x by central differences with the step
    `RELATIVE_STEP` |x_i| (`RELATIVE_STEP` times the error of x_i where x_i = 0). Linear propagation holds
    for errors small against the curvature of the numbers, which fails close to a pre-shear point on the
    locus (module docstring).

    Raises:
        ValueError: as `mohr_analysis`, or for a negative or non-finite error.
    """
    for name, value in (("sigma_pre", preshear_normal_error_Pa), ("tau_pre", preshear_shear_error_Pa)):
        if not (math.isfinite(value) and value >= 0.0):
            raise ValueError(f"the error of {name} must be finite and >= 0, got {value} Pa")
    inputs = np.array([locus.friction_slope, locus.cohesion_Pa, preshear_normal_Pa, preshear_shear_Pa])
    covariance = np.zeros((4, 4))
    covariance[:2, :2] = locus.covariance
    covariance[2, 2], covariance[3, 3] = preshear_normal_error_Pa**2, preshear_shear_error_Pa**2
    values = _propagated_numbers(inputs)
    input_errors = np.sqrt(np.diag(covariance))
    steps = RELATIVE_STEP * np.where(inputs != 0.0, np.abs(inputs), input_errors)
    jacobian = np.zeros((len(PROPAGATED_FIELDS), 4))
    for column, step in enumerate(steps):
        if step > 0.0:  # else x_i is 0 without an error: it adds nothing
            shift = np.zeros(4)
            shift[column] = step
            with np.errstate(invalid="ignore"):
                jacobian[:, column] = (_propagated_numbers(inputs + shift) - _propagated_numbers(inputs - shift)) / (2.0 * step)
    jacobian[~np.isfinite(jacobian)] = math.nan
    variance = np.einsum("ki,ij,kj->k", jacobian, covariance, jacobian)
    errors = np.where(np.isfinite(values), np.sqrt(np.maximum(variance, 0.0)), math.nan)
    return MohrUncertainty(**{f"{name}_error": float(error) for name, error in zip(PROPAGATED_FIELDS, errors, strict=True)})


def mean_with_error(values: np.ndarray | Sequence[float], errors: np.ndarray | Sequence[float]) -> tuple[float, float]:
    """The mean of n measured values (n,) and its standard error, from their scatter and their own errors.

    The error is √(s² / n + Σ err_i² / n²): the standard error of the mean from the values' sample standard
    deviation s (0 for n = 1), and the error of the mean from the values' own errors, added in quadrature.
    Conservative: the scatter already holds part of the measurement noise.
    """
    value, error = np.asarray(values, dtype=np.float64), np.asarray(errors, dtype=np.float64)
    count = value.shape[0]
    scatter = float(np.var(value, ddof=1)) / count if count > 1 else 0.0
    return float(np.mean(value)), math.sqrt(scatter + float(np.sum(error**2)) / count**2)


def _json_ready(mapping: dict) -> dict:
    """`mapping` with every float made plain and every non-finite float (inf, NaN) replaced by None."""
    return {key: (float(value) if math.isfinite(value) else None) if isinstance(value, float) else value
            for key, value in mapping.items()}


def yield_locus_report(points: Sequence[YieldPoint]) -> dict:
    """The yield locus, its Mohr analysis and their errors for the tester's points, as a JSON-ready dict.

    The locus is fitted to (σ_sh, τ_sh), weighted by τ_sh's errors where all of them are positive, else by
    ordinary least squares (a tester that reports no errors gives 0). The pre-shear point of the Mohr
    analysis is the mean of the points' (σ_pre, τ_pre), with errors from `mean_with_error`; ρ_b likewise.
    Non-finite numbers (ffc = inf of a cohesionless locus, undefined errors) are None, so that the dict
    is strict JSON.

    Returns:
        {"fit": tan φ_lin, φ_lin, τ_c with their `_error`s, the covariance, the rms residual, the point count
            and whether weighted;
            "preshear": the mean σ_pre and τ_pre with their errors (Pa);
            "mohr": the `MohrAnalysis` fields; "mohr_errors": the `MohrUncertainty` fields (both None where the
            fitted slope is not positive: no Mohr circle is tangent to such a line);
            "problem": why there is no Mohr analysis ("" where there is one);
            "bulk_density_kg_per_m3", "bulk_density_error_kg_per_m3": the mean ρ_b and its error;
            "points": the `YieldPoint` fields of each point}.
    """
    if len(points) < 2:
        raise ValueError(f"a yield locus needs at least 2 points, got {len(points)}")
    column = {field.name: np.array([getattr(point, field.name) for point in points], dtype=np.float64)
              for field in dataclasses.fields(YieldPoint)}
    weighted = bool(np.all(column["shear_error_Pa"] > 0.0))
    locus = fit_linear_yield_locus(
        column["shear_normal_Pa"], column["shear_Pa"], column["shear_error_Pa"] if weighted else None
    )
    normal, normal_error = mean_with_error(column["preshear_normal_Pa"], column["preshear_normal_error_Pa"])
    shear, shear_error = mean_with_error(column["preshear_shear_Pa"], column["preshear_shear_error_Pa"])
    density, density_error = mean_with_error(column["bulk_density_kg_per_m3"], column["bulk_density_error_kg_per_m3"])
    analysis, uncertainty, problem = None, None, ""
    if locus.friction_slope > 0.0:
        analysis = mohr_analysis(locus.friction_slope, locus.cohesion_Pa, normal, shear)
        uncertainty = mohr_uncertainty(locus, normal, normal_error, shear, shear_error)
    else:
        problem = (
            f"the linearized yield locus falls with σ (tan φ_lin = {locus.friction_slope:.3g} ± "
            f"{locus.friction_slope_error:.2g}): its points are too noisy or too close together; no Mohr analysis"
        )
    slope_error = locus.friction_slope_error
    fit = {
        "friction_slope": locus.friction_slope,
        "friction_slope_error": slope_error,
        "friction_angle_lin_deg": math.degrees(math.atan(locus.friction_slope)),
        "friction_angle_lin_deg_error": math.degrees(slope_error / (1.0 + locus.friction_slope**2)),
        "cohesion_Pa": locus.cohesion_Pa,
        "cohesion_Pa_error": locus.cohesion_error_Pa,
        "residual_rms_Pa": locus.residual_rms_Pa,
        "point_count": locus.point_count,
        "weighted": weighted,
    }
    return {
        "fit": _json_ready(fit) | {
            "covariance": [[float(value) if math.isfinite(value) else None for value in row] for row in locus.covariance]
        },
        "preshear": _json_ready({"normal_Pa": normal, "normal_error_Pa": normal_error,
                                 "shear_Pa": shear, "shear_error_Pa": shear_error}),
        "mohr": None if analysis is None else _json_ready(dataclasses.asdict(analysis)),
        "mohr_errors": None if uncertainty is None else _json_ready(dataclasses.asdict(uncertainty)),
        "problem": problem,
        **_json_ready({"bulk_density_kg_per_m3": density, "bulk_density_error_kg_per_m3": density_error}),
        "points": [_json_ready({key: float(value) for key, value in dataclasses.asdict(point).items()}) for point in points],
    }
