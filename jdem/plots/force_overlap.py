"""Normal force against overlap for pair collisions, in the style of the paper's Fig. 2.

Each collision is drawn as its path in the (δ, f_n) plane while in contact,
over three straight lines of Luding's law (spec section 3): the plastic
(first-loading) branch f = k1 δ, the limit branch f = k2 (δ − δ_f) and the
adhesive branch f = −kc δ. Overlaps are shown in µm, forces in mN.

Figures are built on matplotlib's Agg canvas without pyplot, so no global
state is touched; `draw_force_overlap` draws on any `Axes` (e.g. a notebook's), and
`draw_branch_lines` draws the branch lines alone (e.g. under the contacts of Fig. 3).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from jdem.scenarios.collision import CollisionRecord
from jdem.contact.law import ContactLaw

MICROMETRES_PER_M = 1e6
MILLINEWTONS_PER_N = 1e3
LINE_EXTENT = 1.1  # the branch lines reach 10 % beyond the largest overlap shown
CURVE_COLOURS = ("tab:green", "tab:red", "tab:blue", "tab:orange", "tab:purple", "tab:brown")  # green, red as in Fig. 2
CURVE_MARKERS = ("x", "+", "o", "s", "^", "d")


@dataclasses.dataclass(frozen=True)
class ForceOverlapCurve:
    """One collision's path in the force–overlap plane.

    Attributes:
        label: legend entry.
        overlap_m: δ (m), shape (points,).
        normal_force_N: f_n (N), shape (points,).
    """

    label: str
    overlap_m: np.ndarray
    normal_force_N: np.ndarray

    @staticmethod
    def from_record(label: str, record: CollisionRecord) -> "ForceOverlapCurve":
        """The in-contact steps (δ > 0) of a collision record."""
        overlap = np.asarray(record.overlap_m)
        touching = overlap > 0.0
        return ForceOverlapCurve(label, overlap[touching], np.asarray(record.normal_force_N)[touching])


def in_plot_units(overlap_m: np.ndarray, force_N: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Overlaps in µm and forces in mN."""
    return overlap_m * MICROMETRES_PER_M, force_N * MILLINEWTONS_PER_N


def draw_branch_lines(axes: Axes, law: ContactLaw, effective_diameter_m: float, largest_overlap_m: float) -> None:
    """Draw the k1, k2 and −kc branch lines of `law` (a Luding law), with the axes' limits, labels and title.

    `effective_diameter_m` is the pair's d_eff (m), which sets δ_f = φ_f d_eff; the lines reach
    10 % beyond the larger of `largest_overlap_m` (m) and δ*.
    """
    spring, adhesion = law.spring, law.adhesion
    k1 = float(spring.plastic_stiffness_N_per_m)
    k2 = float(spring.elastic_stiffness_N_per_m)
    kc = float(adhesion.adhesive_stiffness_N_per_m)
    plastic_limit_overlap = float(spring.plastic_limit_overlap_m(effective_diameter_m))
    limit_max_overlap = float(spring.limit_max_overlap_m(effective_diameter_m))
    overlap_axis = np.array([0.0, LINE_EXTENT * max(limit_max_overlap, largest_overlap_m)])
    limit_axis = np.array([k2 * plastic_limit_overlap / (k2 + kc), overlap_axis[1]])  # from where it meets −kc δ

    axes.axhline(0.0, color="0.6", linewidth=0.6)
    axes.plot(*in_plot_units(overlap_axis, k1 * overlap_axis), "--", color="black", linewidth=1.0, label=r"plastic $k_1\delta$")
    axes.plot(
        *in_plot_units(limit_axis, k2 * (limit_axis - plastic_limit_overlap)),
        "-.",
        color="black",
        linewidth=1.0,
        label=r"limit $k_2(\delta-\delta_f)$",
    )
    axes.plot(*in_plot_units(overlap_axis, -kc * overlap_axis), ":", color="black", linewidth=1.2, label=r"adhesive $-k_c\delta$")
    axes.set_xlim(0.0, overlap_axis[1] * MICROMETRES_PER_M)
    axes.set_xlabel(r"overlap $\delta$ (µm)")
    axes.set_ylabel(r"normal force $f_n$ (mN)")
    axes.set_title(rf"$k_1/k_2$ = {k1 / k2:.3g}, $k_c/k_2$ = {kc / k2:.3g}, $\delta_f$ = {plastic_limit_overlap * MICROMETRES_PER_M:.3g} µm")
    axes.grid(True, linewidth=0.3)


def draw_force_overlap(
    axes: Axes,
    curves: list[ForceOverlapCurve],
    law: ContactLaw,
    effective_diameter_m: float,
) -> None:
    """Draw `curves` and the k1, k2 and −kc branch lines of `law` (a Luding law) on `axes`.

    `effective_diameter_m` is the pair's d_eff (m), which sets δ_f = φ_f d_eff.
    """
    largest_overlap = max([0.0] + [float(np.max(c.overlap_m, initial=0.0)) for c in curves])
    draw_branch_lines(axes, law, effective_diameter_m, largest_overlap)
    for index, curve in enumerate(curves):
        axes.plot(
            *in_plot_units(curve.overlap_m, curve.normal_force_N),
            marker=CURVE_MARKERS[index % len(CURVE_MARKERS)],
            color=CURVE_COLOURS[index % len(CURVE_COLOURS)],
            markersize=3.5,
            linewidth=0.8,
            label=curve.label,
        )
    axes.legend(fontsize="small", loc="upper left")


def save_force_overlap_png(
    path: str | Path,
    curves: list[ForceOverlapCurve],
    law: ContactLaw,
    effective_diameter_m: float,
) -> None:
    """Write the force–overlap diagram of `curves` to the PNG file `path`."""
    figure = Figure(figsize=(6.4, 4.8), layout="constrained")
    FigureCanvasAgg(figure)
    draw_force_overlap(figure.add_subplot(), curves, law, effective_diameter_m)
    figure.savefig(path, dpi=150, format="png")
