"""A ring shear tester's sheet: the stress record of a yield-locus test and its Mohr analysis (spec section 10).

Left, the shear stress τ(t) (with the normal stress σ(t) lighter on a twin axis) against time, the
phases of the test shaded in turn and named ("consolidate", "preshear", "relax", "unload", "shear"),
and the reported values as ticks at the right edge: each pre-shear's steady τ_pre and each shear's peak
τ_sh. Right, the yield locus in the (σ, τ) plane, equal scales: the points (σ_sh, τ_sh) and the
pre-shear points with their error bars, the linearized locus, the upper halves of the σ_c circle
(through the origin) and the σ_1 circle (through the mean pre-shear point), the effective yield locus
(the line through the origin at φ_e), and a box with σ_1, σ_c, ffc and its class, φ_e, φ_lin, φ_sf,
τ_c and ρ_b. The numbers come from `jdem.analysis.yield_locus.yield_locus_report`. Agg canvas, no pyplot.
"""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from jdem.analysis.yield_locus import YieldPoint

CIRCLE_POINTS = 200
PRESHEAR_COLOUR = "tab:orange"
SHEAR_COLOUR = "tab:blue"


def _format(value: float | None, digits: str = ".4g") -> str:
    """A report number for the text box: "∞" for None (a non-finite number in the report)."""
    return "∞" if value is None else format(value, digits)


def draw_stress_record(
    axes: Axes,
    time_s: np.ndarray,
    shear_stress_Pa: np.ndarray,
    normal_stress_Pa: np.ndarray,
    phase_index: np.ndarray,
    phase_kinds: Sequence[str],
    points: Sequence[YieldPoint],
) -> None:
    """τ(t) and σ(t) (Pa, (T,) against `time_s` (T,)) with the phases (`phase_index` (T,) into `phase_kinds`)
    shaded in turn and named, and the points' τ_pre and τ_sh as ticks at the right edge."""
    time = np.asarray(time_s, dtype=np.float64)
    phase = np.asarray(phase_index)
    starts = np.concatenate([[0], np.flatnonzero(np.diff(phase)) + 1])
    ends = np.concatenate([starts[1:], [time.shape[0]]])
    for order, (start, end) in enumerate(zip(starts, ends, strict=True)):
        left, right = time[start], time[min(end, time.shape[0] - 1)]
        if order % 2:
            axes.axvspan(left, right, color="0.92", linewidth=0, zorder=0)
        axes.text(0.5 * (left + right), 1.0, phase_kinds[int(phase[start])], transform=axes.get_xaxis_transform(),
                  rotation=90, ha="center", va="top", fontsize="xx-small", color="0.4")
    normal_axes = axes.twinx()
    normal_axes.plot(time, normal_stress_Pa, "-", color="0.65", linewidth=0.8)
    normal_axes.set_ylabel(r"normal stress $\sigma$ (Pa)", color="0.5")
    normal_axes.set_ylim(0.0, None)
    axes.plot(time, shear_stress_Pa, "-", color="k", linewidth=1.0, zorder=3)
    ticks = axes.get_yaxis_transform()  # x in axes units, y in data: ticks at the right edge
    for point in points:
        axes.plot([0.96, 1.0], [point.preshear_shear_Pa] * 2, "-", color=PRESHEAR_COLOUR, linewidth=2.0, transform=ticks)
        axes.plot([0.96, 1.0], [point.shear_Pa] * 2, "-", color=SHEAR_COLOUR, linewidth=2.0, transform=ticks)
    axes.plot([], [], "-", color=PRESHEAR_COLOUR, linewidth=2.0, label=r"pre-shear $\tau_{pre}$")
    axes.plot([], [], "-", color=SHEAR_COLOUR, linewidth=2.0, label=r"shear peak $\tau_{sh}$")
    axes.set_xlim(time[0], time[-1])
    axes.set_ylim(0.0, None)
    axes.set_xlabel("time $t$ (s)")
    axes.set_ylabel(r"shear stress $\tau$ (Pa)")
    axes.grid(True, linewidth=0.3)
    axes.legend(fontsize="x-small", loc="lower right")


def _upper_circle(axes: Axes, centre_Pa: float, radius_Pa: float, label: str, style: str) -> None:
    """The upper half of the Mohr circle of centre (`centre_Pa`, 0) and radius `radius_Pa`."""
    angle = np.linspace(0.0, np.pi, CIRCLE_POINTS)
    axes.plot(centre_Pa + radius_Pa * np.cos(angle), radius_Pa * np.sin(angle), style, linewidth=1.2, label=label)


def draw_mohr_diagram(axes: Axes, points: Sequence[YieldPoint], report: dict) -> None:
    """The yield locus, its Mohr circles and the effective yield locus of `report` (`yield_locus_report`)."""
    mohr, fit, preshear = report["mohr"], report["fit"], report["preshear"]
    axes.errorbar(
        [p.shear_normal_Pa for p in points], [p.shear_Pa for p in points],
        xerr=[p.shear_normal_error_Pa for p in points], yerr=[p.shear_error_Pa for p in points],
        fmt="o", color=SHEAR_COLOUR, markersize=4, capsize=2, label=r"yield points $(\sigma_{sh}, \tau_{sh})$", zorder=4,
    )
    axes.errorbar(
        [p.preshear_normal_Pa for p in points], [p.preshear_shear_Pa for p in points],
        xerr=[p.preshear_normal_error_Pa for p in points], yerr=[p.preshear_shear_error_Pa for p in points],
        fmt="s", color=PRESHEAR_COLOUR, markersize=3, capsize=2, alpha=0.6, label="pre-shear points", zorder=4,
    )
    axes.errorbar(
        preshear["normal_Pa"], preshear["shear_Pa"], xerr=preshear["normal_error_Pa"], yerr=preshear["shear_error_Pa"],
        fmt="D", color="tab:red", markersize=5, capsize=2, label="mean pre-shear point", zorder=5,
    )
    highest_normal = max(preshear["normal_Pa"], *(p.shear_normal_Pa for p in points))
    consolidation = highest_normal if mohr is None else mohr["major_consolidation_stress_Pa"]
    normal = np.linspace(0.0, 1.05 * consolidation, CIRCLE_POINTS)
    axes.plot(normal, fit["friction_slope"] * normal + fit["cohesion_Pa"], "-", color="k", linewidth=1.2,
              label=rf"linearized yield locus: $\varphi_{{lin}}$ = {fit['friction_angle_lin_deg']:.3g}°")
    axes.set_xlabel(r"normal stress $\sigma$ (Pa)")
    axes.set_ylabel(r"shear stress $\tau$ (Pa)")
    axes.grid(True, linewidth=0.3)
    if mohr is None:
        axes.text(0.02, 0.5, report["problem"], transform=axes.transAxes, fontsize="x-small", wrap=True)
        axes.legend(fontsize="x-small", loc="upper left")
        return
    _upper_circle(axes, mohr["unconfined_circle_centre_Pa"], mohr["unconfined_circle_centre_Pa"],
                  r"$\sigma_c$ circle", "-C2")
    _upper_circle(axes, mohr["consolidation_circle_centre_Pa"], mohr["consolidation_circle_radius_Pa"],
                  r"$\sigma_1$ circle", "-C4")
    if mohr["effective_friction_angle_deg"] is not None:
        axes.plot(normal, np.tan(np.radians(mohr["effective_friction_angle_deg"])) * normal, "--", color="0.4",
                  linewidth=1.0, label=rf"effective yield locus: $\varphi_e$ = {mohr['effective_friction_angle_deg']:.3g}°")
    errors = report["mohr_errors"]
    lines = [
        rf"$\sigma_1$ = {_format(consolidation)} ± {_format(errors['major_consolidation_stress_Pa_error'], '.2g')} Pa",
        rf"$\sigma_c$ = {_format(mohr['unconfined_yield_strength_Pa'])} ± "
        rf"{_format(errors['unconfined_yield_strength_Pa_error'], '.2g')} Pa",
        rf"ffc = {_format(mohr['flow_function'], '.3g')} ({mohr['flowability']})",
        rf"$\varphi_e$ = {_format(mohr['effective_friction_angle_deg'], '.3g')}°, "
        rf"$\varphi_{{lin}}$ = {_format(mohr['friction_angle_lin_deg'], '.3g')}°, "
        rf"$\varphi_{{sf}}$ = {_format(mohr['steady_flow_friction_angle_deg'], '.3g')}°",
        rf"$\tau_c$ = {_format(mohr['cohesion_Pa'], '.3g')} ± {_format(errors['cohesion_Pa_error'], '.2g')} Pa",
        rf"$\rho_b$ = {_format(report['bulk_density_kg_per_m3'])} kg/m³",
    ]
    if mohr["preshear_above_locus"]:
        lines.append("pre-shear point above the locus")
    axes.text(0.98, 0.02, "\n".join(lines), transform=axes.transAxes, ha="right", va="bottom", fontsize="x-small",
              bbox={"boxstyle": "round", "facecolor": "white", "edgecolor": "0.6"})
    axes.set_aspect("equal")
    radius = mohr["consolidation_circle_radius_Pa"]
    highest = max(radius, *(p.preshear_shear_Pa for p in points), *(p.shear_Pa for p in points))
    left = min(0.0, mohr["consolidation_circle_centre_Pa"] - radius)
    axes.set_xlim(left, 1.05 * consolidation)
    axes.set_ylim(0.0, max(1.2 * highest, 0.6 * (1.05 * consolidation - left)))  # room for the legend above the circle
    axes.legend(fontsize="x-small", loc="upper left")


def save_yield_locus_png(
    path: str | Path,
    time_s: np.ndarray,
    shear_stress_Pa: np.ndarray,
    normal_stress_Pa: np.ndarray,
    phase_index: np.ndarray,
    phase_kinds: Sequence[str],
    points: Sequence[YieldPoint],
    report: dict,
) -> None:
    """Write the tester's sheet (`draw_stress_record` left, `draw_mohr_diagram` right) to the PNG file `path`.

    Args:
        time_s: (T,) the record's times (s).
        shear_stress_Pa: (T,) the record's shear stress (Pa).
        normal_stress_Pa: (T,) the record's normal stress (Pa).
        phase_index: (T,) int, each row's phase, an index into `phase_kinds`.
        phase_kinds: one str per phase.
        points: the tester's points.
        report: their `yield_locus_report`.
    """
    figure = Figure(figsize=(13.0, 6.0), layout="constrained")
    FigureCanvasAgg(figure)
    record, diagram = figure.subplots(1, 2, width_ratios=(1.2, 1.0))
    draw_stress_record(record, time_s, shear_stress_Pa, normal_stress_Pa, phase_index, phase_kinds, points)
    draw_mohr_diagram(diagram, points, report)
    figure.suptitle(
        rf"yield locus at $\sigma_{{pre}}$ = {report['preshear']['normal_Pa']:.4g} Pa: {len(points)} points",
        fontsize="small",
    )
    figure.savefig(path, dpi=150, format="png")
