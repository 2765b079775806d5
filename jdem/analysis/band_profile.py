"""Tangential velocity profiles of the split-bottom ring cell and their error-function fit (spec §7, paper Sect. 3.1).

Pure numpy/scipy on arrays (no file access); `jdem profile` and `jdem snapshot` read the run file.

Kinematics about the cell's axis (z): for a particle at x = (x, y, z) with velocity v,
v_φ = (x v_y − y v_x)/r and its angular velocity ω = v_φ/r, with r = sqrt(x² + y²).
Normalised by the outer part's rotation, ω/Ω_o = v_φ/(Ω_o r) is 0 at rest with the inner part
and 1 when moving with the outer part.

Profiles: free particles whose centres lie in a thin horizontal slice |z − z_k| ≤ thickness/2
are binned by r; each bin averages ω/Ω_o (each particle normalised by its own r) over all its
samples (particles × snapshots). `SliceProfiles` holds the sums, so the profiles of many
snapshots add up (`+`) without keeping the snapshots.

Fit (Fenistein & van Hecke, Nature 425, 256 (2003); paper Sect. 1.4, spec §7): at each height
ω/Ω_o ≈ ½ + ½ erf((r − R_c)/W), with the band centre R_c and width W. `fit_error_function`
does a weighted least-squares fit of the bin means (weights ∝ samples per bin); the
uncertainties are the fit's standard errors scaled by the scatter of the bin means about the
fit (samples of one particle in successive snapshots are correlated, so the scatter, not the
sample count, sets them).

Surface position (Fenistein, van de Meent & van Hecke, PRL 92, 094301 (2004)): the band
centre at the free surface of a layer of height H follows (Rs − R_c)/Rs = (H/Rs)^{5/2}
(`fenistein_van_hecke_surface_centre`; the exponent is quoted from the literature, see
docs/ring_cell.md).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
from scipy.optimize import curve_fit
from scipy.special import erf

FENISTEIN_VAN_HECKE_EXPONENT = 2.5
MIN_FIT_BINS = 3  # two parameters and at least one degree of freedom for the residual
GUESS_CENTRES, GUESS_WIDTHS = 41, 30  # the grid the fit starts from
MIN_RISE = 0.25  # the fitted ω/Ω_o must change by this much across the bins, else there is no band to fit
CENTRE_MARGIN = 0.5  # R_c may lie this many radial ranges of the data beyond the populated bins (an extrapolation)


class BandFitError(ValueError):
    """The error-function fit is impossible (too few populated bins) or did not converge."""


def tangential_velocity_m_per_s(position_m: np.ndarray, velocity_m_per_s: np.ndarray) -> np.ndarray:
    """v_φ = (x v_y − y v_x)/r (m/s) about the z axis; shapes (..., 3) -> (...)."""
    x, y = position_m[..., 0], position_m[..., 1]
    return (x * velocity_m_per_s[..., 1] - y * velocity_m_per_s[..., 0]) / np.hypot(x, y)


def tangential_displacement_rate_m_per_s(
    earlier_position_m: np.ndarray, later_position_m: np.ndarray, interval_s: float, sector_angle_rad: float
) -> np.ndarray:
    """r̄ Δφ/Δt (m/s) between two snapshots `interval_s` apart; shapes (N, 3) -> (N,).

    Positions are wrapped into the sector 0 ≤ φ < Φ, so a particle that crossed
    the periodic seam jumps by Φ: Δφ is taken modulo Φ into [−Φ/2, Φ/2), which is
    the true turn as long as no particle turned by Φ/2 or more in the interval.
    r̄ is the mean of the two distances to the axis.
    """
    earlier_angle = np.arctan2(earlier_position_m[:, 1], earlier_position_m[:, 0])
    later_angle = np.arctan2(later_position_m[:, 1], later_position_m[:, 0])
    turn = np.mod(later_angle - earlier_angle + 0.5 * sector_angle_rad, sector_angle_rad) - 0.5 * sector_angle_rad
    earlier_radius = np.hypot(earlier_position_m[:, 0], earlier_position_m[:, 1])
    mean_radius = 0.5 * (earlier_radius + np.hypot(later_position_m[:, 0], later_position_m[:, 1]))
    return mean_radius * turn / interval_s


def error_function_profile(radius_m: np.ndarray, centre_m: float, width_m: float) -> np.ndarray:
    """½ + ½ erf((r − R_c)/W): the normalised angular velocity ω/Ω_o across a band at R_c of width W."""
    return 0.5 + 0.5 * erf((np.asarray(radius_m) - centre_m) / width_m)


def fenistein_van_hecke_surface_centre(split_radius_m: float, height_m: float) -> float:
    """R_c = Rs (1 − (H/Rs)^{5/2}) (m): the band centre at the surface of a layer of height H over a split at Rs.

    The scaling law of Fenistein, van de Meent & van Hecke, PRL 92, 094301 (2004),
    measured for layers that are shallow enough that the band reaches the
    surface between the cylinders (R_c > Ri).
    """
    if not split_radius_m > 0.0 or not height_m >= 0.0:
        raise ValueError(f"need Rs > 0 and H >= 0, got Rs = {split_radius_m!r} m, H = {height_m!r} m")
    return split_radius_m * (1.0 - (height_m / split_radius_m) ** FENISTEIN_VAN_HECKE_EXPONENT)


@dataclasses.dataclass(frozen=True)
class SliceProfiles:
    """Radial profiles of ω/Ω_o in S thin z slices and B radial bins, as sums over samples.

    Attributes:
        bin_edges_m: (B + 1,) radial bin edges (m).
        heights_m: (S,) slice centres z_k (m).
        slice_thickness_m: each slice is |z − z_k| ≤ thickness/2 (m).
        sample_count: (S, B) particle-snapshot samples.
        normalised_sum: (S, B) Σ ω/Ω_o.
        normalised_square_sum: (S, B) Σ (ω/Ω_o)².
        tangential_velocity_sum_m_per_s: (S, B) Σ v_φ (m/s).
    """

    bin_edges_m: np.ndarray
    heights_m: np.ndarray
    slice_thickness_m: float
    sample_count: np.ndarray
    normalised_sum: np.ndarray
    normalised_square_sum: np.ndarray
    tangential_velocity_sum_m_per_s: np.ndarray

    def __add__(self, other: "SliceProfiles") -> "SliceProfiles":
        """The profiles of both sets of samples (same bins and slices)."""
        same_grid = np.array_equal(self.bin_edges_m, other.bin_edges_m) and np.array_equal(self.heights_m, other.heights_m)
        if not same_grid or self.slice_thickness_m != other.slice_thickness_m:
            raise ValueError("profiles on different bins or slices cannot be added")
        return dataclasses.replace(
            self,
            sample_count=self.sample_count + other.sample_count,
            normalised_sum=self.normalised_sum + other.normalised_sum,
            normalised_square_sum=self.normalised_square_sum + other.normalised_square_sum,
            tangential_velocity_sum_m_per_s=self.tangential_velocity_sum_m_per_s + other.tangential_velocity_sum_m_per_s,
        )

    @property
    def bin_centres_m(self) -> np.ndarray:
        """(B,) bin centres (m)."""
        return 0.5 * (self.bin_edges_m[1:] + self.bin_edges_m[:-1])

    def _mean(self, total: np.ndarray) -> np.ndarray:
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(self.sample_count > 0, total / self.sample_count, np.nan)

    @property
    def normalised_velocity(self) -> np.ndarray:
        """(S, B) mean ω/Ω_o = v_φ/(Ω_o r); NaN in empty bins."""
        return self._mean(self.normalised_sum)

    @property
    def tangential_velocity_m_per_s(self) -> np.ndarray:
        """(S, B) mean v_φ (m/s); NaN in empty bins."""
        return self._mean(self.tangential_velocity_sum_m_per_s)

    @property
    def normalised_standard_error(self) -> np.ndarray:
        """(S, B) standard error of the mean ω/Ω_o, treating samples as independent; NaN below two samples."""
        count = self.sample_count
        mean = self.normalised_velocity
        with np.errstate(invalid="ignore", divide="ignore"):
            variance = (self.normalised_square_sum - count * mean**2) / (count - 1)
            return np.where(count > 1, np.sqrt(np.maximum(variance, 0.0) / count), np.nan)


def slice_profiles(
    position_m: np.ndarray,
    velocity_m_per_s: np.ndarray,
    free: np.ndarray,
    bin_edges_m: np.ndarray,
    heights_m: np.ndarray,
    slice_thickness_m: float,
    rotation_rad_per_s: float,
) -> SliceProfiles:
    """Bin the free particles of one or more snapshots into slices and radial bins.

    Args:
        position_m: (..., N, 3), e.g. one snapshot (N, 3) or T snapshots (T, N, 3).
        velocity_m_per_s: (..., N, 3), the shape of `position_m`.
        free: (N,) True for the particles to include (not fixed to a wall).
        bin_edges_m: (B + 1,) increasing radial edges (m); particles outside them are left out.
        heights_m: (S,) slice centres (m); slices may overlap (a particle then counts in each).
        slice_thickness_m: full thickness of each slice (m).
        rotation_rad_per_s: Ω_o of the outer part (rad/s), nonzero.
    """
    chosen = np.broadcast_to(free, position_m.shape[:-1])
    position, velocity = position_m[chosen], velocity_m_per_s[chosen]
    radius = np.hypot(position[:, 0], position[:, 1])
    tangential = tangential_velocity_m_per_s(position, velocity)
    normalised = tangential / (rotation_rad_per_s * radius)
    bins = np.searchsorted(bin_edges_m, radius, side="right") - 1
    in_bins = (bins >= 0) & (bins < len(bin_edges_m) - 1)
    bin_count = len(bin_edges_m) - 1
    sums = np.zeros((4, len(heights_m), bin_count))
    for index, height in enumerate(heights_m):
        rows = in_bins & (np.abs(position[:, 2] - height) <= 0.5 * slice_thickness_m)
        for quantity, values in enumerate((np.ones(rows.sum()), normalised[rows], normalised[rows] ** 2, tangential[rows])):
            sums[quantity, index] = np.bincount(bins[rows], weights=values, minlength=bin_count)
    return SliceProfiles(
        bin_edges_m=np.asarray(bin_edges_m, float),
        heights_m=np.asarray(heights_m, float),
        slice_thickness_m=float(slice_thickness_m),
        sample_count=sums[0].astype(np.int64),
        normalised_sum=sums[1],
        normalised_square_sum=sums[2],
        tangential_velocity_sum_m_per_s=sums[3],
    )


@dataclasses.dataclass(frozen=True)
class ErrorFunctionFit:
    """The fit ω/Ω_o ≈ ½ + ½ erf((r − R_c)/W) of one radial profile.

    Attributes:
        centre_m, centre_error_m: R_c and its standard error (m).
        width_m, width_error_m: W and its standard error (m).
        residual_rms: root-mean-square of (bin mean − fit) over the fitted bins, in units of ω/Ω_o.
        bins_used: number of populated bins fitted.
        data_range_m: (innermost, outermost) centre of the fitted bins (m).
    """

    centre_m: float
    centre_error_m: float
    width_m: float
    width_error_m: float
    residual_rms: float
    bins_used: int
    data_range_m: tuple[float, float]

    @property
    def centre_in_data(self) -> bool:
        """Whether R_c lies within the fitted bins (otherwise it is extrapolated from the profile's tail)."""
        return self.data_range_m[0] <= self.centre_m <= self.data_range_m[1]

    def __call__(self, radius_m: np.ndarray) -> np.ndarray:
        """The fitted ω/Ω_o at `radius_m`."""
        return error_function_profile(radius_m, self.centre_m, self.width_m)


def _grid_guess(radius_m: np.ndarray, value: np.ndarray, weight: np.ndarray, extent_m: float) -> tuple[float, float]:
    """(R_c, W) of least weighted squares on a grid: R_c within the centre bounds, W from 1/200 to 2 radial ranges."""
    margin = CENTRE_MARGIN * extent_m
    centres = np.linspace(radius_m[0] - margin, radius_m[-1] + margin, GUESS_CENTRES)
    widths = np.geomspace(extent_m / 200.0, 2.0 * extent_m, GUESS_WIDTHS)
    model = error_function_profile(radius_m[None, None, :], centres[:, None, None], widths[None, :, None])
    cost = np.sum(weight * (model - value) ** 2, axis=-1)
    best_centre, best_width = np.unravel_index(np.argmin(cost), cost.shape)
    return float(centres[best_centre]), float(widths[best_width])


def fit_error_function(radius_m: np.ndarray, normalised_velocity: np.ndarray, sample_count: np.ndarray) -> ErrorFunctionFit:
    """Fit ½ + ½ erf((r − R_c)/W) to bin means ω/Ω_o at radii r (B,), weighted by their sample counts (B,).

    Bins without samples (count 0 or NaN mean) are left out. The fit starts from
    the best point of a grid (`_grid_guess`); R_c is bounded to the populated
    bins' range widened by `CENTRE_MARGIN` of it on each side (a centre outside the
    populated bins is an extrapolation: `ErrorFunctionFit.centre_in_data`), W to
    [10⁻⁶, 10] × that range. Raises `BandFitError` with fewer than
    `MIN_FIT_BINS` populated bins, when the least-squares fit fails, when it ends
    on a bound, or when the fitted profile rises by less than `MIN_RISE` across
    the bins (a band outside the range fits any flat profile).
    """
    radius_m, normalised_velocity = np.asarray(radius_m, float), np.asarray(normalised_velocity, float)
    used = (np.asarray(sample_count) > 0) & np.isfinite(normalised_velocity)
    if used.sum() < MIN_FIT_BINS:
        raise BandFitError(f"{int(used.sum())} populated radial bins; at least {MIN_FIT_BINS} are needed")
    radius, value, count = radius_m[used], normalised_velocity[used], np.asarray(sample_count)[used]
    extent = float(radius[-1] - radius[0])
    margin = CENTRE_MARGIN * extent
    bounds = ([radius[0] - margin, 1e-6 * extent], [radius[-1] + margin, 10.0 * extent])
    try:
        (centre, width), covariance = curve_fit(
            error_function_profile, radius, value, p0=_grid_guess(radius, value, count, extent),
            sigma=1.0 / np.sqrt(count), bounds=bounds,
        )
    except (RuntimeError, ValueError) as error:
        raise BandFitError(f"the least-squares fit failed: {error}") from None
    lower, upper = np.asarray(bounds)
    tolerance = 1e-6 * extent
    fitted = np.array([centre, width])
    if np.any(np.isclose(fitted, lower, rtol=0.0, atol=tolerance) | np.isclose(fitted, upper, rtol=0.0, atol=tolerance)):
        raise BandFitError(
            f"the fit ran to a bound (R_c = {centre:.4g} m, W = {width:.4g} m): no band in the range of the "
            f"populated bins, {radius[0]:.4g} to {radius[-1]:.4g} m"
        )
    rise = float(np.ptp(error_function_profile(radius[[0, -1]], centre, width)))
    if rise < MIN_RISE:
        raise BandFitError(
            f"the fitted profile rises by only {rise:.2g} (at least {MIN_RISE:g} needed): no band in the range of "
            f"the populated bins, {radius[0]:.4g} to {radius[-1]:.4g} m"
        )
    errors = np.sqrt(np.diag(covariance))
    residual = value - error_function_profile(radius, centre, width)
    return ErrorFunctionFit(
        centre_m=float(centre),
        centre_error_m=float(errors[0]),
        width_m=float(width),
        width_error_m=float(errors[1]),
        residual_rms=float(math.sqrt(np.mean(residual**2))),
        bins_used=int(used.sum()),
        data_range_m=(float(radius[0]), float(radius[-1])),
    )
