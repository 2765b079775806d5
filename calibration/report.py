"""What a calibration writes: `result.json`, `history.csv` and `calibration.png` (docs/calibration.md).

- `result.json`: `adhesive_over_elastic` and `friction_coefficient`, each `{"value",
  "standard_error", "gauss_newton_error", "spread_error", "profile_error", "sample_error", "fitted"}`;
  `correlation`
  (kc–μ); `converged`, `iterations`, `iterations_averaged`, `loss` (the last iteration's misfit),
  `particle_steps`, `forward_run_equivalents` (the cost in forward runs, `ForwardRun`: the starts'
  particle-steps (`start_particle_steps`: the locus cell's pre-shear or a start sweep's members, the
  tester's cells) plus the windows' (differentiated ones at their measured cost against a forward
  window), the tester's iterations', the profile's and the between-sample check's, over the particle-steps
  of the runs that made the targets), `window_run_equivalents`, `profile_run_equivalents`,
  `sample_run_equivalents`, `forward_run` (that unit and where it
  comes from), `wall_s`, `compile_s`, the targets' descriptions and scalings, the settings, the start,
  the locus cell and the tester; `identifiability`: the report of `calibration.identifiability.report`
  (the information's eigenvalues and eigenvectors per target and joint, the best- and worst-fixed
  combinations, the profile, the between-sample check (`sample_check`), whether every parameter is fixed
  to 10 %, the verdict).
- `history.csv`: one row per iteration, the columns of `calibration.loop.IterationRecord` (tuples as
  `;`-separated values).
- `calibration.png`: the termination-locus target with the simulated locus of the last iteration (the
  bins of the average of its windows and their Eq. 5 fit), the tester's targets with the last
  iteration's responses, the parameters' paths with the result's ± 1 standard error, the loss; the
  68 % confidence region in (kc/k2, μ) of each target and the joint one
  (`calibration.identifiability.region_boundary`), the computed misfit profile along the worst-fixed
  direction against the curvature's parabola, and the report's verdict.

All three are written to a temporary and renamed (`jdem.atomic_files.write_bytes_atomically`).
"""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import textwrap
from pathlib import Path
from typing import Any, Sequence

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from jdem.analysis.locus import parabolic_locus_Pa
from jdem.atomic_files import write_bytes_atomically

from calibration.identifiability import ProfilePoint
from calibration.loop import CalibrationEstimate, IterationRecord, Parts, Progress
from calibration.settings import PARAMETER_KEYS, PARAMETERS, CalibrationSettings

RESULT_FILE = "result.json"
HISTORY_FILE = "history.csv"
PLOT_FILE = "calibration.png"
CHECKPOINT_FILE = "calibration.checkpoint.h5"


def history_csv(history: tuple[IterationRecord, ...]) -> bytes:
    """The rows of history.csv."""
    names = [field.name for field in dataclasses.fields(IterationRecord)]
    stream = io.StringIO()
    writer = csv.writer(stream, lineterminator="\n")
    writer.writerow(names)
    for record in history:
        row = []
        for name in names:
            value = getattr(record, name)
            row.append(";".join(f"{item:.9g}" for item in value) if isinstance(value, tuple) else (f"{value:.9g}" if isinstance(value, float) else value))
        writer.writerow(row)
    return stream.getvalue().encode()


FORWARD_RUN_SOURCES = ("target", "config", "tester")


@dataclasses.dataclass(frozen=True)
class ForwardRun:
    """One forward run, the unit of a calibration's cost: what making its targets took.

    Attributes:
        particle_steps: its particle-steps (> 0), the sum over the targets' cells.
        source: "+"-joined, one per cell: "target" (the locus target's `run_particle_steps` column, written by
            `jdem locus`), "config" (a locus target without one, e.g. a measured locus: the locus cell's config run,
            its particles × duration_s / dt), "tester" (the tester's targets: a shear test at each pre-shear stress,
            `calibration.tester_block.TesterProblem.test_particle_steps`).
    """

    particle_steps: int
    source: str

    def __post_init__(self) -> None:
        if self.particle_steps <= 0 or not self.source or any(part not in FORWARD_RUN_SOURCES for part in self.source.split("+")):
            raise ValueError(f"a forward run of {self.particle_steps} particle-steps from {self.source!r}")


def cost(
    history: tuple[IterationRecord, ...], particle_count: int, start_particle_steps: int, unit: ForwardRun,
    profile_particle_steps: int = 0, profile_wall_s: float = 0.0, sample_particle_steps: int = 0, sample_wall_s: float = 0.0,
) -> dict[str, Any]:
    """The cost of the iterations `history` (the locus cell of `particle_count` particles and the tester), from starts
    (the locus cell's pre-shear or sweep, the tester's cells) that took `start_particle_steps`, of the misfit
    profile's forward runs (`profile_particle_steps`, `profile_wall_s`) and of the between-sample check's
    (`sample_particle_steps`, `sample_wall_s`: its samples' starts and runs), in particle-steps and in forward runs
    `unit` (module doc), and their wall time."""
    windows = float(sum(record.forward_equivalent_steps for record in history)) * particle_count
    windows += float(sum(record.tester_forward_equivalent_particle_steps for record in history))
    return {
        "particle_steps": int(sum(record.particle_steps for record in history)) + int(profile_particle_steps) + int(sample_particle_steps),
        "forward_equivalent_particle_steps": windows,
        "start_particle_steps": int(start_particle_steps),
        "profile_particle_steps": int(profile_particle_steps),
        "sample_particle_steps": int(sample_particle_steps),
        "forward_run": dataclasses.asdict(unit),
        "forward_run_equivalents": (windows + start_particle_steps + profile_particle_steps + sample_particle_steps) / unit.particle_steps,
        "window_run_equivalents": windows / unit.particle_steps,
        "profile_run_equivalents": profile_particle_steps / unit.particle_steps,
        "sample_run_equivalents": sample_particle_steps / unit.particle_steps,
        "wall_s": float(sum(record.wall_s for record in history)) + float(profile_wall_s) + float(sample_wall_s),
        "profile_wall_s": float(profile_wall_s),
        "sample_wall_s": float(sample_wall_s),
    }


def result_document(
    result: CalibrationEstimate,
    settings: CalibrationSettings,
    progress: Progress,
    run_cost: dict[str, Any],
    compile_s: float,
    context: dict[str, Any],
) -> dict[str, Any]:
    """The content of result.json (module doc); `run_cost`: `cost`'s; `context`: target, start, cell and units, recorded
    as given."""
    document: dict[str, Any] = {}
    for name in PARAMETERS:
        estimate = result.parameters[name]
        document[PARAMETER_KEYS[name]] = {
            "value": estimate.value,
            "standard_error": estimate.standard_error,
            "gauss_newton_error": estimate.gauss_newton_error,
            "spread_error": estimate.spread_error,
            "profile_error": estimate.profile_error,
            "sample_error": None if np.isnan(estimate.sample_error) else estimate.sample_error,
            "fitted": name in settings.free_parameters,
        }
    document["correlation"] = None if np.isnan(result.correlation) else result.correlation
    document["converged"] = result.converged
    document["iterations"] = progress.iteration
    document["iterations_averaged"] = result.iterations_averaged
    document["loss"] = progress.history[-1].loss
    document |= run_cost
    document["compile_s"] = compile_s
    document["settings"] = dataclasses.asdict(settings)
    return document | context


def write_result(path: Path, document: dict[str, Any]) -> None:
    """result.json, indented."""
    write_bytes_atomically(path, (json.dumps(document, indent=2, default=_json) + "\n").encode(), "the calibration result")


def _json(value: Any) -> Any:
    if isinstance(value, (np.floating, np.integer)):
        return value.item()
    if isinstance(value, (tuple, np.ndarray)):
        return list(value)
    raise TypeError(f"not JSON: {value!r}")


def calibration_png(
    parts: Parts,
    progress: Progress,
    result: CalibrationEstimate,
    regions: Sequence[tuple[str, np.ndarray, np.ndarray]],
    profile: Sequence[ProfilePoint],
    verdict: str,
) -> bytes:
    """The panels of calibration.png (module doc), as PNG bytes.

    Args:
        parts: the calibration's parts (their targets are drawn).
        regions: (label, kc/k2 (M,), μ (M,)) the boundary of each target's 68 % confidence region and the joint
            one, last (`calibration.identifiability.region_boundary`).
        profile: the computed misfit profile along the worst-fixed direction.
        verdict: the identifiability report's verdict.
    """
    top = [name for name, present in (("locus", parts.locus is not None), ("tester", parts.tester is not None)) if present]
    top += ["parameters", "loss"]
    bottom = ["confidence", "misfit", "note"] + ["."] * (len(top) - 3)
    figure = Figure(figsize=(4.0 * len(top), 8.0), layout="constrained")
    FigureCanvasAgg(figure)
    axes = figure.subplot_mosaic([top, bottom])
    if parts.locus is not None:
        _locus_panel(axes["locus"], parts, progress)
    if parts.tester is not None:
        _tester_panel(axes["tester"], parts, progress)
    parameters, loss = axes["parameters"], axes["loss"]
    iterations = [record.iteration for record in progress.history]
    for name, colour, values in (
        ("kc", "tab:purple", [record.kc_over_k2 for record in progress.history]),
        ("mu", "tab:green", [record.mu for record in progress.history]),
    ):
        estimate = result.parameters[name]
        label = r"$k_c/k_2$" if name == "kc" else r"$\mu$"
        parameters.plot(iterations, values, "o-", color=colour, markersize=3, label=f"{label} = {estimate.value:.3g} ± {estimate.standard_error:.2g}")
        if np.isfinite(estimate.standard_error):
            parameters.axhspan(estimate.value - estimate.standard_error, estimate.value + estimate.standard_error, color=colour, alpha=0.15)
    parameters.set_xlabel("iteration")
    parameters.set_ylabel("parameter")
    parameters.legend(fontsize="x-small")
    parameters.grid(True, linewidth=0.3)
    loss.semilogy(iterations, [record.loss for record in progress.history], "o-", color="k", markersize=3)
    loss.set_xlabel("iteration")
    loss.set_ylabel(r"misfit: mean squared standardised residual")
    loss.grid(True, linewidth=0.3)
    _confidence_panel(axes["confidence"], progress, result, regions)
    _profile_panel(axes["misfit"], profile)
    note = axes["note"]
    note.axis("off")
    note.text(0.0, 1.0, textwrap.fill(verdict, 52), va="top", ha="left", fontsize="small", transform=note.transAxes)
    status = "converged" if result.converged else "not converged"
    figure.suptitle(f"calibration: {progress.iteration} iterations, {status}", fontsize="small")
    image = io.BytesIO()
    figure.savefig(image, dpi=120, format="png")
    return image.getvalue()


def _locus_panel(axes, parts: Parts, progress: Progress) -> None:
    """The termination-locus target and the simulated locus of the last iteration with its Eq. 5 fit."""
    assert parts.locus is not None and progress.locus is not None
    target, settings = parts.locus.target, parts.settings
    last = progress.history[-1]
    pressure, shear = progress.locus.last_locus
    axes.scatter(pressure, shear, s=8, color="tab:blue", alpha=0.4, edgecolors="none", label="simulated bins (last iteration)")
    if target.shear_stress_sd_Pa is not None:
        axes.errorbar(target.pressure_Pa, np.abs(target.shear_stress_Pa), yerr=target.shear_stress_sd_Pa, fmt="o", color="k", label="target")
    else:
        axes.plot(target.pressure_Pa, np.abs(target.shear_stress_Pa), "o", color="k", label="target")
    highest = float(max(np.max(target.pressure_Pa), np.max(pressure) if pressure.size else 0.0))
    curve = np.linspace(0.0, highest, 200)
    if np.isfinite(last.friction) and np.isfinite(last.cohesion_Pa):
        axes.plot(curve, np.asarray(parabolic_locus_Pa(curve, last.friction, last.cohesion_Pa, settings.pressure_scale_Pa)), "-",
                  color="tab:red", label=rf"Eq. 5: $\mu^*$ = {last.friction:.3g}, $c_2$ = {last.cohesion_Pa:.3g} N/m²")
    axes.set_xlabel(r"pressure $p$ (N/m²)")
    axes.set_ylabel(r"shear stress $|\tau|$ (N/m²)")
    axes.set_xlim(0.0, 1.05 * highest)
    axes.set_ylim(0.0, None)
    axes.legend(fontsize="x-small", loc="upper left")
    axes.grid(True, linewidth=0.3)
    axes.set_title("termination locus", fontsize="small")


def _tester_panel(axes, parts: Parts, progress: Progress) -> None:
    """The tester's stress targets (pre-shear and yield points, with their errors) and the model's last values;
    the bulk densities in the legend."""
    assert parts.tester is not None
    responses = parts.tester.responses
    model = np.asarray(progress.history[-1].tester_values) if progress.history[-1].tester_values else np.full(len(responses), np.nan)
    stresses = [(i, r) for i, r in enumerate(responses) if r.quantity != "bulk_density"]
    normal = np.array([r.normal_Pa for _, r in stresses])
    axes.errorbar(normal, [r.value for _, r in stresses], yerr=[r.error for _, r in stresses], fmt="o", color="k", label="target")
    axes.plot(normal, model[[i for i, _ in stresses]], "s", color="tab:red", markerfacecolor="none", label="model (last iteration)")
    for index, response in enumerate(responses):
        if response.quantity == "bulk_density":
            axes.plot([], [], " ", label=f"{response.label}: {response.value:.4g} ± {response.error:.2g}, model {model[index]:.4g} kg/m³")
    axes.set_xlabel(r"normal stress $\sigma$ (N/m²)")
    axes.set_ylabel(r"shear stress $\tau$ (N/m²)")
    axes.set_xlim(0.0, None)
    axes.set_ylim(0.0, None)
    axes.legend(fontsize="x-small", loc="upper left")
    axes.grid(True, linewidth=0.3)
    axes.set_title("tester: pre-shear and yield points", fontsize="small")


def _confidence_panel(axes, progress: Progress, result: CalibrationEstimate, regions: Sequence[tuple[str, np.ndarray, np.ndarray]]) -> None:
    """The 68 % confidence regions in (kc/k2, μ): one line per target, the joint one filled, the path and the estimate."""
    colours = ("tab:blue", "tab:orange", "tab:green", "tab:red", "tab:brown")
    for index, (label, kc_over_k2, mu) in enumerate(regions):
        if index == len(regions) - 1:
            axes.fill(kc_over_k2, mu, color="0.6", alpha=0.35, label=f"{label} (68 %)")
        else:
            axes.plot(kc_over_k2, mu, "-", color=colours[index % len(colours)], label=label)
    axes.plot([record.kc_over_k2 for record in progress.history], [record.mu for record in progress.history], ".-",
              color="0.3", linewidth=0.6, markersize=3, label="iterations")
    axes.plot([result.parameters["kc"].value], [result.parameters["mu"].value], "k*", markersize=9, label="estimate")
    axes.set_xscale("log")
    axes.set_xlabel(r"$k_c/k_2$")
    axes.set_ylabel(r"$\mu$")
    axes.set_ylim(0.0, 1.0)
    axes.legend(fontsize="x-small")
    axes.grid(True, linewidth=0.3)


def _profile_panel(axes, profile: Sequence[ProfilePoint]) -> None:
    """The computed misfit along the worst-fixed direction against the curvature's parabola."""
    if not profile:
        axes.axis("off")
        return
    steps = np.array([point.steps for point in profile])
    values = np.array([point.chi_squared for point in profile])
    centre = float(values[np.argmin(np.abs(steps))])
    curve = np.linspace(steps.min(), steps.max(), 100)
    axes.plot(steps, values - centre, "o-", color="k", markersize=4, label="computed")
    axes.plot(curve, curve**2, "--", color="tab:red", label="Gauss-Newton curvature")
    axes.set_xlabel("standard errors along the worst-fixed combination")
    axes.set_ylabel(r"$\Delta\chi^2$")
    axes.legend(fontsize="x-small")
    axes.grid(True, linewidth=0.3)
