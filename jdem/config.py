"""Typed configuration loaded from TOML and validated once, at the boundary.

Each section of a config file is a frozen dataclass whose fields carry their
allowed range in `param(...)` metadata. `from_mapping` builds a dataclass from a
TOML table and raises `ConfigError` naming the parameter (with its dotted
path), the value and the allowed range for: unknown keys (with the nearest
valid key suggested), wrong types and out-of-range values. Cross-field
physics checks (k1 < k2, dt ≤ t_c/10, ...) live in each section's `check()`.
"""

from __future__ import annotations

import copy
import dataclasses
import difflib
import math
import tomllib
import types
import typing
from pathlib import Path
from typing import Any, Mapping, TypeVar

from jdem.contact.law import COULOMB_REFERENCES, ContactLaw, linear_law, luding_law
from jdem.errors import ConfigError
from jdem.contact.timestep import collision_time_s, sphere_mass_kg

T = TypeVar("T")


def param(
    default: Any,
    *,
    low: float | None = None,
    high: float | None = None,
    low_open: bool = False,
    high_open: bool = False,
    choices: tuple[Any, ...] | None = None,
    doc: str = "",
) -> Any:
    """A config field with its allowed range ([low, high], with open ends where asked) or choices."""
    metadata = {"low": low, "high": high, "low_open": low_open, "high_open": high_open, "choices": choices, "doc": doc}
    if isinstance(default, (list, dict)):
        return dataclasses.field(default_factory=lambda: type(default)(default), metadata=metadata)
    return dataclasses.field(default=default, metadata=metadata)


def _number(value: float) -> str:
    return str(value) if isinstance(value, int) else f"{value:g}"  # integers in full (e.g. 2147483647)


def describe_range(metadata: Mapping[str, Any]) -> str:
    if metadata.get("choices") is not None:
        return "one of " + ", ".join(repr(c) for c in metadata["choices"])
    low, high = metadata.get("low"), metadata.get("high")
    parts = []
    if low is not None:
        parts.append(f"{'>' if metadata['low_open'] else '>='} {_number(low)}")
    if high is not None:
        parts.append(f"{'<' if metadata['high_open'] else '<='} {_number(high)}")
    return " and ".join(parts) if parts else "any value"


def _check_range(name: str, value: Any, metadata: Mapping[str, Any]) -> None:
    choices = metadata.get("choices")
    if choices is not None:
        if value not in choices:
            raise ConfigError(name, value, describe_range(metadata))
        return
    if not isinstance(value, (int, float)) or isinstance(value, bool):
        return
    if isinstance(value, float) and not math.isfinite(value):
        raise ConfigError(name, value, "a finite number, " + describe_range(metadata))
    low, high = metadata.get("low"), metadata.get("high")
    too_low = low is not None and (value <= low if metadata["low_open"] else value < low)
    too_high = high is not None and (value >= high if metadata["high_open"] else value > high)
    if too_low or too_high:
        raise ConfigError(name, value, describe_range(metadata))


def finite_sphere_mass_kg(radius_m: float, density_kg_per_m3: float) -> float:
    """The sphere's mass (kg), or inf where it overflows the float range (0 where it underflows)."""
    try:
        return sphere_mass_kg(radius_m, density_kg_per_m3)
    except OverflowError:
        return math.inf


def check_sphere_mass(parameter: str, value: float, radius_m: float, density_kg_per_m3: float) -> None:
    """Raise `ConfigError` naming `parameter` (= `value`) unless a sphere of `radius_m` has a positive finite mass."""
    mass = finite_sphere_mass_kg(radius_m, density_kg_per_m3)
    if not 0.0 < mass < math.inf:
        allowed = (
            f"a size whose spheres have a positive finite mass (a = {radius_m:g} m at "
            f"{density_kg_per_m3:g} kg/m³ gives {mass:g} kg)"
        )
        raise ConfigError(parameter, value, allowed)


def _coerce(name: str, value: Any, annotation: Any) -> Any:
    """Check `value` against a field annotation, converting int to float where a float is asked."""
    origin = typing.get_origin(annotation)
    if dataclasses.is_dataclass(annotation):
        if not isinstance(value, Mapping):
            raise ConfigError(name, value, f"a table [{name}]")
        return from_mapping(annotation, value, prefix=name)
    if origin in (typing.Union, types.UnionType):
        options = typing.get_args(annotation)
        if value is None and type(None) in options:
            return None
        (inner,) = [o for o in options if o is not type(None)]
        return _coerce(name, value, inner)
    if origin is tuple:
        (inner, _ellipsis) = typing.get_args(annotation)
        if not isinstance(value, (list, tuple)):
            raise ConfigError(name, value, f"a list of {inner.__name__}")
        return tuple(_coerce(f"{name}[{i}]", v, inner) for i, v in enumerate(value))
    if annotation is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(name, value, "a number")
        try:
            return float(value)
        except OverflowError:  # an integer beyond the float range
            raise ConfigError(name, value, "a finite number") from None
    if annotation is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(name, value, "an integer")
        return value
    if annotation is bool:
        if not isinstance(value, bool):
            raise ConfigError(name, value, "true or false")
        return value
    if annotation is str:
        if not isinstance(value, str):
            raise ConfigError(name, value, "a string")
        return value
    raise TypeError(f"unsupported config annotation {annotation!r} for {name}")


def from_mapping(cls: type[T], table: Mapping[str, Any], prefix: str = "") -> T:
    """Build and validate the config dataclass `cls` from a TOML table."""
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    for key in table:
        if key not in fields:
            nearest = difflib.get_close_matches(key, list(fields), n=1, cutoff=0.5)
            hint = f" (did you mean {nearest[0]!r}?)" if nearest else ""
            dotted = f"{prefix}.{key}" if prefix else key
            known = ", ".join(fields)
            raise ConfigError(dotted, table[key], known, f"unknown key {dotted}{hint}; known keys: {known}")
    values = {}
    for name, field in fields.items():
        dotted = f"{prefix}.{name}" if prefix else name
        if name in table:
            value = _coerce(dotted, table[name], hints[name])
        elif field.default is not dataclasses.MISSING:
            value = field.default
        elif field.default_factory is not dataclasses.MISSING:
            value = field.default_factory()
        elif dataclasses.is_dataclass(hints[name]):
            value = from_mapping(hints[name], {}, prefix=dotted)
        else:
            raise ConfigError(dotted, None, "a value (this key is required)")
        if not dataclasses.is_dataclass(hints[name]):
            _check_range(dotted, value, field.metadata)
        values[name] = value
    config = cls(**values)
    check = getattr(config, "check", None)
    if check is not None:
        check(prefix)
    return config


def to_mapping(config: Any) -> dict[str, Any]:
    """The TOML table of a config dataclass (None values are left out)."""
    out = {}
    for field in dataclasses.fields(config):
        value = getattr(config, field.name)
        if value is None:
            continue
        if dataclasses.is_dataclass(value):
            value = to_mapping(value)
        elif isinstance(value, tuple):
            value = list(value)
        out[field.name] = value
    return out


def with_overrides(table: dict[str, Any], overrides: list[tuple[str, list[str], Any]]) -> dict[str, Any]:
    """A copy of the config `table` with each (option text, key path, value) of `overrides` set."""
    table = copy.deepcopy(table)
    for text, path, value in overrides:
        section = table
        for depth, name in enumerate(path[:-1]):
            section = section.setdefault(name, {})
            if not isinstance(section, dict):
                dotted = ".".join(path[: depth + 1])
                raise ConfigError("--set", text, f"a key inside a table ({dotted} is not a table)")
        section[path[-1]] = value
    return table


def load_toml(path: str | Path) -> dict[str, Any]:
    """Read a TOML file, turning syntax errors and missing, unreadable or binary files into `ConfigError`."""
    path = Path(path)
    try:
        with path.open("rb") as stream:
            return tomllib.load(stream)
    except FileNotFoundError:
        raise ConfigError("config", str(path), "an existing TOML file") from None
    except UnicodeDecodeError as error:  # tomllib decodes the whole file first; a binary file fails here
        allowed = f"a UTF-8 TOML text file ({error.reason} at byte {error.start})"
        raise ConfigError("config", str(path), allowed) from None
    except tomllib.TOMLDecodeError as error:
        raise ConfigError("config", str(path), f"valid TOML ({error})") from None
    except OSError as error:  # a directory, no permission, ...
        raise ConfigError("config", str(path), f"a readable TOML file ({error.strerror})") from None


@dataclasses.dataclass(frozen=True)
class ContactConfig:
    """[contact]: the contact law. Stiffness ratios as in the paper (Sect. 2.2)."""

    model: str = param("luding", choices=("luding", "linear"), doc="luding: hysteretic adhesive; linear: spring-dashpot")
    elastic_stiffness_N_per_m: float = param(500.0, low=0.0, low_open=True, doc="k2 (luding) or kn (linear)")
    plastic_over_elastic: float = param(0.2, low=0.0, high=1.0, low_open=True, high_open=True, doc="k1/k2 (luding)")
    adhesive_over_elastic: float = param(0.2, low=0.0, doc="kc/k2 (luding)")
    tangential_over_elastic: float = param(0.04, low=0.0, doc="kt/k2")
    friction_coefficient: float = param(0.01, low=0.0, doc="μ")
    normal_viscosity_kg_per_s: float = param(0.002, low=0.0, doc="γn")
    tangential_over_normal_viscosity: float = param(0.25, low=0.0, doc="γt/γn")
    plastic_depth_ratio: float = param(0.05, low=0.0, high=1.0, low_open=True, high_open=True, doc="φ_f")
    coulomb_reference: str = param("repulsive_part", choices=COULOMB_REFERENCES, doc="Coulomb limit convention")

    def check(self, prefix: str = "contact") -> None:
        if self.model == "linear" and self.adhesive_over_elastic != 0.0:
            raise ConfigError(f"{prefix}.adhesive_over_elastic", self.adhesive_over_elastic, "0 for model = 'linear'")

    def law(self) -> ContactLaw:
        k2 = self.elastic_stiffness_N_per_m
        if self.model == "linear":
            return linear_law(
                normal_stiffness_N_per_m=k2,
                tangential_stiffness_N_per_m=self.tangential_over_elastic * k2,
                normal_viscosity_kg_per_s=self.normal_viscosity_kg_per_s,
                tangential_viscosity_kg_per_s=self.tangential_over_normal_viscosity * self.normal_viscosity_kg_per_s,
                friction_coefficient=self.friction_coefficient,
            )
        return luding_law(
            elastic_stiffness_N_per_m=k2,
            plastic_over_elastic=self.plastic_over_elastic,
            adhesive_over_elastic=self.adhesive_over_elastic,
            tangential_over_elastic=self.tangential_over_elastic,
            friction_coefficient=self.friction_coefficient,
            normal_viscosity_kg_per_s=self.normal_viscosity_kg_per_s,
            tangential_over_normal_viscosity=self.tangential_over_normal_viscosity,
            plastic_depth_ratio=self.plastic_depth_ratio,
            coulomb_reference=self.coulomb_reference,  # type: ignore[arg-type]
        )

    def collision_time_s(self, reduced_mass_kg: float) -> float:
        return collision_time_s(self.elastic_stiffness_N_per_m, self.normal_viscosity_kg_per_s, reduced_mass_kg)


@dataclasses.dataclass(frozen=True)
class ParticlesConfig:
    """[particles]: material and size distribution (spec section 1)."""

    density_kg_per_m3: float = param(2000.0, low=0.0, low_open=True)
    mean_radius_m: float = param(1.1e-3, low=0.0, low_open=True, doc="a0")
    min_over_max_radius: float = param(0.5, low=0.0, high=1.0, low_open=True, doc="a_min/a_max; 1 = monodisperse")
    distribution: str = param("uniform", choices=("uniform",), doc="radius distribution")

    def check(self, prefix: str = "particles") -> None:
        parameter = f"{prefix}.mean_radius_m" if prefix else "mean_radius_m"
        for radius in self.radius_range_m:  # the collision time needs the masses of the smallest and largest
            check_sphere_mass(parameter, self.mean_radius_m, radius, self.density_kg_per_m3)

    @property
    def radius_range_m(self) -> tuple[float, float]:
        """(a_min, a_max) of a uniform distribution with mean a0 and the given ratio."""
        a_max = 2.0 * self.mean_radius_m / (1.0 + self.min_over_max_radius)
        return self.min_over_max_radius * a_max, a_max

    @property
    def min_mass_kg(self) -> float:
        return sphere_mass_kg(self.radius_range_m[0], self.density_kg_per_m3)
