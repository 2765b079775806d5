"""The band's state by pressure class (jdem.analysis.band_state) against a per-bin loop on a hand-made grid."""

from __future__ import annotations

import math

import numpy as np
import pytest

from jdem.analysis.band_state import band_state_by_pressure, inertial_number
from jdem.analysis.coarse_graining import ToroidalFields

SHAPE = (4, 8)  # 4 radial columns, 8 heights of 1 mm
HEIGHT_M = (np.arange(8) + 0.5) * 1e-3
MIN_RATE_PER_S = 0.5
DIAMETER_M, DENSITY_KG_PER_M3 = 2e-3, 2000.0
CLASSES_PA = ((0.0, 50.0), (50.0, 150.0), (150.0, 400.0), (400.0, 500.0))


def bed_fields() -> ToroidalFields:
    """A bed of ν = 0.64 up to 6 mm (the surface at 6 mm: ν halves between the 5.5 and 6.5 mm centres), empty above."""
    rng = np.random.default_rng(2)
    fraction = np.where(HEIGHT_M[None, :] < 6e-3, 0.64, 0.0) + np.zeros(SHAPE)
    fraction[:, 5] = 0.5  # the top layer, partly in air
    occupied = fraction > 0.0
    pressure = np.where(occupied, 300.0 * (6e-3 - HEIGHT_M[None, :]) / 6e-3 + 10.0 * np.arange(4)[:, None], 0.0)
    rate = np.where(occupied, rng.uniform(0.0, 1.0, SHAPE), 0.0)
    valid = occupied.copy()
    valid[2, 1] = False  # a bin without a valid strain rate is not in the band even if it shears
    rate[2, 1] = 1.0
    grid, tensor = np.zeros(SHAPE), np.zeros(SHAPE + (3, 3))
    zeros = {name: grid for name in ("inside_fraction", "bulk_density_kg_per_m3", "coordination_number",
                                      "angular_velocity_rad_per_s", "shear_plane_angle_rad", "shear_stress_Pa",
                                      "deviatoric_stress_Pa", "deviatoric_invariant_Pa")}
    zeros |= {name: tensor for name in ("stress_contact_normal_Pa", "stress_contact_tangential_Pa", "stress_kinetic_Pa", "stress_Pa")}
    return ToroidalFields(
        radius_m=np.array([0.030, 0.032, 0.034, 0.036]), height_m=HEIGHT_M, snapshot_count=np.asarray(3.0),
        occupied=occupied, volume_fraction=fraction + 0.01 * rng.uniform(size=SHAPE) * occupied,
        mean_overlap_m=rng.uniform(1e-6, 3e-5, SHAPE), mean_normal_force_N=rng.uniform(1e-4, 2e-3, SHAPE),
        velocity_m_per_s=np.zeros(SHAPE + (3,)), strain_rate_per_s=rate, strain_rate_valid=valid, pressure_Pa=pressure,
        **zeros,
    )


def test_inertial_number_is_strain_rate_times_diameter_over_the_pressure_velocity():
    fields = bed_fields()
    inertial = inertial_number(fields, DIAMETER_M, DENSITY_KG_PER_M3)
    r, z = 1, 2
    expected = fields.strain_rate_per_s[r, z] * DIAMETER_M / math.sqrt(fields.pressure_Pa[r, z] / DENSITY_KG_PER_M3)
    assert inertial[r, z] == pytest.approx(expected, rel=1e-12)
    assert np.all(inertial[~fields.occupied] == 0.0)  # p = 0: no division


@pytest.mark.parametrize("margin_m", [0.0, 1.5e-3])
def test_band_state_matches_a_loop_over_the_bins(margin_m):
    fields = bed_fields()
    states = band_state_by_pressure(fields, MIN_RATE_PER_S, margin_m, DIAMETER_M, DENSITY_KG_PER_M3, CLASSES_PA)
    assert [state.pressure_range_Pa for state in states] == list(CLASSES_PA)
    surface_m = 5.85e-3  # ν falls to half of ~0.645 at 5.8-5.9 mm, between the 5.5 mm (ν ≈ 0.5) and 6.5 mm (0) centres
    for state, (low, high) in zip(states, CLASSES_PA):
        chosen, deep = [], []
        for r in range(SHAPE[0]):
            for z in range(SHAPE[1]):
                p = fields.pressure_Pa[r, z]
                if fields.occupied[r, z] and fields.strain_rate_valid[r, z] and fields.strain_rate_per_s[r, z] >= MIN_RATE_PER_S \
                        and low <= p < high:
                    chosen.append((r, z))
                    if HEIGHT_M[z] <= surface_m - margin_m:  # no bin centre within 0.05 mm of surface - margin
                        deep.append((r, z))
        assert state.bins == len(chosen)
        if not chosen:
            assert math.isnan(state.volume_fraction) and state.as_dict()["volume_fraction"] is None
            continue
        assert state.volume_fraction == pytest.approx(np.mean([fields.volume_fraction[b] for b in chosen]))
        assert state.mean_overlap_m == pytest.approx(np.mean([fields.mean_overlap_m[b] for b in chosen]))
        assert state.mean_normal_force_N == pytest.approx(np.mean([fields.mean_normal_force_N[b] for b in chosen]))
        inertial = inertial_number(fields, DIAMETER_M, DENSITY_KG_PER_M3)
        assert state.inertial_number_median == pytest.approx(np.median([inertial[b] for b in chosen]))
        assert state.bins_below_surface == len(deep)
        if deep:
            assert state.volume_fraction_below_surface == pytest.approx(np.mean([fields.volume_fraction[b] for b in deep]))
        if margin_m == 0.0:
            assert state.bins_below_surface == state.bins  # every band bin lies below the surface itself
    if margin_m > 0.0:
        assert sum(state.bins for state in states) > sum(state.bins_below_surface for state in states)
