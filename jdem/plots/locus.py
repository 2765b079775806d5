"""The termination locus |τ| against p, in the style of the paper's Fig. 5; the loci of a sweep's members.

Each bin on the locus is a point coloured by its strain rate γ̇ (a colour bar,
logarithmic when every γ̇ > 0 and they differ; with its standard errors in p and |τ| as
error bars where the fields have blocks), with the fitted Eq. 5 curve and the
high-pressure line μ* p + χ_f c_f drawn over the pressures they were fitted
to, and optionally the paper's fitted curves: μ* = 0.15, p_f = 200 N/m² and
c2 = 4, 15, 68 N/m² for kc/k2 = 0, 1/10, 1/5 (Sect. 3.3). Stresses in N/m²
(= Pa) as in the paper. `save_loci_png` draws several loci in one diagram (`jdem sweep
--locus-from`): each member's points and its Eq. 5 curve in one colour. Agg canvas, no pyplot.
"""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.colors import LogNorm, Normalize
from matplotlib.figure import Figure

from jdem.analysis.locus import (
    PAPER_PRESSURE_SCALE_PA,
    CohesiveLocusFit,
    LocusPoints,
    ParabolicLocusFit,
    parabolic_locus_Pa,
)

PAPER_FRICTION = 0.15  # μ* of the paper's fits (Sect. 3.3, contact friction 0.01)
PAPER_COHESION_PA = {0.0: 4.0, 0.1: 15.0, 0.2: 68.0}  # c2 of Eq. 5 by kc/k2 (Sect. 3.3)
PAPER_CURVE_COLOURS = ("0.55", "0.35", "0.15")
CURVE_POINTS = 200


def draw_locus(
    axes: Axes,
    points: LocusPoints,
    parabolic: ParabolicLocusFit | None,
    cohesive: CohesiveLocusFit | None,
    paper_curves: bool,
) -> None:
    """Draw the locus points (coloured by γ̇, with a colour bar), the fits that exist, and the paper's curves."""
    rate = points.strain_rate_per_s
    spread = rate.max() > rate.min() > 0.0
    norm = LogNorm(rate.min(), rate.max()) if spread else Normalize(rate.min(), rate.max())
    scatter = axes.scatter(
        points.pressure_Pa, points.shear_stress_Pa, c=rate, norm=norm, cmap="viridis", s=14, edgecolors="none", zorder=3
    )
    if points.shear_stress_sd_Pa is not None and points.pressure_sd_Pa is not None:
        axes.errorbar(
            points.pressure_Pa, points.shear_stress_Pa, xerr=points.pressure_sd_Pa, yerr=points.shear_stress_sd_Pa,
            fmt="none", ecolor="0.6", elinewidth=0.6, zorder=2,
            label=f"standard errors ({points.block_count} blocks)",
        )
    colour_bar = axes.figure.colorbar(scatter, ax=axes)
    colour_bar.set_label(r"strain rate $\dot\gamma$ (1/s)")
    highest = float(np.max(points.pressure_Pa))
    pressure = np.linspace(0.0, highest, CURVE_POINTS)
    if paper_curves:
        for colour, (ratio, cohesion) in zip(PAPER_CURVE_COLOURS, PAPER_COHESION_PA.items()):
            paper = np.asarray(parabolic_locus_Pa(pressure, PAPER_FRICTION, cohesion, PAPER_PRESSURE_SCALE_PA))
            axes.plot(pressure, paper, ":", color=colour, linewidth=1.0,
                      label=rf"paper $k_c/k_2$ = {ratio:g}: $c_2$ = {cohesion:g} N/m²")
    if parabolic is not None:
        form = r"$c_2\min(p/p_f,1)^2$" if parabolic.pressure_scale_fitted else r"$c_2(p/p_f)^2$"
        axes.plot(
            pressure, np.asarray(parabolic.predict_Pa(pressure)), "-", color="tab:red", linewidth=1.5,
            label=rf"$\mu^* p$ + {form}: $\mu^*$ = {parabolic.friction:.3g}, $c_2$ = {parabolic.cohesion_Pa:.3g} N/m², "
            rf"$p_f$ = {parabolic.pressure_scale_Pa:.3g} N/m²",
        )
    if cohesive is not None:
        high = np.linspace(cohesive.min_pressure_Pa, highest, CURVE_POINTS)
        axes.plot(
            high, np.asarray(cohesive.predict_Pa(high)), "--", color="tab:blue", linewidth=1.5,
            label=rf"$\mu^* p + \chi_f c_f$ ($p \geq$ {cohesive.min_pressure_Pa:g}): $\mu^*$ = {cohesive.friction:.3g}, "
            rf"$\chi_f c_f$ = {cohesive.cohesion_Pa:.3g} N/m²",
        )
    axes.set_xlim(0.0, 1.05 * highest)
    axes.set_ylim(0.0, None)
    axes.set_xlabel(r"pressure $p$ (N/m²)")
    axes.set_ylabel(r"shear stress $|\tau|$ (N/m²)")
    axes.set_title(
        rf"{points.count} bins with $\dot\gamma \geq$ {points.min_strain_rate_per_s:.3g} 1/s "
        f"(of {points.candidate_count})"
    )
    axes.grid(True, linewidth=0.3)
    if axes.get_legend_handles_labels()[0]:
        axes.legend(fontsize="x-small", loc="upper left")


def save_locus_png(
    path: str | Path,
    points: LocusPoints,
    parabolic: ParabolicLocusFit | None,
    cohesive: CohesiveLocusFit | None,
    paper_curves: bool,
    title: str,
) -> None:
    """Write the locus diagram (`draw_locus`) with a figure title to the PNG file `path`."""
    figure = Figure(figsize=(7.2, 5.4), layout="constrained")
    FigureCanvasAgg(figure)
    draw_locus(figure.add_subplot(), points, parabolic, cohesive, paper_curves)
    figure.suptitle(title, fontsize="small")
    figure.savefig(path, dpi=150, format="png")


def save_loci_png(
    path: str | Path, loci: Sequence[tuple[str, LocusPoints, ParabolicLocusFit | None]], title: str
) -> None:
    """Write the loci (label, points, Eq. 5 fit or None) in one diagram, one colour each, to the PNG `path`."""
    figure = Figure(figsize=(7.2, 5.4), layout="constrained")
    FigureCanvasAgg(figure)
    axes = figure.add_subplot()
    highest = max((float(np.max(points.pressure_Pa)) for _, points, _ in loci if points.count), default=1.0)
    pressure = np.linspace(0.0, highest, CURVE_POINTS)
    for index, (label, points, fit) in enumerate(loci):
        colour = f"C{index % 10}"
        axes.scatter(points.pressure_Pa, points.shear_stress_Pa, color=colour, s=10, edgecolors="none", zorder=3)
        if fit is None:
            axes.plot([], [], "o", color=colour, label=f"{label}: no fit ({points.count} points)")
        else:
            axes.plot(
                pressure, np.asarray(fit.predict_Pa(pressure)), "-", color=colour, linewidth=1.2,
                label=rf"{label}: $\mu^*$ = {fit.friction:.3g}, $c_2$ = {fit.cohesion_Pa:.3g} N/m²",
            )
    axes.set_xlim(0.0, 1.05 * highest)
    axes.set_ylim(0.0, None)
    axes.set_xlabel(r"pressure $p$ (N/m²)")
    axes.set_ylabel(r"shear stress $|\tau|$ (N/m²)")
    axes.grid(True, linewidth=0.3)
    if loci:
        axes.legend(fontsize="x-small", loc="upper left")
    figure.suptitle(title, fontsize="small")
    figure.savefig(path, dpi=150, format="png")
