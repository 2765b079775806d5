"""The between-sample error of a calibration: how far the estimate would move on another sample of the cells.

A target is one sample: one filling of the tester, one run of the ring cell. The model that is fitted to it
runs on other samples (other fills, another run), and two samples of the same cell at the same parameters
differ by more than the errors a target states for itself (those are window means within one sample;
docs/notes/2026-12-25-joint-recovery.md measured 3–13 of them in τ_sh and ρ_b between two fills). A fit
absorbs that difference as a change of the parameters, which no error of the loop sees: the residuals of a
systematic offset are fitted away, not scattered.

**The check.** After the loop, the parts run forward at the estimate ẑ on S ≥ 2 samples: s = 0 the
calibration's own (its locus cell as the loop left it, its first tester fill), s ≥ 1 other fills (the
configs' seeds after those the calibration used). Each gives its standardised residuals r_s (G,), the rows
being the locus's pressure groups and the tester's responses, as the loop has them. With the rows'
weights W = diag(n_g/σ_t²) (bins per group over the target's variance, as the estimate weighs them) and
the steady response J (G, P) (`steady_jacobian`: the least-squares slope of each row over the loop's
iterations), the estimate on sample s would lie at

    δz_s = −(Jᵀ W J)⁻¹ Jᵀ W (r_s − r̄)         (`sample_shifts`)

from the samples' mean r̄. The target's own sample is one more draw of the same spread, and the model's
(fitted over its iterations) one more, or the mean of `tester_samples` fills where the tester's samples
rotate: each row's difference is scaled by √f_g, f_g = 2 (1 + 1/`tester_samples` for the tester's rows
then). The between-sample covariance of the estimate is

    C_sample = Σ_s (δz_s − δ̄)(δz_s − δ̄)ᵀ / (S − 1)        (`sample_covariance`; S − 1 degrees of freedom)

and adds to the loop's: a parameter's standard error is √(e² + e_sample²), e the largest of the loop's parts
(`calibration.loop.with_sample_errors`), and the identifiability report's joint information becomes
(F⁻¹ + C_sample)⁻¹ (`calibration.identifiability.with_sample_covariance`). With S = 2 or 3 the covariance
rests on 1 or 2 degrees of freedom: an estimate of the spread's size, not a precise one.

This module imports no JAX.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Sequence

import numpy as np

from calibration.regression import ResponseHistory, regressed_jacobian


def steady_jacobian(history: ResponseHistory) -> np.ndarray:
    """(G, P) the least-squares slope of every row's residual on z over the iterations of `history` (no window prior:
    `calibration.regression.regressed_jacobian` with ρ = 0; 0 for a row no iteration saw)."""
    return regressed_jacobian(np.zeros((history.residual.shape[1], history.z_free.shape[1])), history, 0.0)


def sample_shifts(jacobian: np.ndarray, weight: np.ndarray, residuals: np.ndarray, factor: np.ndarray) -> np.ndarray:
    """(S, P) δz_s (module doc) of the samples' residuals `residuals` (S, G), each row's difference from the samples'
    mean scaled by √`factor` (G,), with the rows' weights `weight` (G,) and the steady response `jacobian` (G, P).
    Rows with weight 0 (a group a sample did not see) count for nothing; the normal matrix is pseudo-inverted."""
    residuals = np.asarray(residuals, np.float64)
    seen = np.all(np.isfinite(residuals), axis=0) & (np.asarray(weight) > 0.0)
    residuals = np.where(seen[None, :], residuals, 0.0)
    deviation = (residuals - residuals.mean(axis=0)) * np.sqrt(np.asarray(factor, np.float64))[None, :]
    w = np.where(seen, weight, 0.0)
    normal = jacobian.T @ (w[:, None] * jacobian)
    return -(np.linalg.pinv(normal) @ (jacobian.T @ (w[:, None] * deviation.T))).T


def spans_every_parameter(jacobian: np.ndarray, weight: np.ndarray) -> bool:
    """Whether the weighted normal matrix Jᵀ W J (P, P) has full rank (its smallest eigenvalue above 10⁻⁹ of its
    largest): the loop's iterations moved every free parameter, so a shift can be projected onto each."""
    eigenvalues = np.linalg.eigvalsh(jacobian.T @ (np.asarray(weight)[:, None] * jacobian))
    return bool(eigenvalues[-1] > 0.0 and eigenvalues[0] > 1e-9 * eigenvalues[-1])


def sample_covariance(shifts: np.ndarray) -> np.ndarray:
    """(P, P) C_sample of the shifts (S, P) (module doc), S ≥ 2."""
    shifts = np.asarray(shifts, np.float64)
    if shifts.shape[0] < 2:
        raise ValueError(f"a between-sample covariance needs 2 samples or more, not {shifts.shape[0]}")
    centred = shifts - shifts.mean(axis=0)
    return centred.T @ centred / (shifts.shape[0] - 1)


@dataclasses.dataclass(frozen=True)
class SampleRows:
    """One sample's standardised residuals at ẑ: `count` (G,) bins per row, `residual` (G,), `target` (G,) the index
    of each row's target, and what running it took (`particle_steps`)."""

    count: np.ndarray
    residual: np.ndarray
    target: np.ndarray
    particle_steps: int


@dataclasses.dataclass(frozen=True)
class SampleCheck:
    """The check's outcome (module doc).

    Attributes:
        samples: for people, what each sample was, e.g. "own fill (seed 1)", "fill of seed 3".
        chi_squared: Σ_g W_g r_g² of each sample at ẑ (S,).
        shifts_z: (S, P) δz_s in the free z.
        covariance_z: (P, P) C_sample.
        particle_steps: what the samples ran (the calibration's own included).
        wall_s: their wall time (s).
    """

    samples: tuple[str, ...]
    chi_squared: tuple[float, ...]
    shifts_z: np.ndarray
    covariance_z: np.ndarray
    particle_steps: int
    wall_s: float

    @property
    def errors_z(self) -> np.ndarray:
        """(P,) √diag C_sample."""
        return np.sqrt(np.abs(np.diag(self.covariance_z)))

    def as_dict(self) -> dict[str, Any]:
        return {
            "samples": list(self.samples),
            "chi_squared": list(self.chi_squared),
            "shifts_z": self.shifts_z.tolist(),
            "covariance_z": self.covariance_z.tolist(),
            "standard_error_z": self.errors_z.tolist(),
            "degrees_of_freedom": len(self.samples) - 1,
            "particle_steps": self.particle_steps,
            "wall_s": self.wall_s,
        }


def row_weights(count: np.ndarray, target: np.ndarray, variances: Sequence[float]) -> np.ndarray:
    """(G,) W_g = n_g/σ_t² of rows with bins `count` (G,) of the targets `target` (G,)."""
    return np.asarray(count, np.float64) / np.asarray(variances, np.float64)[np.asarray(target)]


def check(
    labels: Sequence[str], rows: Sequence[SampleRows], jacobian: np.ndarray, variances: Sequence[float], factor: np.ndarray, wall_s: float,
) -> SampleCheck:
    """The `SampleCheck` of the samples `rows` (labelled `labels`; the same rows in each) with the steady response
    `jacobian` (G, P), the targets' variances σ_t² and the rows' factors f_g (module doc). A row's weight is its mean
    count over the samples over its target's σ²; a row that some sample did not see (count 0) is left out.
    `jacobian` must span every parameter (`spans_every_parameter`)."""
    counts = np.stack([sample.count for sample in rows])
    seen = np.all(counts > 0.0, axis=0)
    weight = row_weights(np.where(seen, counts.mean(axis=0), 0.0), rows[0].target, variances)
    residuals = np.stack([np.where(seen, sample.residual, np.nan) for sample in rows])
    shifts = sample_shifts(jacobian, weight, residuals, factor)
    chi = tuple(float(np.sum(np.where(seen, weight * sample.residual**2, 0.0))) for sample in rows)
    return SampleCheck(tuple(labels), chi, shifts, sample_covariance(shifts), int(sum(sample.particle_steps for sample in rows)), wall_s)


def combined_error(loop_error: float, sample_error: float) -> float:
    """√(e² + e_sample²): the loop's error and the between-sample one are independent."""
    return math.hypot(loop_error, sample_error)
