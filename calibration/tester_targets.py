"""A ring shear tester's data as calibration targets: yield loci with their pre-shear points, and the bulk density.

A lab's ring shear tester (Schulze; ASTM D6773) reports, for each pre-shear normal stress σ_pre, the
steady pre-shear point (σ_pre, τ_pre) and the yield points (σ_sh, τ_sh) of incipient flow at lower
normal stresses σ_sh < σ_pre, and the bulk density ρ_b of the consolidated sample. A target file's kind
comes from its header (`target_kind`):

- **yield locus**: one row per yield point, the columns (any order, each with its unit `<u>` = Pa, kPa
  or MPa, case as written):

  | quantity | `jdem shear-test`'s name | a tester export's name |
  |---|---|---|
  | σ_pre | `preshear_normal_<u>` | `sigma_pre_<u>` |
  | τ_pre | `preshear_shear_<u>` | `tau_pre_<u>` |
  | σ_sh | `shear_normal_<u>` | `sigma_sh_<u>` |
  | τ_sh | `shear_<u>` | `tau_sh_<u>` |

  optionally each with its standard error `<stem>_error_<u>` (or `<stem>_sd_<u>`), and the bulk density
  `bulk_density_<d>` (`<d>` = `kg_per_m3` or `g_per_cm3`) with `bulk_density_error_<d>`. The CSV that
  `jdem shear-test` writes (`jdem.runs.csv_files.YIELD_LOCUS_CSV_COLUMNS`) is one as it stands; its other
  columns are ignored, and an error column with a cell `nan` (a window too short for batch means) counts as
  not stated, said in the target's scalings. Rows are grouped by σ_pre: rows whose σ_pre lie within `PRESHEAR_GROUPING`
  (10 %) of the group's smallest form one pre-shear (a tester's measured σ_pre scatters about the set
  value). Each group's σ_pre, τ_pre and ρ_b are the means of its rows (each row of a tester's yield locus
  has its own pre-shear), their errors the larger of √Σe²/n and the rows' scatter sd/√n; a yield point's
  error is at least its τ_sh times the relative scatter of the group's τ_pre (`_preshear`). Each row's
  σ_sh must be below its σ_pre.
- **bulk density**: a file with a `bulk_density_<d>` column and no yield-locus columns: ρ_b against the
  consolidation stress, named `consolidation_stress_<u>`, `normal_stress_<u>`, `sigma_pre_<u>` or
  `preshear_normal_<u>`, optionally with `bulk_density_error_<d>`.
- anything else is a **termination locus** (`calibration.targets.read_target`).

Values are converted to Pa and kg/m³ on reading. Errors are `jdem.errors.ConfigError`s whose message names
the file, the row (the data row and its line, or "header") and the column: a missing or duplicated
column, an unknown unit, a cell that is not a finite number, a stress ≤ 0, an error ≤ 0, σ_sh ≥ σ_pre, a
pre-shear group with fewer than `MIN_YIELD_POINTS` yield points.

This module imports no JAX.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np

from jdem.errors import ConfigError

from calibration.targets import STRESS_UNITS, Target, cell_number, csv_rows, read_target, target_error

DENSITY_UNITS: dict[str, float] = {"kg_per_m3": 1.0, "g_per_cm3": 1000.0}
PRESHEAR_GROUPING = 0.10  # rows whose σ_pre are within this fraction of the group's smallest form one pre-shear
MIN_YIELD_POINTS = 2  # yield points per pre-shear: a line through them needs two
ERROR_WORDS = ("error", "sd")
# quantity -> the stems that name it (jdem shear-test's first, then a tester export's)
YIELD_STEMS: dict[str, tuple[str, ...]] = {
    "preshear_normal": ("preshear_normal", "sigma_pre"),
    "preshear_shear": ("preshear_shear", "tau_pre"),
    "shear_normal": ("shear_normal", "sigma_sh"),
    "shear": ("shear", "tau_sh"),
}
DENSITY_STEM = "bulk_density"
CONSOLIDATION_STEMS = ("consolidation_stress", "normal_stress", "sigma_pre", "preshear_normal")
KINDS = ("termination_locus", "yield_locus", "bulk_density")


@dataclasses.dataclass(frozen=True)
class Column:
    """A column of a tester file: its header name, position and factor to SI (Pa or kg/m³)."""

    name: str
    index: int
    factor: float


@dataclasses.dataclass(frozen=True, eq=False)
class Preshear:
    """One pre-shear of a yield locus target and its yield points (Pa, kg/m³).

    Attributes:
        normal_Pa, shear_Pa: σ_pre and τ_pre, the means of the group's rows.
        shear_error_Pa: the error of τ_pre (√Σe²/n), or None where the file gives none.
        yield_normal_Pa, yield_shear_Pa: (M,) σ_sh and τ_sh of the yield points, in the file's order.
        yield_shear_error_Pa: (M,) their errors, or None.
        bulk_density_kg_per_m3, bulk_density_error_kg_per_m3: ρ_b at σ_pre (the mean of the rows) and its
            error, or None.
        rows: the group's data rows (1-based), for messages.
    """

    normal_Pa: float
    shear_Pa: float
    shear_error_Pa: float | None
    yield_normal_Pa: np.ndarray
    yield_shear_Pa: np.ndarray
    yield_shear_error_Pa: np.ndarray | None
    bulk_density_kg_per_m3: float | None
    bulk_density_error_kg_per_m3: float | None
    rows: tuple[int, ...]

    def scaled_by(self, factor: float) -> Preshear:
        """Every stress (and its error) times `factor`; the density as it is."""
        return dataclasses.replace(
            self,
            normal_Pa=self.normal_Pa * factor,
            shear_Pa=self.shear_Pa * factor,
            shear_error_Pa=None if self.shear_error_Pa is None else self.shear_error_Pa * factor,
            yield_normal_Pa=self.yield_normal_Pa * factor,
            yield_shear_Pa=self.yield_shear_Pa * factor,
            yield_shear_error_Pa=None if self.yield_shear_error_Pa is None else self.yield_shear_error_Pa * factor,
        )


@dataclasses.dataclass(frozen=True, eq=False)
class YieldLocusTarget:
    """A tester's yield loci: one `Preshear` per pre-shear stress, ascending in σ_pre.

    Attributes:
        preshears: the pre-shears.
        source: the file read.
        columns: the header names read, in the order of `YIELD_STEMS` and then the errors and density.
        scalings: what was done to the values since reading (`calibration.units`, assumed errors).
    """

    preshears: tuple[Preshear, ...]
    source: Path | None = None
    columns: tuple[str, ...] = ()
    scalings: tuple[str, ...] = ()
    kind = "yield_locus"

    @property
    def count(self) -> int:
        """The data points: each pre-shear's τ_pre, its yield points and its ρ_b where given."""
        return sum(1 + p.yield_shear_Pa.size + (p.bulk_density_kg_per_m3 is not None) for p in self.preshears)

    @property
    def has_errors(self) -> bool:
        """Whether every stress has a stated error."""
        return all(p.shear_error_Pa is not None and p.yield_shear_error_Pa is not None for p in self.preshears)

    def describe(self) -> str:
        """One line: the pre-shears, their yield points, from where."""
        where = str(self.source) if self.source is not None else "memory"
        parts = ", ".join(f"σ_pre {p.normal_Pa:.4g} Pa with {p.yield_shear_Pa.size} yield points" for p in self.preshears)
        density = " and ρ_b" if any(p.bulk_density_kg_per_m3 is not None for p in self.preshears) else ""
        text = f"yield locus{density} from {where}: {parts}"
        return text + "".join(f"; {step}" for step in self.scalings)

    def scaled_by(self, factor: float, description: str) -> YieldLocusTarget:
        """Every stress times `factor`, the step recorded."""
        return dataclasses.replace(
            self, preshears=tuple(p.scaled_by(factor) for p in self.preshears), scalings=(*self.scalings, description)
        )


@dataclasses.dataclass(frozen=True, eq=False)
class DensityTarget:
    """The bulk density against the consolidation stress: K points (Pa, kg/m³), ascending in stress.

    Attributes:
        normal_Pa: (K,) the consolidation stresses.
        bulk_density_kg_per_m3: (K,) ρ_b.
        bulk_density_error_kg_per_m3: (K,) its errors, or None.
        source, columns, scalings: as `YieldLocusTarget`'s.
    """

    normal_Pa: np.ndarray
    bulk_density_kg_per_m3: np.ndarray
    bulk_density_error_kg_per_m3: np.ndarray | None = None
    source: Path | None = None
    columns: tuple[str, ...] = ()
    scalings: tuple[str, ...] = ()
    kind = "bulk_density"

    @property
    def count(self) -> int:
        return int(self.normal_Pa.size)

    @property
    def has_errors(self) -> bool:
        return self.bulk_density_error_kg_per_m3 is not None

    def describe(self) -> str:
        where = str(self.source) if self.source is not None else "memory"
        stresses = ", ".join(f"{value:.4g}" for value in self.normal_Pa)
        return f"bulk density from {where} at {stresses} Pa" + "".join(f"; {step}" for step in self.scalings)

    def scaled_by(self, factor: float, description: str) -> DensityTarget:
        return dataclasses.replace(self, normal_Pa=self.normal_Pa * factor, scalings=(*self.scalings, description))


AnyTarget = Target | YieldLocusTarget | DensityTarget


def _unit_of(name: str, stem: str) -> tuple[str, str | None] | None:
    """("value" or "error", the unit token) where `name` is `stem_<u>` or `stem_error_<u>`/`stem_sd_<u>`; None else."""
    if not name.startswith(stem + "_"):
        return None
    rest = name[len(stem) + 1 :]
    for word in ERROR_WORDS:
        if rest.startswith(word + "_"):
            return "error", rest[len(word) + 1 :]
    return "value", rest


def _find(path: Path, header: list[str], stems: tuple[str, ...], units: dict[str, float], required: bool) -> tuple[Column | None, Column | None]:
    """The value column and the error column (each or None) of the quantity named by `stems` in `header`."""
    found: dict[str, list[Column]] = {"value": [], "error": []}
    for index, raw in enumerate(header):
        name = raw.strip()
        for stem in stems:
            classified = _unit_of(name, stem)
            if classified is None:
                continue
            role, unit = classified
            if unit not in units:
                if role == "value" and any(name.startswith(f"{other}_") for other in _ALL_STEMS if other != stem and other.startswith(stem)):
                    continue  # `shear_normal_Pa` starts with `shear_`: it is another quantity's column
                raise target_error(path, "header", name, name, f"{stem}_<unit>, <unit> = {'/'.join(units)}", f"unknown unit {unit!r}")
            found[role].append(Column(name, index, units[unit]))
    for role, columns in found.items():
        if len(columns) > 1:
            names = [column.name for column in columns]
            raise target_error(path, "header", names[1], names, "one column per quantity", f"{len(names)} columns for one quantity ({', '.join(names)}): keep one")
    value = found["value"][0] if found["value"] else None
    if required and value is None:
        names = ", ".join(f"{stem}_<unit>" for stem in stems)
        raise target_error(path, "header", f"{stems[0]}_Pa", [h.strip() for h in header], names, f"no column for {stems[0]} (one of {names})")
    if found["error"] and value is None:
        error = found["error"][0].name
        raise target_error(path, "header", error, error, f"{stems[0]}_<unit> beside it", "an error column without its value column")
    return value, found["error"][0] if found["error"] else None


_ALL_STEMS = tuple(stem for stems in YIELD_STEMS.values() for stem in stems) + (DENSITY_STEM,) + CONSOLIDATION_STEMS


def target_kind(header: list[str]) -> str:
    """The kind of a target file from its header (module doc): "yield_locus", "bulk_density" or "termination_locus"."""
    names = [name.strip() for name in header]

    def has(stem: str) -> bool:  # a column of the quantity, whatever its unit (a wrong unit is the reader's error)
        return any(_unit_of(name, stem) is not None for name in names)

    if any(has(stem) for stem in (*YIELD_STEMS["shear_normal"], *YIELD_STEMS["preshear_shear"])):
        return "yield_locus"
    if has(DENSITY_STEM):
        return "bulk_density"
    return "termination_locus"


def _number(path: Path, where: str, cells: list[str], column: Column, positive: bool) -> float:
    value = cell_number(path, where, cells, column.index, column.name)
    if positive and value <= 0.0:
        raise target_error(path, where, column.name, value, "a number > 0", f"{cells[column.index].strip()} is not positive")
    return value * column.factor


def _header_and_data(path: Path) -> tuple[list[str], list[tuple[int, list[str]]]]:
    rows = csv_rows(path)
    if not rows:
        raise target_error(path, "header", "", "", "a CSV with a header", "the file is empty (no header)")
    return rows[0][1], rows[1:]


def read_yield_locus(path: str | Path) -> YieldLocusTarget:
    """The yield locus target in `path` (module doc), in Pa and kg/m³; raises `ConfigError` naming file, row, column."""
    path = Path(path)
    header, data = _header_and_data(path)
    columns = {quantity: _find(path, header, stems, STRESS_UNITS, required=True) for quantity, stems in YIELD_STEMS.items()}
    density = _find(path, header, (DENSITY_STEM,), DENSITY_UNITS, required=False)
    if not data:
        raise target_error(path, "header", columns["shear"][0].name, 0, f"at least {MIN_YIELD_POINTS} rows", "no data rows")
    undefined = []  # an error column with a cell `nan` (jdem shear-test writes it for a window too short) is not stated
    for quantity, (value_column, error_column) in list(columns.items()):
        if error_column is not None and any(_is_undefined(cells, error_column) for _, cells in data):
            columns[quantity] = (value_column, None)
            undefined.append(error_column.name)
    if density[1] is not None and any(_is_undefined(cells, density[1]) for _, cells in data):
        undefined.append(density[1].name)
        density = (density[0], None)
    values: dict[str, list[float]] = {}
    rows = []
    for row, (line, cells) in enumerate(data, start=1):
        where = f"{row} (line {line})"
        rows.append(row)
        for quantity, (value_column, error_column) in (*columns.items(), ("bulk_density", density)):
            if value_column is None:
                continue
            positive = quantity != "preshear_shear" and quantity != "shear"
            values.setdefault(quantity, []).append(_number(path, where, cells, value_column, positive))
            if error_column is not None:
                values.setdefault(quantity + "_error", []).append(_number(path, where, cells, error_column, True))
        if values["shear_normal"][-1] >= values["preshear_normal"][-1]:
            raise target_error(
                path, where, columns["shear_normal"][0].name, values["shear_normal"][-1] / columns["shear_normal"][0].factor,
                "σ_sh < σ_pre", f"the yield point's normal stress is not below its pre-shear's ({values['preshear_normal'][-1]:.6g} Pa)",
            )
    arrays = {name: np.asarray(series, np.float64) for name, series in values.items()}
    groups = _preshear_groups(arrays["preshear_normal"])
    preshears = []
    for members in groups:
        if members.size < MIN_YIELD_POINTS:
            row = rows[int(members[0])]
            line = data[int(members[0])][0]
            raise target_error(
                path, f"{row} (line {line})", columns["preshear_normal"][0].name, members.size, f"at least {MIN_YIELD_POINTS} yield points per pre-shear",
                f"the pre-shear at {arrays['preshear_normal'][members].mean():.6g} Pa has {members.size} yield point(s)",
            )
        preshears.append(_preshear(arrays, members, tuple(rows[int(i)] for i in members)))
    names = tuple(column.name for pair in (*columns.values(), density) for column in pair if column is not None)
    scalings = (f"errors not stated where a cell is nan: {', '.join(undefined)} left out",) if undefined else ()
    return YieldLocusTarget(tuple(preshears), source=path, columns=names, scalings=scalings)


def _is_undefined(cells: list[str], column: Column) -> bool:
    """Whether the row's cell in `column` reads `nan` (case aside)."""
    return column.index < len(cells) and cells[column.index].strip().lower() == "nan"


def _preshear_groups(normal_Pa: np.ndarray) -> list[np.ndarray]:
    """The rows' indices grouped by σ_pre (module doc), ascending."""
    order = np.argsort(normal_Pa, kind="stable")
    groups: list[list[int]] = []
    for index in order:
        if groups and normal_Pa[index] <= (1.0 + PRESHEAR_GROUPING) * normal_Pa[groups[-1][0]]:
            groups[-1].append(int(index))
        else:
            groups.append([int(index)])
    return [np.array(sorted(group)) for group in groups]


def _mean_error(values: np.ndarray, errors: np.ndarray) -> float:
    """The error of the mean of `values` (n,), each with its stated error (n,): the larger of √Σe²/n and the
    standard error of their scatter, sd/√n (the repeats of a pre-shear scatter more than one pre-shear's own
    error says where the sample's history differs between them)."""
    stated = math.sqrt(float(np.sum(errors**2))) / errors.size
    scatter = float(np.std(values, ddof=1)) / math.sqrt(values.size) if values.size > 1 else 0.0
    return max(stated, scatter)


def _preshear(arrays: dict[str, np.ndarray], members: np.ndarray, rows: tuple[int, ...]) -> Preshear:
    """One pre-shear from its rows (module doc). Where the rows' τ_pre scatter relatively more than a yield point's
    stated error, the yield point's error is that relative scatter times its τ_sh: each yield point follows its own
    pre-shear, and the repeats of the pre-shear measure how reproducible it is."""
    def error(name: str) -> float | None:
        return _mean_error(arrays[name][members], arrays[name + "_error"][members]) if name + "_error" in arrays else None

    preshear_shear = arrays["preshear_shear"][members]
    yield_shear = arrays["shear"][members]
    yield_error = arrays["shear_error"][members] if "shear_error" in arrays else None
    if yield_error is not None and members.size > 1:
        relative = float(np.std(preshear_shear, ddof=1)) / abs(float(np.mean(preshear_shear)))
        yield_error = np.maximum(yield_error, relative * np.abs(yield_shear))
    density = arrays.get("bulk_density")
    return Preshear(
        normal_Pa=float(arrays["preshear_normal"][members].mean()),
        shear_Pa=float(preshear_shear.mean()),
        shear_error_Pa=error("preshear_shear"),
        yield_normal_Pa=arrays["shear_normal"][members],
        yield_shear_Pa=yield_shear,
        yield_shear_error_Pa=yield_error,
        bulk_density_kg_per_m3=None if density is None else float(density[members].mean()),
        bulk_density_error_kg_per_m3=error("bulk_density"),
        rows=rows,
    )


def read_density(path: str | Path) -> DensityTarget:
    """The bulk density target in `path` (module doc); raises `ConfigError` naming file, row, column."""
    path = Path(path)
    header, data = _header_and_data(path)
    stress = None
    for stem in CONSOLIDATION_STEMS:
        stress, _ = _find(path, header, (stem,), STRESS_UNITS, required=False)
        if stress is not None:
            break
    if stress is None:
        names = ", ".join(f"{stem}_<unit>" for stem in CONSOLIDATION_STEMS)
        raise target_error(path, "header", "consolidation_stress_Pa", [h.strip() for h in header], names, f"no consolidation stress column (one of {names})")
    density, density_error = _find(path, header, (DENSITY_STEM,), DENSITY_UNITS, required=True)
    assert density is not None
    if not data:
        raise target_error(path, "header", density.name, 0, "at least 1 row", "no data rows")
    normal, value, error = [], [], []
    for row, (line, cells) in enumerate(data, start=1):
        where = f"{row} (line {line})"
        normal.append(_number(path, where, cells, stress, True))
        value.append(_number(path, where, cells, density, True))
        if density_error is not None:
            error.append(_number(path, where, cells, density_error, True))
    order = np.argsort(normal, kind="stable")
    names = tuple(column.name for column in (stress, density, density_error) if column is not None)
    return DensityTarget(
        normal_Pa=np.asarray(normal)[order], bulk_density_kg_per_m3=np.asarray(value)[order],
        bulk_density_error_kg_per_m3=np.asarray(error)[order] if error else None, source=path, columns=names,
    )


def read_any_target(path: str | Path, min_points: int, drop_tensile: bool = False) -> AnyTarget:
    """The target in `path`, of the kind its header says (`target_kind`)."""
    path = Path(path)
    header, _ = _header_and_data(path)
    kind = target_kind(header)
    if kind == "yield_locus":
        return read_yield_locus(path)
    if kind == "bulk_density":
        return read_density(path)
    return read_target(path, min_points=min_points, drop_tensile=drop_tensile)


def with_relative_errors(target: YieldLocusTarget | DensityTarget, stress_relative: float, density_relative: float) -> YieldLocusTarget | DensityTarget:
    """`target` with the stated relative errors where it has none (each recorded in `scalings` as assumed):
    τ's error `stress_relative` × (|τ| + 0.1 × the mean |τ| of the pre-shear's points), ρ_b's `density_relative` × ρ_b."""
    for name, value in (("--relative-error", stress_relative), ("--density-relative-error", density_relative)):
        if not (math.isfinite(value) and value > 0.0):
            raise ConfigError(name, value, "a relative error > 0")
    if isinstance(target, DensityTarget):
        if target.has_errors:
            return target
        step = f"no errors: ρ_b's error {density_relative:g} × ρ_b (assumed)"
        return dataclasses.replace(target, bulk_density_error_kg_per_m3=density_relative * target.bulk_density_kg_per_m3,
                                   scalings=(*target.scalings, step))
    preshears = []
    assumed = False
    for preshear in target.preshears:
        stresses = np.concatenate([[abs(preshear.shear_Pa)], np.abs(preshear.yield_shear_Pa)])
        floor = 0.1 * float(stresses.mean())
        changes: dict[str, object] = {}
        if preshear.shear_error_Pa is None:
            changes["shear_error_Pa"] = stress_relative * (abs(preshear.shear_Pa) + floor)
        if preshear.yield_shear_error_Pa is None:
            changes["yield_shear_error_Pa"] = stress_relative * (np.abs(preshear.yield_shear_Pa) + floor)
        if preshear.bulk_density_kg_per_m3 is not None and preshear.bulk_density_error_kg_per_m3 is None:
            changes["bulk_density_error_kg_per_m3"] = density_relative * preshear.bulk_density_kg_per_m3
        assumed |= bool(changes)
        preshears.append(dataclasses.replace(preshear, **changes))
    if not assumed:
        return target
    step = f"errors not stated: τ's {stress_relative:g} × (|τ| + 0.1 × mean |τ|), ρ_b's {density_relative:g} × ρ_b (assumed)"
    return dataclasses.replace(target, preshears=tuple(preshears), scalings=(*target.scalings, step))
