"""The shear band's state against pressure (paper Sect. 3.2 and Fig. 3a).

The bins that shear (γ̇ ≥ γ̇_c with a valid strain rate, as on the locus) are grouped into
pressure classes [low, high) (Pa). Per class: the bins' mean volume fraction ν, over all of them
and over those at least `surface_margin_m` below the column's free surface (whose kernel stays
in the material: docs/averaging.md; the selections are `jdem.analysis.locus`'s), the median inertial number I = γ̇ d̄ / √(p/ρ_p), and the
bins' mean overlap and mean normal force per contact (the paper's Fig. 3a quantities).
Means are over bins, each bin weighted once. numpy, for reports.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from jdem.analysis.coarse_graining import ToroidalFields
from jdem.analysis.locus import below_surface_bins, sheared_bins

PAPER_FIGURE_PRESSURE_CLASSES_PA = ((10.0, 50.0), (50.0, 100.0), (100.0, 200.0), (200.0, 400.0))
SURFACE_MARGIN_KERNEL_WIDTHS = 2.0  # bins 2 w_z below the surface: 98 % of a Gaussian kernel in the material (docs/averaging.md)


@dataclasses.dataclass(frozen=True)
class BandState:
    """The band's bins with low ≤ p < high; NaN where a class has no bin.

    Attributes:
        pressure_range_Pa: (low, high).
        bins: band bins in the class.
        volume_fraction: their mean ν.
        bins_below_surface: those at least the surface margin below the free surface.
        volume_fraction_below_surface: their mean ν.
        inertial_number_median: median I of the class's bins.
        mean_overlap_m: mean over the bins of the mean overlap δ per contact (m).
        mean_normal_force_N: mean over the bins of the mean f_n per contact (N).
    """

    pressure_range_Pa: tuple[float, float]
    bins: int
    volume_fraction: float
    bins_below_surface: int
    volume_fraction_below_surface: float
    inertial_number_median: float
    mean_overlap_m: float
    mean_normal_force_N: float

    def as_dict(self) -> dict[str, object]:
        """For JSON: NaN as None."""
        return {key: (None if isinstance(value, float) and math.isnan(value) else value)
                for key, value in dataclasses.asdict(self).items()}


def inertial_number(fields: ToroidalFields, mean_diameter_m: float, particle_density_kg_per_m3: float) -> np.ndarray:
    """(Nr, Nz) I = γ̇ d̄ / √(p/ρ_p) (0 where p ≤ 0)."""
    pressure = np.asarray(fields.pressure_Pa)
    root = np.sqrt(np.maximum(pressure, 0.0) / particle_density_kg_per_m3)
    rate = np.asarray(fields.strain_rate_per_s) * mean_diameter_m
    return np.divide(rate, root, out=np.zeros_like(rate), where=root > 0.0)


def band_state_by_pressure(
    fields: ToroidalFields,
    min_strain_rate_per_s: float,
    surface_margin_m: float,
    mean_diameter_m: float,
    particle_density_kg_per_m3: float,
    pressure_classes_Pa: tuple[tuple[float, float], ...] = PAPER_FIGURE_PRESSURE_CLASSES_PA,
) -> list[BandState]:
    """The band's state in each pressure class (one `BandState` per class, in order)."""
    pressure = np.asarray(fields.pressure_Pa)
    band = sheared_bins(fields, min_strain_rate_per_s)
    below_surface = below_surface_bins(fields, surface_margin_m)
    inertial = inertial_number(fields, mean_diameter_m, particle_density_kg_per_m3)
    fraction, overlap, force = (np.asarray(values) for values in
                                (fields.volume_fraction, fields.mean_overlap_m, fields.mean_normal_force_N))

    def mean(values: np.ndarray, chosen: np.ndarray) -> float:
        return float(np.mean(values[chosen])) if chosen.any() else math.nan

    states = []
    for low, high in pressure_classes_Pa:
        chosen = band & (pressure >= low) & (pressure < high)
        deep = chosen & below_surface
        states.append(BandState(
            pressure_range_Pa=(float(low), float(high)), bins=int(chosen.sum()), volume_fraction=mean(fraction, chosen),
            bins_below_surface=int(deep.sum()), volume_fraction_below_surface=mean(fraction, deep),
            inertial_number_median=float(np.median(inertial[chosen])) if chosen.any() else math.nan,
            mean_overlap_m=mean(overlap, chosen), mean_normal_force_N=mean(force, chosen),
        ))
    return states
