"""The shear band of the ring cell: v_φ/(Ω_o r) against r at a few heights, and R_c(z) (paper Sect. 3.1).

Left: the time-averaged profiles (points, with their standard errors) and their
error-function fits ½ + ½ erf((r − R_c)/W) (lines), one colour per height.
Right: the band in the (r, z) plane, R_c(z) with its standard error and the
band R_c ± W/2 shaded, with the split radius and the Fenistein–van Hecke
surface position at the filling height H. Lengths in mm.

Figures are built on matplotlib's Agg canvas without pyplot (no global state).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from matplotlib import colormaps
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from jdem.analysis.band_profile import ErrorFunctionFit, SliceProfiles
from jdem.scenarios.ring_geometry import RingGeometry

MILLIMETRES_PER_M = 1e3
CURVE_POINTS = 300


def draw_profiles(axes: Axes, profiles: SliceProfiles, fits: list[ErrorFunctionFit | None], geometry: RingGeometry) -> None:
    """v_φ/(Ω_o r) against r (mm) per slice, with the fits (a `None` fit draws the points only)."""
    colours = colormaps["viridis"](np.linspace(0.0, 0.9, len(fits)))
    radius = profiles.bin_centres_m * MILLIMETRES_PER_M
    curve = np.linspace(geometry.inner_radius_m, geometry.outer_radius_m, CURVE_POINTS)
    for index, (height, fit) in enumerate(zip(profiles.heights_m, fits)):
        axes.errorbar(
            radius, profiles.normalised_velocity[index], yerr=profiles.normalised_standard_error[index],
            fmt="o", markersize=3.5, capsize=2, color=colours[index], label=f"z = {height * MILLIMETRES_PER_M:.3g} mm",
        )
        if fit is not None:
            axes.plot(curve * MILLIMETRES_PER_M, fit(curve), color=colours[index], linewidth=1.0)
    axes.axvline(geometry.split_radius_m * MILLIMETRES_PER_M, linestyle="--", color="0.4", linewidth=0.8)
    axes.axhline(0.0, color="0.7", linewidth=0.6)
    axes.axhline(1.0, color="0.7", linewidth=0.6)
    axes.set_xlim(geometry.inner_radius_m * MILLIMETRES_PER_M, geometry.outer_radius_m * MILLIMETRES_PER_M)
    axes.set_xlabel("r (mm)")
    axes.set_ylabel(r"$v_\phi / (\Omega_o r)$")
    axes.set_title(r"profiles and fits $\frac{1}{2} + \frac{1}{2}\,\mathrm{erf}((r - R_c)/W)$")
    axes.grid(True, linewidth=0.3)
    axes.legend(fontsize="small", loc="lower right")


def draw_band(
    axes: Axes,
    profiles: SliceProfiles,
    fits: list[ErrorFunctionFit | None],
    geometry: RingGeometry,
    filling_height_m: float,
    surface_centre_m: float,
) -> None:
    """R_c(z) ± its standard error and R_c ± W/2 against z (mm), the split, H and the Fenistein–van Hecke R_c(H)."""
    fitted = [(height, fit) for height, fit in zip(profiles.heights_m, fits) if fit is not None]
    height = np.array([h for h, _ in fitted]) * MILLIMETRES_PER_M
    centre = np.array([fit.centre_m for _, fit in fitted]) * MILLIMETRES_PER_M
    centre_error = np.array([fit.centre_error_m for _, fit in fitted]) * MILLIMETRES_PER_M
    half_width = 0.5 * np.array([fit.width_m for _, fit in fitted]) * MILLIMETRES_PER_M
    axes.fill_betweenx(height, centre - half_width, centre + half_width, color="tab:blue", alpha=0.2, label=r"$R_c \pm W/2$")
    axes.errorbar(centre, height, xerr=centre_error, fmt="o-", color="tab:blue", markersize=4, capsize=2, label=r"$R_c(z)$")
    surface = surface_centre_m * MILLIMETRES_PER_M
    axes.plot(
        [surface], [filling_height_m * MILLIMETRES_PER_M], "*", color="tab:red", markersize=11,
        label=rf"Fenistein–van Hecke $R_c(H)$ = {surface:.3g} mm",
    )
    axes.axhline(filling_height_m * MILLIMETRES_PER_M, linestyle=":", color="0.4", linewidth=0.8, label="filling height H")
    axes.axvline(geometry.split_radius_m * MILLIMETRES_PER_M, linestyle="--", color="0.4", linewidth=0.8, label=r"split $R_s$")
    inner, outer = geometry.inner_radius_m * MILLIMETRES_PER_M, geometry.outer_radius_m * MILLIMETRES_PER_M
    for wall in (inner, outer):
        axes.axvline(wall, color="0.2", linewidth=1.5)
    margin = 0.03 * (outer - inner)
    axes.set_xlim(min(inner, surface) - margin, outer + margin)
    axes.set_ylim(0.0, 1.1 * filling_height_m * MILLIMETRES_PER_M)
    axes.set_xlabel("r (mm)")
    axes.set_ylabel("z (mm)")
    axes.set_title("band centre and width (walls: solid lines)")
    axes.grid(True, linewidth=0.3)
    axes.legend(fontsize="small", loc="best")


def save_band_profile_png(
    path: str | Path,
    profiles: SliceProfiles,
    fits: list[ErrorFunctionFit | None],
    geometry: RingGeometry,
    filling_height_m: float,
    surface_centre_m: float,
    title: str,
) -> None:
    """Write the profiles (left) and the band R_c(z) (right) to the PNG `path`."""
    figure = Figure(figsize=(12.0, 5.0), layout="constrained")
    FigureCanvasAgg(figure)
    left, right = figure.subplots(1, 2)
    draw_profiles(left, profiles, fits, geometry)
    draw_band(right, profiles, fits, geometry, filling_height_m, surface_centre_m)
    figure.suptitle(title)
    figure.savefig(path, dpi=150, format="png")
