"""What a calibration's data fix: the information of each target and of all together, in z = (log kc/k2, logit μ).

A target t with group residuals r_t (G_t,) standardised by their errors (`calibration.objective`) and the
Jacobian J_t = ∂r_t/∂z (G_t, P) of the steady response (`calibration.optimizer.regressed_jacobian`) carries
the Fisher information

    F_t = J_tᵀ W_t J_t / σ_t²     (P, P),

W_t the groups' bin counts and σ_t² the variance of one bin's standardised residual
(`calibration.optimizer.residual_variance`). Independent targets add: F = Σ_t F_t, and the covariance of
the estimate is F⁻¹. The eigenvectors of F are the combinations a·log(kc/k2) + b·logit(μ) of the
parameters that the data fix independently: along the eigenvector v_i the standard error is 1/√λ_i. The
best-fixed combination is the eigenvector of the largest eigenvalue, the worst-fixed that of the smallest;
the condition number √(λ_max/λ_min) is that of the standardised Jacobian (its singular values' ratio), as
`experiments/shear_tester_study.py` reports it.

**When a parameter is not fixed.** The marginal standard errors, √diag F⁻¹, give the relative errors
d(kc/k2)/(kc/k2) = dz₀ and dμ/μ = (1 − μ) dz₁. Where one exceeds `DETERMINED_RELATIVE_ERROR` (10 %), the
report says so: it states the best-fixed combination with its error as what the data determine, names
the worst-fixed one, and ranks the targets by the information each carries along it (v_wᵀ F_t v_w), so a
user sees which measurement adds to the missing direction, and which kinds of target were not given.

**The profile.** The curvature describes the misfit only near the estimate, and on a chaotic cell it comes
from a regression over the iterations' noisy responses. `profile` computes the misfit χ²(s) by simulation
at ẑ + s·se_w·v_w, s over ±3 (`PROFILE_STEPS`), against the quadratic expectation χ²(0) + s². The
parabola fitted to the computed points has the curvature c (`profile_curvature_ratio`: c = 1 where the
Gauss–Newton curvature holds). Where c < 1 the data fix the worst direction less than the curvature says:
the information along it is scaled by c (`with_profile`, 0 where the profile is flat or falls), so the
reported errors grow by 1/√c, by at most 3 (`PROFILE_FLOOR`: a profile that does not rise within its reach of
± 3 standard errors gives a lower bound, and the verdict says so); a steeper profile (c > 1) never shrinks
them. Where the lowest computed point
lies s_low ≥ 1 standard errors from the estimate (the loop stopped beside the minimum, not at it), the factor
is at most 1/s_low² (`profile_ratio`): the error along the direction reaches that point, and the verdict
says so.

**A poor fit.** The errors describe the misfit's shape around the estimate, not whether the model reproduces
the targets there. Where the loop's loss at its last iteration (the mean squared standardised residual, about
1 for a fit within the targets' errors and the samples' spread; 0.03–3.5 in the recovery runs of docs/calibration.md) exceeds `POOR_FIT_LOSS` (9: residuals of 3 errors
and more), the verdict begins with POOR FIT (`poor_fit`; after NOT CONVERGED where the iteration limit ended the
loop): the point estimate and its errors are then no
result, however small the errors, and the truth may lie on another branch of the response (a non-monotonic
one, or the edge of the parameters' range).

**Between samples.** Where the calibration ran its between-sample check (`calibration.sample_check`), its
covariance C_sample is added to that of the corrected joint information before the errors and the verdict:
the report's joint is then (F⁻¹ + C_sample)⁻¹ (`with_sample_covariance`, `joint_with_samples`), so a pair that
another sample of the cells would move by more than 10 % is not reported as determined.

This module imports no JAX.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Callable, Sequence

import numpy as np

from calibration.settings import PARAMETERS

DETERMINED_RELATIVE_ERROR = 0.10  # a parameter is fixed when its relative standard error is at most this
PROFILE_STEPS = (-3.0, -2.0, -1.0, 0.0, 1.0, 2.0, 3.0)  # the profile's points, in standard errors along v_w
PROFILE_FLOOR = 1.0 / max(abs(step) for step in PROFILE_STEPS) ** 2  # the least information factor a profile can show
POOR_FIT_LOSS = 9.0  # a loss (mean squared standardised residual) above this: the estimate does not fit its targets
CONFIDENCE_CHI_SQUARED = 2.2957  # Δχ² of the 68.3 % region of two parameters (the confidence plot's ellipses)
Z_NAMES = ("log(kc/k2)", "logit(mu)")


@dataclasses.dataclass(frozen=True)
class Information:
    """The information F (P, P) in the free z of one target or of several, and its eigen decomposition.

    Attributes:
        label: which target(s) ("joint" for all).
        matrix: F = Jᵀ W J / σ² (P, P), symmetric, in the free parameters' order.
        eigenvalues: (P,) ascending, clipped at 0 (a direction without information has 0).
        eigenvectors: (P, P), column i the unit eigenvector of eigenvalue i (sign: largest component > 0).
    """

    label: str
    matrix: np.ndarray
    eigenvalues: np.ndarray
    eigenvectors: np.ndarray

    @property
    def best_direction(self) -> np.ndarray:
        """(P,) the combination fixed best (the largest eigenvalue's eigenvector)."""
        return self.eigenvectors[:, -1]

    @property
    def worst_direction(self) -> np.ndarray:
        """(P,) the combination fixed worst (the smallest eigenvalue's eigenvector)."""
        return self.eigenvectors[:, 0]

    @property
    def best_error_z(self) -> float:
        """1/√λ_max: the standard error along the best direction (z)."""
        return _error_along(float(self.eigenvalues[-1]))

    @property
    def worst_error_z(self) -> float:
        """1/√λ_min: the standard error along the worst direction (z; inf without information)."""
        return _error_along(float(self.eigenvalues[0]))

    @property
    def condition_number(self) -> float:
        """√(λ_max/λ_min) (inf where λ_min = 0; 1 for one parameter)."""
        low, high = float(self.eigenvalues[0]), float(self.eigenvalues[-1])
        return math.sqrt(high / low) if low > 0.0 else math.inf

    def along(self, direction: np.ndarray) -> float:
        """vᵀ F v: the information along the unit vector `direction` (P,)."""
        return float(direction @ self.matrix @ direction)


def _error_along(eigenvalue: float) -> float:
    return 1.0 / math.sqrt(eigenvalue) if eigenvalue > 0.0 else math.inf


def information(label: str, jacobian: np.ndarray, count: np.ndarray, variance: float) -> Information:
    """The information of a target whose G groups have the Jacobian `jacobian` (G, P) of their standardised mean
    residuals, `count` (G,) bins each (0: not seen) and one bin's residual variance `variance` (> 0)."""
    jacobian = np.asarray(jacobian, np.float64)
    weight = np.asarray(count, np.float64)
    if not (math.isfinite(variance) and variance > 0.0):
        raise ValueError(f"information: the residual variance is {variance}, not a number > 0")
    return from_matrix(label, jacobian.T @ (weight[:, None] * jacobian) / variance)


def from_matrix(label: str, matrix: np.ndarray) -> Information:
    """`Information` of the symmetric (P, P) `matrix` (symmetrised, eigenvalues clipped at 0)."""
    matrix = np.asarray(matrix, np.float64)
    matrix = 0.5 * (matrix + matrix.T)
    values, vectors = np.linalg.eigh(matrix)
    signs = np.where(vectors[np.argmax(np.abs(vectors), axis=0), np.arange(vectors.shape[1])] < 0.0, -1.0, 1.0)
    return Information(label, matrix, np.maximum(values, 0.0), vectors * signs)


def joint(parts: Sequence[Information]) -> Information:
    """The information of independent targets together: F = Σ F_t."""
    if not parts:
        raise ValueError("joint: no targets")
    return from_matrix("joint", sum(part.matrix for part in parts))


def marginal_errors_z(total: Information) -> np.ndarray:
    """(P,) √diag F⁻¹, the marginal standard errors in z (inf where F is singular)."""
    try:
        covariance = np.linalg.inv(total.matrix)
    except np.linalg.LinAlgError:
        return np.full(total.matrix.shape[0], math.inf)
    diagonal = np.diag(covariance)
    return np.where(diagonal > 0.0, np.sqrt(np.abs(diagonal)), math.inf)


def relative_errors(free_parameters: Sequence[str], errors_z: np.ndarray, mu: float) -> dict[str, float]:
    """The relative standard errors of the free parameters from their errors in z: kc/k2's is dz₀, μ's (1 − μ) dz₁."""
    factor = {"kc": 1.0, "mu": 1.0 - mu}
    return {name: float(factor[name] * error) for name, error in zip(free_parameters, errors_z)}


def parameter_errors(total: Information, free_parameters: Sequence[str], kc_over_k2: float, mu: float) -> dict[str, float]:
    """The marginal standard errors of the free parameters themselves from `total` (`errors_of_parameters`)."""
    return errors_of_parameters(free_parameters, marginal_errors_z(total), kc_over_k2, mu)


def errors_of_parameters(free_parameters: Sequence[str], errors_z: np.ndarray, kc_over_k2: float, mu: float) -> dict[str, float]:
    """The standard errors of the free parameters themselves from theirs in z (P,): kc/k2 · dz₀ and μ(1 − μ) dz₁."""
    factor = {"kc": kc_over_k2, "mu": mu * (1.0 - mu)}
    return {name: float(factor[name] * error) for name, error in zip(free_parameters, errors_z)}


def describe_direction(free_parameters: Sequence[str], direction: np.ndarray) -> str:
    """The combination a·log(kc/k2) + b·logit(μ) of a unit vector (P,), for people."""
    names = {name: Z_NAMES[PARAMETERS.index(name)] for name in free_parameters}
    terms = [f"{value:+.3f}·{names[name]}" for name, value in zip(free_parameters, direction)]
    return " ".join(terms).lstrip("+")


@dataclasses.dataclass(frozen=True)
class ProfilePoint:
    """The misfit computed at ẑ + steps·se_w·v_w: `chi_squared` (the standardised Σ r² of the joint objective)."""

    steps: float
    kc_over_k2: float
    mu: float
    chi_squared: float


def profile(
    centre_z: np.ndarray,
    free_index: Sequence[int],
    direction: np.ndarray,
    error_z: float,
    misfit: Callable[[np.ndarray], float],
    to_parameters: Callable[[np.ndarray], tuple[float, float]],
    steps: Sequence[float] = PROFILE_STEPS,
) -> tuple[ProfilePoint, ...]:
    """The misfit χ²(s) along `direction` (P,) at s standard errors `error_z` from `centre_z` (2,): `misfit(z)`
    evaluates it by simulation at the full z (2,); `to_parameters(z)` gives (kc/k2, μ). A direction without
    information (error inf) is profiled over ±3 in z instead (one unit of z: a factor e in kc/k2)."""
    scale = error_z if math.isfinite(error_z) else 1.0
    points = []
    for step in steps:
        z = np.asarray(centre_z, np.float64).copy()
        z[list(free_index)] += step * scale * np.asarray(direction)
        kc_over_k2, mu = to_parameters(z)
        points.append(ProfilePoint(float(step), kc_over_k2, mu, float(misfit(z))))
    return tuple(points)


def profile_curvature_ratio(points: Sequence[ProfilePoint]) -> float:
    """c of the least-squares parabola χ²(s) = a + b s + c s² through the profile `points` (s in standard errors):
    the computed curvature over the Gauss–Newton one (1 where it holds). NaN with fewer than 3 points."""
    if len(points) < 3:
        return math.nan
    steps = np.array([point.steps for point in points])
    values = np.array([point.chi_squared for point in points])
    design = np.stack([np.ones_like(steps), steps, steps**2], axis=1)
    return float(np.linalg.lstsq(design, values, rcond=None)[0][2])


def profile_lowest_steps(points: Sequence[ProfilePoint]) -> float:
    """s of the computed profile's lowest point (0 without a profile): where it is not 0 the estimate is not at the
    misfit's minimum along the direction (by at least that many standard errors where it is an end of the profile)."""
    if not points:
        return 0.0
    return float(min(points, key=lambda point: point.chi_squared).steps)


def profile_ratio(points: Sequence[ProfilePoint]) -> float:
    """The factor on the information along the worst direction that the profile implies (module doc): its parabola's
    curvature c, and at most 1/s_low² where the lowest computed point lies s_low ≥ 1 standard errors away, so that
    the error along the direction covers the distance to it; at least `PROFILE_FLOOR` = 1/s_max², s_max the
    profile's reach (3): a profile that does not rise within its reach says that the error along the direction is
    at least s_max times the curvature's, not how much more. NaN with fewer than 3 points."""
    ratio = profile_curvature_ratio(points)
    if not math.isfinite(ratio):
        return ratio
    lowest = abs(profile_lowest_steps(points))
    if lowest >= 1.0:
        ratio = min(ratio, 1.0 / lowest**2)
    return max(ratio, PROFILE_FLOOR)


def profile_is_flat(points: Sequence[ProfilePoint]) -> bool:
    """Whether the profile's curvature is below `PROFILE_FLOOR` (it does not rise within its reach)."""
    ratio = profile_curvature_ratio(points)
    return math.isfinite(ratio) and ratio < PROFILE_FLOOR


def with_profile(total: Information, ratio: float) -> Information:
    """`total` with the information along its worst direction scaled by min(c, 1) (module doc; c = `ratio`, a
    flat or falling profile, c ≤ 0, leaves none; NaN: no profile, `total` as it is)."""
    if not math.isfinite(ratio) or ratio >= 1.0:
        return total
    worst = total.worst_direction
    scaled = total.matrix - (1.0 - max(ratio, 0.0)) * float(total.eigenvalues[0]) * np.outer(worst, worst)
    return from_matrix(total.label, scaled)


def corrected_joint(parts: Sequence[Information], profile_points: Sequence[ProfilePoint]) -> Information:
    """The joint information of `parts`, corrected by the computed profile (`with_profile` by `profile_ratio`)."""
    return with_profile(joint(parts), profile_ratio(profile_points))


def with_sample_covariance(total: Information, covariance_z: np.ndarray | None) -> Information:
    """`total` with the between-sample covariance C (P, P) added to its covariance: F (I + C F)⁻¹, which is
    (F⁻¹ + C)⁻¹ where F is invertible and keeps a direction without information without any (None: `total`)."""
    if covariance_z is None:
        return total
    matrix = total.matrix @ np.linalg.inv(np.eye(total.matrix.shape[0]) + np.asarray(covariance_z) @ total.matrix)
    return from_matrix(total.label, 0.5 * (matrix + matrix.T))


def report(
    parts: Sequence[Information],
    free_parameters: Sequence[str],
    mu: float,
    missing_kinds: Sequence[str] = (),
    profile_points: Sequence[ProfilePoint] = (),
    sample_covariance_z: np.ndarray | None = None,
) -> dict:
    """The identifiability report (module doc) as a JSON-ready mapping.

    Args:
        parts: each target's information (their labels name them).
        free_parameters: the fitted parameters, in z's order.
        mu: the estimate's μ (the relative error of μ depends on it).
        missing_kinds: the kinds of target the calibration was not given (named where a direction is not fixed).
        profile_points: the computed misfit profile along the worst direction (may be empty); its curvature
            corrects the joint information (`with_profile`) before the errors and the verdict.
        sample_covariance_z: the between-sample covariance of the estimate (`calibration.sample_check`; None:
            no check), added to the corrected joint's covariance (`with_sample_covariance`) before the errors
            and the verdict.
    """
    curvature_only = joint(parts)
    ratio = profile_ratio(profile_points)
    total = with_sample_covariance(corrected_joint(parts, profile_points), sample_covariance_z)
    errors_z = marginal_errors_z(total)
    relative = relative_errors(free_parameters, errors_z, mu)
    undetermined = [name for name, error in relative.items() if not error <= DETERMINED_RELATIVE_ERROR]

    def entry(part: Information) -> dict:
        return {
            "label": part.label,
            "eigenvalues": [float(value) for value in part.eigenvalues],
            "eigenvectors": [[float(value) for value in column] for column in part.eigenvectors.T],
            "best": {"combination": describe_direction(free_parameters, part.best_direction),
                     "direction_z": [float(v) for v in part.best_direction], "standard_error_z": part.best_error_z},
            "worst": {"combination": describe_direction(free_parameters, part.worst_direction),
                      "direction_z": [float(v) for v in part.worst_direction], "standard_error_z": part.worst_error_z},
            "condition_number": part.condition_number,
        }

    worst = total.worst_direction
    ranking = sorted(((part.along(worst), part.label) for part in parts), reverse=True)
    document = {
        "parameters_z": [Z_NAMES[PARAMETERS.index(name)] for name in free_parameters],
        "targets": [entry(part) for part in parts],
        "joint": entry(curvature_only),
        "profile_curvature_ratio": None if math.isnan(ratio) else ratio,
        "joint_with_profile": entry(corrected_joint(parts, profile_points)),
        "joint_with_samples": None if sample_covariance_z is None else entry(total),
        "marginal_standard_error_z": [float(value) for value in errors_z],
        "relative_standard_error": relative,
        "determined_relative_error": DETERMINED_RELATIVE_ERROR,
        "determined": not undetermined,
        "undetermined_parameters": undetermined,
        "information_along_worst": [{"label": label, "information": float(value)} for value, label in ranking],
        "profile": [dataclasses.asdict(point) for point in profile_points],
        "profile_lowest_steps": profile_lowest_steps(profile_points),
        "verdict": verdict(total, free_parameters, relative, ranking, missing_kinds) + off_minimum(profile_points),
    }
    return document


def poor_fit(loss: float) -> str:
    """The verdict's opening where the estimate does not fit its targets (`loss`, the last iteration's, above
    `POOR_FIT_LOSS`, module doc), else ""."""
    if not loss > POOR_FIT_LOSS:
        return ""
    return (f"POOR FIT (the targets' mean squared standardised residual at the last iteration is {loss:.3g}, rms "
            f"{math.sqrt(loss):.2g} errors: the model does not reproduce the data near it, so neither the estimate nor its"
            " errors are a result; another start, or the edge of the parameters' range, may hide the fit). ")


def off_minimum(points: Sequence[ProfilePoint]) -> str:
    """The verdict's notes on the computed profile: where it does not rise within its reach (`profile_is_flat`), and
    where it is lowest away from the estimate by more than 1 (one standard error's rise); "" otherwise."""
    centre = [point.chi_squared for point in points if point.steps == 0.0]
    if not centre:
        return ""
    notes = ""
    if profile_is_flat(points):
        notes += (" The computed misfit does not rise along the worst-fixed combination within ± 3 standard errors:"
                  " its error there is at least 3 times the curvature's (a lower bound).")
    lowest = profile_lowest_steps(points)
    drop = min(point.chi_squared for point in points) - centre[0]
    if lowest != 0.0 and drop <= -1.0:
        notes += (f" The computed misfit is lowest {lowest:+g} standard errors along the worst-fixed combination"
                  f" (Δχ² = {drop:.3g}): the estimate is not at the misfit's minimum there, and its errors are widened"
                  " to reach it.")
    return notes


def verdict(
    total: Information,
    free_parameters: Sequence[str],
    relative: dict[str, float],
    ranking: Sequence[tuple[float, str]],
    missing_kinds: Sequence[str],
) -> str:
    """One paragraph: whether the data fix every free parameter to `DETERMINED_RELATIVE_ERROR`, and if not, which
    combination they fix, which they do not, and what would add to it."""
    shown = ", ".join(f"{_label(name)} ± {100.0 * error:.3g} %" for name, error in relative.items())
    undetermined = [name for name, error in relative.items() if not error <= DETERMINED_RELATIVE_ERROR]
    if not undetermined:
        return f"determined: every fitted parameter to within {100 * DETERMINED_RELATIVE_ERROR:.0f} % ({shown})"
    best = describe_direction(free_parameters, total.best_direction)
    worst = describe_direction(free_parameters, total.worst_direction)
    names = " and ".join(_label(name) for name in undetermined)
    text = (
        f"NOT DETERMINED: the data do not fix {names} to {100 * DETERMINED_RELATIVE_ERROR:.0f} % ({shown}); "
        f"the point estimate is one point of a valley, not a result. They fix {best} to ± {total.best_error_z:.3g}, "
        f"and leave {worst} at ± {total.worst_error_z:.3g}."
    )
    if len(ranking) > 1 and ranking[0][0] > 0.0:
        text += f" Along that direction the most information comes from {ranking[0][1]}."
    if missing_kinds:
        text += f" Targets not given that respond to it differently: {', '.join(missing_kinds)}."
    return text


def _label(name: str) -> str:
    return "kc/k2" if name == "kc" else "mu"


def region_boundary(
    centre_z: np.ndarray, free_index: Sequence[int], part: Information, points: int = 181,
    chi_squared: float = CONFIDENCE_CHI_SQUARED, extent_z: float = 8.0,
) -> tuple[np.ndarray, np.ndarray]:
    """The boundary (kc/k2 (M,), μ (M,)) of the region δzᵀ F δz ≤ `chi_squared` around `centre_z` (2,), mapped from z
    (a direction without information is cut at ±`extent_z`). With one free parameter the region is an interval
    along it; the fixed parameter stays at the centre."""
    angles = np.linspace(0.0, 2.0 * np.pi, points)
    size = part.matrix.shape[0]
    radii = np.array([math.sqrt(chi_squared) * min(_error_along(float(value)), extent_z) for value in part.eigenvalues])
    if size == 1:
        offsets = np.cos(angles)[:, None] * radii[0] * part.eigenvectors[:, 0][None, :]
    else:
        circle = np.stack([np.cos(angles), np.sin(angles)], axis=1)
        offsets = (circle * radii[None, :]) @ part.eigenvectors.T
    z = np.repeat(np.asarray(centre_z, np.float64)[None, :], points, axis=0)
    z[:, list(free_index)] += offsets
    return np.exp(z[:, 0]), 1.0 / (1.0 + np.exp(-z[:, 1]))
