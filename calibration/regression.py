"""The steady response of the targets to the parameters, regressed from the calibration's own iterations.

A window's Jacobian is the response of the current packing at a fixed structure; the loci and the
tester's steady values respond to the parameters through the structure the packing takes in steady
shear, over a strain of order one (`calibration.optimizer`'s module doc, docs/calibration.md). Each
iteration runs at its own z after relaxing, so the iterations themselves sample the steady response;
`regressed_jacobian` fits its slope per group over all of them, with the windows' Jacobian as a ridge
prior. This module imports no JAX.
"""

from __future__ import annotations

import dataclasses

import numpy as np

RIDGE_FLOOR = 1e-9  # z²: keeps the regression of a group without a window prior solvable


@dataclasses.dataclass(frozen=True)
class ResponseHistory:
    """The iterations' responses so far, for the regressed Jacobian: K iterations, G groups, P free parameters.

    Attributes:
        z_free: (K, P) the free parameters each iteration ran at (z).
        residual: (K, G) its group mean residuals R_g.
        count: (K, G) its bins per group n_g (0: the group was not seen).
    """

    z_free: np.ndarray
    residual: np.ndarray
    count: np.ndarray

    @classmethod
    def first(cls, z_free: np.ndarray, residual: np.ndarray, count: np.ndarray) -> "ResponseHistory":
        return cls(np.asarray(z_free, np.float64)[None], np.asarray(residual, np.float64)[None], np.asarray(count, np.float64)[None])

    def appended(self, z_free: np.ndarray, residual: np.ndarray, count: np.ndarray) -> "ResponseHistory":
        """This history with one more iteration."""
        return ResponseHistory(
            np.concatenate([self.z_free, np.asarray(z_free, np.float64)[None]]),
            np.concatenate([self.residual, np.asarray(residual, np.float64)[None]]),
            np.concatenate([self.count, np.asarray(count, np.float64)[None]]),
        )


def regressed_jacobian(window_jacobian: np.ndarray, history: ResponseHistory, prior_weight: float | np.ndarray) -> np.ndarray:
    """The steady response J (G, P): per group, the ridge regression of the iterations' R_g on their z (module doc).

    For group g, with ω_k = n_gk / mean n_g over the iterations that saw it (each iteration weighs about 1),
    z̄ and R̄ their ω-weighted means, S_zz = Σ_k ω_k (z_k − z̄)(z_k − z̄)ᵀ and S_zR = Σ_k ω_k (z_k − z̄)(R_gk − R̄):

        J_g = (S_zz + ρ I)⁻¹ (S_zR + ρ J^w_g),

    the least-squares slope pulled towards the measured windows' Jacobian J^w_g with the weight ρ =
    `prior_weight` (z²: the windows' Jacobian counts as much as one iteration √ρ away in z; one ρ for every
    group, or a (G,) array: 0 for a group without a window prior, whose slope is then the iterations' own
    least squares, `RIDGE_FLOOR` keeping it solvable). With one iteration, or along directions the iterations
    have not explored, J_g = J^w_g (0 without a prior); a group no iteration saw keeps J^w_g. Unlike a secant (Broyden) update, noise in R does not grow as the steps shrink: the
    slope is that of the whole explored range.
    """
    window_jacobian = np.asarray(window_jacobian, np.float64)
    parameters = window_jacobian.shape[1]
    jacobian = window_jacobian.copy()
    weights = np.broadcast_to(np.asarray(prior_weight, np.float64), (window_jacobian.shape[0],))
    for group in range(window_jacobian.shape[0]):
        ridge = max(float(weights[group]), RIDGE_FLOOR)
        seen = history.count[:, group] > 0.0
        if not seen.any():
            continue
        weight = history.count[seen, group] / history.count[seen, group].mean()
        z, residual = history.z_free[seen], history.residual[seen, group]
        z_mean = weight @ z / weight.sum()
        residual_mean = weight @ residual / weight.sum()
        spread = (z - z_mean) * weight[:, None]
        scatter = spread.T @ (z - z_mean) + ridge * np.eye(parameters)
        jacobian[group] = np.linalg.solve(scatter, spread.T @ (residual - residual_mean) + ridge * window_jacobian[group])
    return jacobian
