"""Property tests (hypothesis): the contact law along random histories, and the config loader on random input.

Contact law (spec sections 3 and 4; `jdem.contact.law`). Random parameters
(0 < k1 < k2, kc ≥ 0, kt ≥ 0, μ ≥ 0, φ_f in (0, 1), both Coulomb references)
drive one contact step by step (`ContactLaw.evaluate` under `lax.scan`) along
random overlaps (negative ones open the contact), rotating normals and
tangential velocities. Checked at every step:

- every output is finite;
- δ_max (spec section 3) grows only on first loading, to the current overlap,
  capped at δ* = k2/(k2 − k1) δ_f; shrinks only on the adhesive branch, to the
  spec's reloading value (k* + kc)/(k* − k1) δ; stays otherwise; is 0 once the
  contact opens; first loading follows k1 δ, the limit branch k2 (δ − δ_f), and
  the spring force never drops below the adhesive floor −kc δ;
- |f_t| ≤ f_C, the Coulomb limit of the law's convention: μ max(f_n + kc δ, 0)
  ("repulsive_part") or μ |f_n| ("absolute_normal"), f_n with its viscous part.

No energy is created (without viscosity). Let U(δ, δ_max) = k* (δ − δ0)²/2 be
the elastic energy of the branch the contact is on (k*, δ0 from its δ_max,
spec section 3; 0 when open). In the continuum, first loading dissipates
(raising δ_max at δ = δ_max lowers U at fixed δ) and so does the adhesive
branch (lowering δ_max there lowers U too), so the work done on the contact
satisfies W ≥ U ≥ 0, and W ≥ 0 around any loop back to δ = 0. The law is
evaluated at the end of each step (f_k from δ_k and the history before), so
its work is W_n = Σ f_k (δ_k⁺ − δ_(k−1)⁺) (δ⁺ = max(δ, 0)). For a step on one
branch f_k Δδ − ΔU = k* Δδ²/2 ≥ 0 exactly; for a loading step the stiffening
also lowers U (or, from a tensile state, U at the new δ_max is below
k* Δδ²/2); a step onto the adhesive floor can add a little energy (the
reloading branch's k* is recomputed from the reduced δ_max), which the earlier
dissipation covers. The test checks W_n ≥ U_n (up to round-off) at every step
and W ≥ 0 when the loop closes. (The trapezoidal work of coarse steps is not
bounded below: it converges to the continuum's W ≥ 0 only as the steps shrink.)

Config loader (`jdem.config`, `jdem.scenarios.run_config`, `jdem.scenarios`): random
TOML text (valid configs with random edits) and random tables (valid configs
with keys set to values of any TOML type, near-miss and unknown keys) either
load or raise `jdem.errors.ConfigError` (never KeyError, TypeError, a bare
ValueError or a tomllib error), whose message names a parameter: a key of the
schema or of the input, or "config" for the file itself.
"""

from __future__ import annotations

import dataclasses
import datetime
import math
import re
import string
import typing
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import tomli_w
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

from jdem.scenarios.collision import CollisionConfig
from jdem.config import from_mapping, load_toml
from jdem.contact.history import ContactHistory, ContactKinematics, NormalBranch
from jdem.contact.law import COULOMB_REFERENCES, luding_law
from jdem.errors import ConfigError
from jdem.scenarios import parse_config
from jdem.scenarios.box import BoxRunConfig
from jdem.scenarios.ring_cell import RingRunConfig

STEPS = 24
TIME_STEP_S = 1e-6
EFFECTIVE_DIAMETER_M = 1.1e-3
ROUND_OFF = 1e-9
LAW_SETTINGS = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
CONFIG_SETTINGS = settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])


# --- the contact law ---


@dataclasses.dataclass(frozen=True)
class LawParameters:
    k2: float
    plastic_over_elastic: float
    adhesive_over_elastic: float
    tangential_over_elastic: float
    friction: float
    normal_viscosity: float
    tangential_over_normal_viscosity: float
    plastic_depth_ratio: float
    coulomb_reference: str

    @property
    def k1(self) -> float:
        return self.plastic_over_elastic * self.k2

    @property
    def kc(self) -> float:
        return self.adhesive_over_elastic * self.k2

    @property
    def plastic_limit_m(self) -> float:
        """δ_f = φ_f d_eff."""
        return self.plastic_depth_ratio * EFFECTIVE_DIAMETER_M

    @property
    def limit_overlap_m(self) -> float:
        """δ* = k2/(k2 − k1) δ_f."""
        return self.k2 / (self.k2 - self.k1) * self.plastic_limit_m

    def unloading_stiffness(self, max_overlap_m: np.ndarray) -> np.ndarray:
        """k* = k1 + (k2 − k1) min(δ_max/δ*, 1) (spec section 3)."""
        return self.k1 + (self.k2 - self.k1) * np.minimum(max_overlap_m / self.limit_overlap_m, 1.0)

    def law(self):
        return luding_law(
            elastic_stiffness_N_per_m=self.k2,
            plastic_over_elastic=self.plastic_over_elastic,
            adhesive_over_elastic=self.adhesive_over_elastic,
            tangential_over_elastic=self.tangential_over_elastic,
            friction_coefficient=self.friction,
            normal_viscosity_kg_per_s=self.normal_viscosity,
            tangential_over_normal_viscosity=self.tangential_over_normal_viscosity,
            plastic_depth_ratio=self.plastic_depth_ratio,
            coulomb_reference=self.coulomb_reference,  # type: ignore[arg-type]
        )


def significant(low: float, high: float) -> st.SearchStrategy[float]:
    """0, or a number in [low, high] at least 1e-6 from 0. (Far below any physical scale, e.g. μ = 1e-184 or
    δ = 1e-209 m, forces of 1e-190 N underflow when squared, which says nothing about the law.)"""
    parts = [st.just(0.0)] + ([st.floats(low, -1e-6)] if low < 0.0 else []) + [st.floats(1e-6, high)]
    return st.one_of(*parts)


@st.composite
def law_parameters(draw: st.DrawFn, viscous: bool = True) -> LawParameters:
    return LawParameters(
        k2=draw(st.floats(1.0, 1e4)),
        plastic_over_elastic=draw(st.floats(1e-3, 0.999)),
        adhesive_over_elastic=draw(significant(0.0, 5.0)),
        tangential_over_elastic=draw(significant(0.0, 1.0)),
        friction=draw(significant(0.0, 2.0)),
        normal_viscosity=draw(significant(0.0, 0.05)) if viscous else 0.0,
        tangential_over_normal_viscosity=draw(significant(0.0, 1.0)),
        plastic_depth_ratio=draw(st.floats(1e-3, 0.999)),
        coulomb_reference=draw(st.sampled_from(COULOMB_REFERENCES)),
    )


# overlaps in units of δ*; below 0 the contact is open
overlap_paths = st.lists(significant(-0.3, 3.0), min_size=STEPS, max_size=STEPS)
velocities = st.tuples(*[significant(-1.0, 1.0)] * 3)


def rotated_normals(start: tuple[float, float], turns: list[tuple[float, float, float]]) -> np.ndarray:
    """Unit normals (steps, 3): from the polar and azimuthal angles `start`, each step turned by the rotation
    vector of `turns` (rad). A normal turns little in a time step; by much more (near 90°) the spec's rescaling
    of ξ's projection onto the new tangent plane is ill-posed (a vanishing projection scaled up to |ξ|)."""
    polar, azimuth = start
    normal = np.array([math.sin(polar) * math.cos(azimuth), math.sin(polar) * math.sin(azimuth), math.cos(polar)])
    normals = []
    for turn in turns:
        axis = np.asarray(turn)
        angle = float(np.linalg.norm(axis))
        if angle > 0.0:
            axis = axis / angle  # Rodrigues' rotation
            cos, sin = math.cos(angle), math.sin(angle)
            normal = normal * cos + np.cross(axis, normal) * sin + axis * (axis @ normal) * (1.0 - cos)
        normal = normal / np.linalg.norm(normal)
        normals.append(normal)
    return np.array(normals)


normal_paths = st.builds(
    rotated_normals,
    st.tuples(st.floats(0.0, math.pi), st.floats(0.0, 2.0 * math.pi)),
    st.lists(st.tuples(*[st.floats(-0.1, 0.1)] * 3), min_size=STEPS, max_size=STEPS),
)


@jax.jit
def _drive(law, overlap_m, normal, velocity_m_per_s):
    """Evaluate `law` step by step: (histories before each step, `ContactForces` of each step), stacked.

    The normal velocity is the backward difference of the overlaps; the tangential velocity is the part of
    `velocity_m_per_s` (steps, 3) normal to `normal` (steps, 3).
    """
    previous = jnp.concatenate([jnp.zeros(1), overlap_m[:-1]])
    normal_velocity = -(overlap_m - previous) / TIME_STEP_S
    tangential_velocity = velocity_m_per_s - jnp.sum(velocity_m_per_s * normal, axis=-1, keepdims=True) * normal

    def step(history, inputs):
        overlap, unit, normal_speed, tangential = inputs
        kinematics = ContactKinematics(
            overlap_m=overlap,
            normal=unit,
            effective_diameter_m=jnp.asarray(EFFECTIVE_DIAMETER_M),
            normal_velocity_m_per_s=normal_speed,
            tangential_velocity_m_per_s=tangential,
        )
        forces = law.evaluate(kinematics, history, TIME_STEP_S)
        return forces.history, (history, forces)

    _, (before, forces) = jax.lax.scan(
        step, ContactHistory.zeros(), (overlap_m, normal, normal_velocity, tangential_velocity)
    )
    return before, forces


def drive(law, overlap_m: np.ndarray, normal: np.ndarray, velocity_m_per_s: np.ndarray):
    """`_drive` (compiled once per Coulomb reference) with numpy outputs."""
    return jax.tree.map(np.asarray, _drive(law, overlap_m, normal, velocity_m_per_s))


@LAW_SETTINGS
@given(
    parameters=law_parameters(),
    path=overlap_paths,
    normals=normal_paths,
    directions=st.lists(velocities, min_size=STEPS, max_size=STEPS),
    speed_exponent=st.floats(-3.0, 3.0),
)
def test_the_contact_law_keeps_its_history_and_the_coulomb_limit(
    parameters: LawParameters, path: list[float], normals: np.ndarray, directions: list, speed_exponent: float
) -> None:
    p = parameters
    overlap = np.asarray(path) * p.limit_overlap_m
    velocity = np.asarray(directions) * 10.0**speed_exponent
    before, forces = drive(p.law(), overlap, normals, velocity)
    for name, values in [("f_n", forces.normal_force_N), ("f_t", forces.tangential_force_N),
                         ("delta_max", forces.history.max_overlap_m), ("xi", forces.history.tangential_spring_m)]:
        assert np.all(np.isfinite(values)), name

    touching = overlap > 0.0
    previous_max, new_max, branch = before.max_overlap_m, forces.history.max_overlap_m, forces.branch
    normal_velocity = -np.diff(np.concatenate([[0.0], overlap])) / TIME_STEP_S
    spring_force = forces.normal_force_N + p.normal_viscosity * normal_velocity  # f_n without its viscous part
    limit = p.limit_overlap_m
    for k in np.flatnonzero(~touching):  # an open contact forgets its history and has no force
        assert new_max[k] == 0.0 and forces.normal_force_N[k] == 0.0 and branch[k] == NormalBranch.NO_CONTACT
        assert np.all(forces.tangential_force_N[k] == 0.0) and np.all(forces.history.tangential_spring_m[k] == 0.0)
    for k in np.flatnonzero(touching):
        delta, before_k, after_k = overlap[k], previous_max[k], new_max[k]
        context = f"step {k}: delta = {delta:.6g}, delta_max {before_k:.6g} -> {after_k:.6g}, branch {branch[k]}"
        assert 0.0 <= after_k <= limit * (1.0 + 1e-12), context
        if delta > before_k:  # first loading: δ_max follows the overlap up to δ*
            assert math.isclose(after_k, min(delta, limit), rel_tol=1e-12), context
            assert branch[k] in (NormalBranch.LOADING, NormalBranch.LIMIT), context
        elif branch[k] == NormalBranch.ADHESIVE:  # the only way down: reloading starts from the current overlap
            k_star = p.unloading_stiffness(before_k)
            assert after_k <= before_k and math.isclose(after_k, (k_star + p.kc) / (k_star - p.k1) * delta, rel_tol=1e-9), context
        else:
            assert after_k == before_k, context
        scale = p.k2 * max(delta, limit)
        assert spring_force[k] >= -p.kc * delta - ROUND_OFF * scale, context  # never below the adhesive floor
        if branch[k] == NormalBranch.LOADING:
            assert math.isclose(spring_force[k], p.k1 * delta, rel_tol=1e-9, abs_tol=ROUND_OFF * scale), context
        if branch[k] == NormalBranch.LIMIT:
            assert math.isclose(spring_force[k], p.k2 * (delta - p.plastic_limit_m), rel_tol=1e-9, abs_tol=ROUND_OFF * scale), context

    for name in ("LOADING", "UNLOADING", "LIMIT", "ADHESIVE"):  # what the examples reached (--hypothesis-show-statistics)
        if np.any(branch == NormalBranch[name]):
            event(f"branch {name}")
    if np.any(forces.sliding):
        event("sliding")
    normal_force = forces.normal_force_N
    reference = np.maximum(normal_force + p.kc * overlap, 0.0) if p.coulomb_reference == "repulsive_part" else np.abs(normal_force)
    coulomb_limit = p.friction * np.where(touching, reference, 0.0)
    magnitude = np.linalg.norm(forces.tangential_force_N, axis=-1)
    assert np.all(magnitude <= coulomb_limit * (1.0 + 1e-12) + 1e-300), (magnitude, coulomb_limit)
    along_normal = np.abs(np.sum(forces.tangential_force_N * normals, axis=-1))
    assert np.all(along_normal <= 1e-9 * magnitude + 1e-300), (along_normal, magnitude)  # f_t in the tangent plane


def stored_energy_J(p: LawParameters, overlap_m: np.ndarray, max_overlap_m: np.ndarray) -> np.ndarray:
    """U = k* (δ − δ0)²/2 of the branch each step ends on, δ0 = (k* − k1)/k* δ_max; 0 where open."""
    k_star = p.unloading_stiffness(max_overlap_m)
    force_free = (k_star - p.k1) / k_star * max_overlap_m
    return np.where(overlap_m > 0.0, 0.5 * k_star * (overlap_m - force_free) ** 2, 0.0)


@LAW_SETTINGS
@given(parameters=law_parameters(viscous=False), path=overlap_paths, closing=st.floats(-0.3, 0.0))
def test_without_viscosity_the_contact_creates_no_energy(parameters: LawParameters, path: list[float], closing: float) -> None:
    p = parameters
    overlap = np.append(np.asarray(path[:-1]), closing) * p.limit_overlap_m  # the loop ends open (δ ≤ 0)
    still = np.zeros((STEPS, 3))
    before, forces = drive(p.law(), overlap, np.tile([1.0, 0.0, 0.0], (STEPS, 1)), still)
    closed = np.maximum(np.concatenate([[0.0], overlap]), 0.0)  # δ⁺: an open contact does no work
    increments = forces.normal_force_N * np.diff(closed)
    work = np.cumsum(increments)
    energy = stored_energy_J(p, overlap, forces.history.max_overlap_m)
    tolerance = ROUND_OFF * (np.cumsum(np.abs(increments)) + energy) + 1e-300
    assert np.all(work >= energy - tolerance), (work - energy, overlap / p.limit_overlap_m, forces.branch)
    assert energy[-1] == 0.0 and work[-1] >= -tolerance[-1]  # around the closed loop: W >= 0
    if np.any(forces.branch == NormalBranch.ADHESIVE):
        event("adhesive branch")


# --- the config loader ---

SCHEMAS = (BoxRunConfig, RingRunConfig, CollisionConfig)
CHOICES = ("box", "ring_cell", "luding", "linear", "uniform", "float32", "float64", "repulsive_part",
           "absolute_normal", "sphere", "wall", "x-", "z-", "z+")


def schema_paths(cls: type, prefix: tuple[str, ...] = ()) -> list[tuple[str, ...]]:
    """Every key path of a config dataclass (sections and their keys)."""
    paths = []
    for name, annotation in typing.get_type_hints(cls).items():
        paths.append(prefix + (name,))
        if dataclasses.is_dataclass(annotation):
            paths += schema_paths(annotation, prefix + (name,))
    return paths


PATHS = sorted({path for cls in SCHEMAS for path in schema_paths(cls)})
FIELD_NAMES = sorted({path[-1] for path in PATHS})


def near_miss(name: str, draw: st.DrawFn) -> str:
    """`name` with one character replaced, dropped or doubled."""
    index = draw(st.integers(0, len(name) - 1))
    edit = draw(st.sampled_from(["replace", "drop", "double"]))
    letter = draw(st.sampled_from(string.ascii_lowercase + "_"))
    if edit == "replace":
        return name[:index] + letter + name[index + 1 :]
    return name[:index] + name[index + 1 :] if edit == "drop" else name[:index] + name[index] + name[index:]


keys = st.one_of(st.sampled_from(FIELD_NAMES), st.text(string.ascii_letters + "_-. ", min_size=1, max_size=8))
scalars = st.one_of(
    st.booleans(),
    st.integers(-(2**70), 2**70),
    st.just(10**400),
    st.floats(allow_nan=True, allow_infinity=True),
    st.floats(-2.0, 2.0),
    st.sampled_from(CHOICES),
    st.text(max_size=6),
    st.datetimes(),
    st.dates(),
    st.times(),
)
values = st.recursive(scalars, lambda inner: st.lists(inner, max_size=4) | st.dictionaries(keys, inner, max_size=3), max_leaves=8)
BASES = (
    {"run": {"duration_s": 0.01, "particle_count": 8}},
    {"scenario": "ring_cell", "run": {"duration_s": 0.01}, "ring": {"length_scale": 0.5, "sector_angle_deg": 30.0}},
    {},  # a collision
)


@st.composite
def tables(draw: st.DrawFn) -> tuple[type, dict]:
    """A valid config table (box, ring cell or collision) with random keys set, removed or misspelt."""
    base_index = draw(st.integers(0, len(BASES) - 1))
    table = {key: dict(value) if isinstance(value, dict) else value for key, value in BASES[base_index].items()}
    schema = (BoxRunConfig, RingRunConfig, CollisionConfig)[base_index]
    paths = schema_paths(schema)
    for _ in range(draw(st.integers(1, 4))):
        path = list(draw(st.sampled_from(paths)))
        kind = draw(st.sampled_from(["set", "set", "set", "misspell", "delete", "unknown"]))
        if kind == "misspell":
            path[-1] = near_miss(path[-1], draw)
        elif kind == "unknown":
            path[-1] = draw(keys)
        section = table
        for name in path[:-1]:
            section = section.setdefault(name, {})
            if not isinstance(section, dict):
                break
        else:
            if kind == "delete":
                section.pop(path[-1], None)
            else:
                section[path[-1]] = draw(values)
    return schema, table


def key_paths(table: object, prefix: str = "") -> set[str]:
    """The dotted key paths of a (nested) table, as the loader spells them in its messages."""
    if not isinstance(table, dict):
        return set()
    paths = set()
    for key, value in table.items():
        dotted = f"{prefix}.{key}" if prefix else str(key)
        paths |= {dotted} | key_paths(value, dotted)
    return paths


def assert_names_a_parameter(error: ConfigError, table: dict) -> None:
    """The error's parameter is in its message and is "config", a key of the schemas or a key path of the input."""
    parameter = error.parameter
    assert isinstance(parameter, str) and parameter and parameter in str(error), repr(error)
    if parameter == "config":
        return
    dotted = re.sub(r"\[\d+\]", "", parameter)  # box.size_m[2] -> box.size_m
    path = tuple(dotted.split("."))
    assert path in PATHS or path[-1] in FIELD_NAMES or dotted in key_paths(table), (parameter, str(error))


def load(schema: type, table: dict):
    """The config of `table`: through `parse_config` for a run (it picks the scenario), else `from_mapping`."""
    return from_mapping(schema, table) if schema is CollisionConfig else parse_config(table)


@CONFIG_SETTINGS
@given(case=tables())
def test_random_tables_load_or_raise_a_config_error_naming_a_parameter(case: tuple[type, dict]) -> None:
    schema, table = case
    try:
        config = load(schema, table)
    except ConfigError as error:
        assert_names_a_parameter(error, table)
        event(f"ConfigError: {str(error).split(' = ')[0].split(' (')[0][:40]}")
    else:
        assert dataclasses.is_dataclass(config)
        event("loaded")


@st.composite
def toml_texts(draw: st.DrawFn) -> tuple[type, str]:
    """A config's TOML text with random character edits (the TOML may break, or parse into other values)."""
    schema, table = draw(tables())
    text = tomli_w.dumps(table)
    for _ in range(draw(st.integers(0, 4))):
        index = draw(st.integers(0, len(text)))
        piece = draw(st.text(alphabet='[]{}="\'.,#\n 0123456789-+eE_:abcxyz\\\x00', max_size=3))
        cut = draw(st.integers(0, 3))
        text = text[:index] + piece + text[index + cut :]
    return schema, text


@CONFIG_SETTINGS
@given(case=toml_texts())
def test_random_toml_text_loads_or_raises_a_config_error_naming_a_parameter(case: tuple[type, str], tmp_path_factory) -> None:
    schema, text = case
    path = tmp_path_factory.getbasetemp() / "random.toml"
    path.write_text(text)
    table: dict = {}
    try:
        table = load_toml(path)
        config = load(schema, table)
    except ConfigError as error:
        assert_names_a_parameter(error, table)
        event("ConfigError: " + ("TOML" if error.parameter == "config" else "config"))
    else:
        assert dataclasses.is_dataclass(config)
        event("loaded")


def test_the_strategies_reach_the_errors_they_are_meant_to() -> None:
    """A few fixed inputs of the kinds the strategies generate, each with the error it must give."""
    huge = {"run": {"duration_s": 10**400}}
    assert_raises_naming(BoxRunConfig, huge, "run.duration_s")
    assert_raises_naming(BoxRunConfig, {"run": {"duration_s": 0.01}, "scenario": ["box"]}, "scenario")
    assert_raises_naming(CollisionConfig, {"radius_m": 1e-200}, "radius_m")
    assert_raises_naming(CollisionConfig, {"contact": {"elastic_stiffness_N_per_m": 1e308}}, "elastic_stiffness_N_per_m")
    assert_raises_naming(BoxRunConfig, {"run": {"duration_s": datetime.date(2024, 1, 1)}}, "run.duration_s")
    assert_raises_naming(BoxRunConfig, {"run": {"duration_s": 0.01}, "box": {"walls": [["z-"]]}}, "box.walls[0]")


def assert_raises_naming(schema: type, table: dict, parameter: str) -> None:
    try:
        load(schema, table)
    except ConfigError as error:
        assert error.parameter == parameter, str(error)
        assert_names_a_parameter(error, table)
    else:
        raise AssertionError(f"{table} loaded")


def test_a_binary_or_unreadable_config_file_is_a_config_error(tmp_path: Path) -> None:
    binary = tmp_path / "binary.toml"
    binary.write_bytes(b"\x89HDF\r\n\x1a\n\x00\xff")
    for path in (binary, tmp_path):
        try:
            load_toml(path)
        except ConfigError as error:
            assert error.parameter == "config" and str(path) in str(error)
        else:
            raise AssertionError(f"{path} loaded")
