"""Calibration targets: a measured (or simulated) termination locus read from a CSV file.

A target is P points (p, τ), optionally with a standard deviation of τ, read from a CSV whose
header names each column with its unit:

- pressure (one of): `pressure_<u>`, `mean_stress_<u>` (the mean stress p = tr σ / 3) or
  `normal_stress_<u>` (σ_n on the shear plane, what a ring shear tester reports);
- shear stress: `shear_stress_<u>`;
- optional: `shear_stress_sd_<u>`, the standard deviation of each shear stress;

with the unit `<u>` one of `Pa`, `kPa`, `MPa` (case as written: `mPa` would be millipascal and
is refused, not guessed). Every other column is ignored, so the CSV that `jdem locus --out`
writes (`jdem.runs.csv_files.LOCUS_CSV_COLUMNS`: `pressure_Pa`, `shear_stress_Pa`,
`strain_rate_per_s`, `r_m`, ...) is a valid target as it stands. Blank lines and lines whose
first cell starts with `#` are skipped (before or after the header). A column
`run_particle_steps` (`jdem locus` writes it: the particle-steps of the run the locus comes
from, the unit of a calibration's cost) is read into `Target.run_particle_steps`: empty cells
mean "not known", and the others must be one positive integer on every row.

Values are converted to Pa on reading; the `Target` keeps the columns' names and units as read.
A column whose name is a known quantity followed by a single token that is not a unit
(`pressure_psi`, `shear_stress_kpa`) or by no unit at all (`pressure`) is an error, not an
extra column: a target is never rescaled silently.

**Normal stress against mean pressure.** The model's locus (`jdem.analysis.locus.LocusBins`,
`jdem locus`) is |τ| against the mean stress p = tr σ / 3 of each bin. A ring shear tester
states the normal stress σ_n on the shear plane, which is not p (their relation depends on the
intermediate principal stress and the stress state of the sheared zone). `read_target` records
which one the file states (`Target.pressure_kind`: "mean" for `pressure_*` and `mean_stress_*`,
"normal" for `normal_stress_*`) and converts nothing; the objective compares the target's
pressure with the bins' p as they stand, and deciding what to do with a "normal" target (accept
it as p, or convert it by a stated relation) is left to the caller (`jdem calibrate`), which must
say what it did.

Errors are `jdem.errors.ConfigError`s (the command line's exit code 2) whose message names the
file, the row (the 1-based data row and its line in the file, or "header") and the column:
a missing pressure or shear-stress column (listing the columns found and the names accepted),
two pressure columns, an unknown or missing unit, a value that is not a number or not finite, a
negative pressure, a standard deviation that is not positive, and fewer points than
`min_points` (default 3: more points than the two parameters kc/k2 and μ).

This module imports no JAX.
"""

from __future__ import annotations

import csv
import dataclasses
import math
from pathlib import Path

import numpy as np

from jdem.errors import ConfigError
from jdem.runs.csv_files import RUN_PARTICLE_STEPS_COLUMN

# Unit suffix → factor to Pa. Case matters (mPa is not MPa).
STRESS_UNITS: dict[str, float] = {"Pa": 1.0, "kPa": 1.0e3, "MPa": 1.0e6}
# Column stem → (quantity, pressure kind or None). Longest stems first, so that
# `shear_stress_sd_Pa` is not read as `shear_stress` with the unit "sd_Pa".
PRESSURE_STEMS: dict[str, str] = {"pressure": "mean", "mean_stress": "mean", "normal_stress": "normal"}
SHEAR_STEM = "shear_stress"
SD_STEM = "shear_stress_sd"
_STEMS: tuple[tuple[str, str], ...] = tuple(
    sorted(
        [(stem, "pressure") for stem in PRESSURE_STEMS] + [(SHEAR_STEM, "shear"), (SD_STEM, "sd")],
        key=lambda item: -len(item[0]),
    )
)
DEFAULT_MIN_POINTS = 3


@dataclasses.dataclass(frozen=True)
class Column:
    """A target column as read: its name in the header, its position, its unit and the factor to Pa."""

    name: str
    index: int
    unit: str

    @property
    def factor_to_Pa(self) -> float:
        return STRESS_UNITS[self.unit]


@dataclasses.dataclass(frozen=True, eq=False)
class Target:
    """A termination locus to fit: P points in Pa, in the order of the file.

    Attributes:
        pressure_Pa: (P,) the pressure of each point (Pa), >= 0; the mean stress or the normal
            stress, as `pressure_kind` says.
        shear_stress_Pa: (P,) the shear stress of each point (Pa), as read (the objective uses |τ|).
        shear_stress_sd_Pa: (P,) its standard deviation (Pa), > 0, or None where the file gives none.
        source: the file read (None for a target built in memory).
        pressure_kind: "mean" (p = tr σ / 3, the model's locus) or "normal" (σ_n on the shear plane).
        pressure_column, shear_column, sd_column: the columns as read (name and unit; None where
            absent or built in memory).
        scalings: what was done to the values since reading, in order (`calibration.units.scaled`
            appends a `StressScaling.description`); empty for a target in its file's units.
        run_particle_steps: the particle-steps of the run that made the target (its
            `run_particle_steps` column), None if it does not say (a measured locus).
    """

    pressure_Pa: np.ndarray
    shear_stress_Pa: np.ndarray
    shear_stress_sd_Pa: np.ndarray | None = None
    source: Path | None = None
    pressure_kind: str = "mean"
    pressure_column: Column | None = None
    shear_column: Column | None = None
    sd_column: Column | None = None
    scalings: tuple[str, ...] = ()
    run_particle_steps: int | None = None

    def __post_init__(self) -> None:
        pressure = np.asarray(self.pressure_Pa, dtype=np.float64)
        shear = np.asarray(self.shear_stress_Pa, dtype=np.float64)
        if pressure.ndim != 1 or shear.shape != pressure.shape:
            raise ConfigError(
                "target", f"pressure {pressure.shape}, shear stress {shear.shape}", "two (P,) arrays of one length"
            )
        object.__setattr__(self, "pressure_Pa", pressure)
        object.__setattr__(self, "shear_stress_Pa", shear)
        if self.shear_stress_sd_Pa is not None:
            sd = np.asarray(self.shear_stress_sd_Pa, dtype=np.float64)
            if sd.shape != pressure.shape:
                raise ConfigError("target", f"standard deviation {sd.shape}", f"a ({pressure.size},) array")
            object.__setattr__(self, "shear_stress_sd_Pa", sd)
        if self.pressure_kind not in ("mean", "normal"):
            raise ConfigError("pressure_kind", self.pressure_kind, '"mean" or "normal"')

    @property
    def count(self) -> int:
        """P, the number of points."""
        return int(self.pressure_Pa.size)

    @property
    def pressure_range_Pa(self) -> tuple[float, float]:
        """(smallest, largest) pressure of the points (Pa)."""
        return float(self.pressure_Pa.min()), float(self.pressure_Pa.max())

    def describe(self) -> str:
        """One line: how many points, from where, in which units, over which pressures."""
        where = str(self.source) if self.source is not None else "memory"
        columns = ", ".join(
            f"{column.name}" for column in (self.pressure_column, self.shear_column, self.sd_column) if column
        )
        low, high = self.pressure_range_Pa if self.count else (math.nan, math.nan)
        pressure = "mean stress p" if self.pressure_kind == "mean" else "normal stress σ_n (not the model's mean p)"
        text = f"{self.count} points from {where}" + (f" ({columns})" if columns else "")
        text += f"; pressure is the {pressure}, {low:.6g} to {high:.6g} Pa"
        return text + "".join(f"; {step}" for step in self.scalings)


def target_error(path: Path, row: str, column: str, value: object, allowed: str, problem: str) -> ConfigError:
    """The error of a target file: names the file, the row ("header", or the data row and its line) and the column."""
    return ConfigError(
        f"target {path}", value, allowed, f"target {path}, row {row}, column {column!r}: {problem} (allowed: {allowed})"
    )


def _accepted_names() -> str:
    pressure = ", ".join(f"{stem}_<unit>" for stem in PRESSURE_STEMS)
    units = "/".join(STRESS_UNITS)
    return f"pressure: one of {pressure}; shear: {SHEAR_STEM}_<unit>; optional {SD_STEM}_<unit>; <unit> = {units}"


def _classify(name: str) -> tuple[str, str, str | None] | None:
    """(quantity, stem, unit or None if the rest is not a unit) of a header name, or None for an extra column.

    A known stem followed by nothing or by one token (no underscore) is a stress column whose
    token must be a unit; a stem followed by more (`shear_stress_error_Pa`) is an extra column.
    """
    for stem, quantity in _STEMS:
        if name == stem:
            return quantity, stem, None
        if name.startswith(stem + "_"):
            rest = name[len(stem) + 1 :]
            if "_" in rest:
                continue
            return quantity, stem, rest
    return None


def _header_columns(path: Path, header: list[str]) -> tuple[Column, str, Column, Column | None]:
    """The pressure column and its kind, the shear column and the sd column (or None) of `header`."""
    found: dict[str, list[tuple[Column, str]]] = {"pressure": [], "shear": [], "sd": []}
    for index, raw in enumerate(header):
        name = raw.strip()
        classified = _classify(name)
        if classified is None:
            continue
        quantity, stem, unit = classified
        if unit not in STRESS_UNITS:
            hint = ""
            if unit is not None and unit.lower() in {u.lower() for u in STRESS_UNITS}:
                hint = f" (units are case-sensitive: {unit!r} is not one of {', '.join(STRESS_UNITS)})"
            problem = f"no unit: name it {stem}_Pa or {stem}_kPa" if unit is None else f"unknown unit {unit!r}{hint}"
            raise target_error(path, "header", name, name, f"{stem}_<unit>, <unit> = {'/'.join(STRESS_UNITS)}", problem)
        found[quantity].append((Column(name, index, unit), stem))
    names = [raw.strip() for raw in header]
    for quantity, label in (("pressure", "pressure"), ("shear", "shear stress")):
        if not found[quantity]:
            column = "pressure_Pa" if quantity == "pressure" else "shear_stress_Pa"
            raise target_error(
                path, "header", column, names, _accepted_names(),
                f"no {label} column; the header has {', '.join(map(repr, names)) or 'no columns'}",
            )
    for quantity in found:
        if len(found[quantity]) > 1:
            both = [column.name for column, _ in found[quantity]]
            raise target_error(
                path, "header", both[1], both, _accepted_names(),
                f"{len(both)} columns for one quantity ({', '.join(both)}): keep one",
            )
    (pressure, stem), = found["pressure"]
    shear = found["shear"][0][0]
    sd = found["sd"][0][0] if found["sd"] else None
    return pressure, PRESSURE_STEMS[stem], shear, sd


def cell_number(path: Path, where: str, cells: list[str], index: int, name: str) -> float:
    """The finite number in cell `index` of a data row (`where`: "row (line)") of `path`, the column `name`;
    raises `target_error` for an empty or non-numeric cell or one that is not finite."""
    cell = cells[index].strip() if index < len(cells) else ""
    try:
        value = float(cell)
    except ValueError:
        shown = "an empty cell" if not cell else f"{cell!r}"
        raise target_error(path, where, name, cell, "a number", f"{shown} is not a number") from None
    if not math.isfinite(value):
        raise target_error(path, where, name, cell, "a finite number", f"{cell!r} is not finite")
    return value


def csv_rows(path: Path) -> list[tuple[int, list[str]]]:
    """(line number, cells) of every non-blank, non-comment line."""
    try:
        with path.open(newline="", encoding="utf-8-sig") as stream:
            lines = list(csv.reader(stream))
    except FileNotFoundError as error:
        raise ConfigError("--target", str(path), "an existing CSV file", f"target {path}: no such file") from error
    except (OSError, UnicodeDecodeError, csv.Error) as error:
        raise ConfigError("--target", str(path), "a readable CSV file", f"target {path}: cannot read it: {error}") from error
    kept = []
    for number, cells in enumerate(lines, start=1):
        if not cells or all(not cell.strip() for cell in cells) or cells[0].lstrip().startswith("#"):
            continue
        kept.append((number, cells))
    return kept


def _run_particle_steps(path: Path, header: list[str], data: list[tuple[int, list[str]]]) -> int | None:
    """The one positive integer of the `run_particle_steps` column (empty cells: unknown), None without one."""
    names = [name.strip() for name in header]
    if RUN_PARTICLE_STEPS_COLUMN not in names:
        return None
    index = names.index(RUN_PARTICLE_STEPS_COLUMN)
    found: int | None = None
    for row, (line, cells) in enumerate(data, start=1):
        cell = cells[index].strip() if index < len(cells) else ""
        if not cell:
            continue
        if not (cell.isdigit() and int(cell) > 0):
            raise target_error(path, f"{row} (line {line})", RUN_PARTICLE_STEPS_COLUMN, cell, "a positive integer", f"{cell!r} is not a positive integer")
        if found is not None and int(cell) != found:
            raise target_error(
                path, f"{row} (line {line})", RUN_PARTICLE_STEPS_COLUMN, cell, "one value on every row",
                f"{cell} differs from the {found} of the rows above (one target, one run)",
            )
        found = int(cell)
    return found


def read_target(path: str | Path, min_points: int = DEFAULT_MIN_POINTS, drop_tensile: bool = False) -> Target:
    """The target in the CSV file `path`, in Pa (see the module docstring for the format and the errors).

    Args:
        path: the CSV file.
        min_points: the fewest points accepted (the number of parameters to fit plus one, or more).
        drop_tensile: leave out the rows with a negative pressure (the tensile bins near the free surface
            that `jdem locus` lists for a cohesive run) instead of refusing the file; how many is
            recorded in `Target.scalings`.

    Raises:
        ConfigError: naming the file, the row ("header" or the 1-based data row and its line) and the column.
    """
    path = Path(path)
    rows = csv_rows(path)
    if not rows:
        raise target_error(path, "header", "pressure_Pa", "", _accepted_names(), "the file is empty (no header)")
    (_, header), data = rows[0], rows[1:]
    pressure_column, kind, shear_column, sd_column = _header_columns(path, header)
    columns = [column for column in (pressure_column, shear_column, sd_column) if column is not None]
    values: dict[str, list[float]] = {column.name: [] for column in columns}
    tensile = 0
    for row, (line, cells) in enumerate(data, start=1):
        where = f"{row} (line {line})"
        if drop_tensile and _is_negative(cells, pressure_column):
            tensile += 1
            continue
        for column in columns:
            value = cell_number(path, where, cells, column.index, column.name)
            cell = cells[column.index].strip()
            if column is pressure_column and value < 0.0:
                raise target_error(
                    path, where, column.name, value, "a pressure >= 0",
                    f"negative pressure {cell} (a tensile bin of a cohesive run? --drop-tensile leaves such rows out)",
                )
            if column is sd_column and value <= 0.0:
                raise target_error(
                    path, where, column.name, value, "a standard deviation > 0",
                    f"standard deviation {cell} is not positive",
                )
            values[column.name].append(value * column.factor_to_Pa)
    kept = len(data) - tensile
    if kept < min_points:
        raise target_error(
            path, f"{len(data)} (the last)" if data else "header", pressure_column.name, kept,
            f"at least {min_points} points (more points than parameters)",
            f"{kept} data row{'s' if kept != 1 else ''}{' with p >= 0' if tensile else ''}, fewer than the {min_points} needed",
        )
    return Target(
        pressure_Pa=np.array(values[pressure_column.name]),
        shear_stress_Pa=np.array(values[shear_column.name]),
        shear_stress_sd_Pa=np.array(values[sd_column.name]) if sd_column is not None else None,
        source=path,
        pressure_kind=kind,
        pressure_column=pressure_column,
        shear_column=shear_column,
        sd_column=sd_column,
        scalings=(f"left out {tensile} rows with a negative (tensile) pressure",) if tensile else (),
        run_particle_steps=_run_particle_steps(path, header, data),
    )


def _is_negative(cells: list[str], column: Column) -> bool:
    """Whether the row's pressure cell reads as a negative number (anything else is checked as usual)."""
    try:
        return float(cells[column.index]) < 0.0
    except (ValueError, IndexError):
        return False


def binned(target: Target, bin_count: int) -> Target:
    """The target averaged in `bin_count` pressure bins of (nearly) equal point counts, sorted by pressure.

    A target of many scattered points (the CSV of `jdem locus`, one row per coarse-graining bin)
    gives a jagged interpolant whose slope is noise; its bin means are a smooth locus. Each bin's
    pressure and |τ| are the means of its points. A standard deviation, where the target has them,
    becomes the mean of its points' (Σ sd / n): the bound on the standard deviation of their mean
    whatever their correlation, reached when they move together. The neighbouring bins of a
    coarse-grained locus fluctuate together (docs/averaging.md, "Standard errors"), and √Σ sd² / n,
    right for independent points, would understate it by up to √n. The step is recorded in
    `Target.scalings`.
    """
    if not (isinstance(bin_count, int) and 1 <= bin_count <= target.count):
        raise ConfigError("target bins", bin_count, f"an integer from 1 to the target's {target.count} points")
    order = np.argsort(target.pressure_Pa, kind="stable")
    groups = np.array_split(order, bin_count)
    pressure = np.array([target.pressure_Pa[group].mean() for group in groups])
    shear = np.array([np.abs(target.shear_stress_Pa[group]).mean() for group in groups])
    sd = None
    if target.shear_stress_sd_Pa is not None:
        sd = np.array([target.shear_stress_sd_Pa[group].mean() for group in groups])
    of_sd = "" if sd is None else ", standard deviations their points' mean (correlated points)"
    step = f"averaged {target.count} points into {bin_count} pressure bins of equal counts (means of p and |τ|{of_sd})"
    return dataclasses.replace(target, pressure_Pa=pressure, shear_stress_Pa=shear, shear_stress_sd_Pa=sd, scalings=(*target.scalings, step))
