"""Shared test helpers: the paper's parameters, closed forms and drivers.

The closed forms here are derived from the spec (sections 3–5) in plain
Python, independently of jdem's own helpers, so that a wrong formula in the
code makes a test fail. SI units throughout. The last sections run `jdem`
in-process (`run_cli`, with a config from `write_config`) and `jdem run` in subprocesses, watching its
checkpoint (the kill-and-resume tests).
"""

from __future__ import annotations

import dataclasses
import math
import subprocess
import sys
import time
from pathlib import Path

import h5py
import jax
import numpy as np
import pytest
import tomli_w

from jdem.cli import main
from jdem.scenarios.collision import CollisionConfig, CollisionRecord, CollisionSummary, simulate_collision, summarize
from jdem.config import ContactConfig
from jdem.contact.law import ContactForces, ContactLaw, luding_law
from jdem.contact.loading_path import overlap_path_response
from jdem.simulate.integrator import Motion

# The paper's first parameter set (Sect. 2.2).
K2_N_PER_M = 500.0
K1_N_PER_M = 100.0  # k1/k2 = 1/5
PLASTIC_DEPTH_RATIO = 0.05
RADIUS_M = 1.1e-3
DENSITY_KG_PER_M3 = 2000.0
PAPER_ADHESION_RATIOS = (0.0, 0.1, 0.2, 0.4, 0.6, 1.0)  # kc/k2
PAPER_LIMIT_ADHESION = (0.0, 4.0 / 11.0, 2.0 / 3.0, 8.0 / 7.0, 3.0 / 2.0, 2.0)  # χ_f, quoted from the paper

PAIR_EFFECTIVE_DIAMETER_M = RADIUS_M  # 2 a a / (a + a)
PAIR_PLASTIC_LIMIT_OVERLAP_M = PLASTIC_DEPTH_RATIO * PAIR_EFFECTIVE_DIAMETER_M  # δ_f
PAIR_LIMIT_MAX_OVERLAP_M = K2_N_PER_M / (K2_N_PER_M - K1_N_PER_M) * PAIR_PLASTIC_LIMIT_OVERLAP_M  # δ*
PATH_TIME_STEP_S = 1e-6  # only the dashpot and the tangential spring see it


def paper_law(
    adhesive_over_elastic: float = 0.2,
    normal_viscosity_kg_per_s: float = 0.0,
    plastic_over_elastic: float = K1_N_PER_M / K2_N_PER_M,
    friction_coefficient: float = 0.01,
    coulomb_reference: str = "repulsive_part",
) -> ContactLaw:
    """The paper's law (k2 = 500 N/m, kt/k2 = 1/25, γt/γn = 1/4, φ_f = 0.05), no viscosity unless asked."""
    return luding_law(
        elastic_stiffness_N_per_m=K2_N_PER_M,
        plastic_over_elastic=plastic_over_elastic,
        adhesive_over_elastic=adhesive_over_elastic,
        friction_coefficient=friction_coefficient,
        normal_viscosity_kg_per_s=normal_viscosity_kg_per_s,
        plastic_depth_ratio=PLASTIC_DEPTH_RATIO,
        coulomb_reference=coulomb_reference,  # type: ignore[arg-type]
    )


_overlap_path_response = jax.jit(overlap_path_response)


def drive(law: ContactLaw, overlap_path_m: np.ndarray) -> ContactForces:
    """`law` along a prescribed overlap path (m), shape (steps,), for the equal-sphere pair; numpy outputs."""
    forces = _overlap_path_response(law, overlap_path_m, PAIR_EFFECTIVE_DIAMETER_M, PATH_TIME_STEP_S)
    return jax.tree.map(np.asarray, forces)


def piecewise_linear_path(waypoints_m: list[float], points_per_segment: int = 400) -> np.ndarray:
    """Overlaps (m) from 0 through `waypoints_m` in equal steps per segment, without the starting 0."""
    nodes = [0.0, *waypoints_m]
    segments = [np.linspace(start, end, points_per_segment + 1)[1:] for start, end in zip(nodes[:-1], nodes[1:])]
    return np.concatenate(segments)


def unloading_stiffness(max_overlap_m: float, limit_max_overlap_m: float = PAIR_LIMIT_MAX_OVERLAP_M) -> float:
    """k* = k1 + (k2 − k1) min(δ_max/δ*, 1) (N/m) for the paper's k1, k2."""
    return K1_N_PER_M + (K2_N_PER_M - K1_N_PER_M) * min(max_overlap_m / limit_max_overlap_m, 1.0)


def sphere_mass_kg(radius_m: float = RADIUS_M) -> float:
    return 4.0 / 3.0 * math.pi * radius_m**3 * DENSITY_KG_PER_M3


def reduced_mass_kg(partner: str) -> float:
    """m_red of two equal spheres (m/2) or of a sphere against an immovable wall (m)."""
    return sphere_mass_kg() / 2.0 if partner == "sphere" else sphere_mass_kg()


def effective_diameter_m(partner: str) -> float:
    return RADIUS_M if partner == "sphere" else 2.0 * RADIUS_M


@dataclasses.dataclass(frozen=True)
class ElasticPlasticRebound:
    """Closed-form head-on collision without viscosity (energy balance on each branch, spec sections 3 and 5).

    Loading stores k1 δ²/2 up to δ* and then k2 (δ − δ_f)²/2 more on the limit
    branch; unloading on the branch (k*, δ0) returns k* (δ_max − δ0)²/2 down to
    δ0, costs k* (δ0 − δ_min)²/2 down to δ_min = k* δ0/(k* + kc) and kc δ_min²/2
    on the adhesive branch; together k* kc δ0²/(k* + kc).
    """

    relative_speed_m_per_s: float
    partner: str
    adhesive_stiffness_N_per_m: float
    plastic_stiffness_N_per_m: float = K1_N_PER_M

    @property
    def limit_max_overlap_m(self) -> float:
        k1, k2 = self.plastic_stiffness_N_per_m, K2_N_PER_M
        return k2 / (k2 - k1) * PLASTIC_DEPTH_RATIO * effective_diameter_m(self.partner)

    @property
    def kinetic_energy_J(self) -> float:
        return 0.5 * reduced_mass_kg(self.partner) * self.relative_speed_m_per_s**2

    @property
    def max_overlap_m(self) -> float:
        k1, k2 = self.plastic_stiffness_N_per_m, K2_N_PER_M
        delta_star = self.limit_max_overlap_m
        delta_f = PLASTIC_DEPTH_RATIO * effective_diameter_m(self.partner)
        plastic = self.relative_speed_m_per_s * math.sqrt(reduced_mass_kg(self.partner) / k1)
        if plastic <= delta_star:
            return plastic
        energy_left = self.kinetic_energy_J - 0.5 * k1 * delta_star**2
        return delta_f + math.sqrt((delta_star - delta_f) ** 2 + 2.0 * energy_left / k2)

    @property
    def unloading_stiffness_N_per_m(self) -> float:
        k1, k2 = self.plastic_stiffness_N_per_m, K2_N_PER_M
        return k1 + (k2 - k1) * min(self.max_overlap_m / self.limit_max_overlap_m, 1.0)

    @property
    def outgoing_energy_J(self) -> float:
        """Kinetic energy after the collision; negative means the pair is captured (sticks)."""
        k_star, kc = self.unloading_stiffness_N_per_m, self.adhesive_stiffness_N_per_m
        delta_max = min(self.max_overlap_m, self.limit_max_overlap_m)
        force_free = (k_star - self.plastic_stiffness_N_per_m) / k_star * delta_max
        returned = 0.5 * k_star * (self.max_overlap_m - force_free) ** 2
        return returned - 0.5 * k_star * kc * force_free**2 / (k_star + kc)

    @property
    def separates(self) -> bool:
        return self.outgoing_energy_J > 0.0

    @property
    def restitution(self) -> float:
        return math.sqrt(self.outgoing_energy_J / self.kinetic_energy_J)


def collision_config(
    relative_speed_m_per_s: float,
    normal_viscosity_kg_per_s: float = 0.0,
    partner: str = "sphere",
    **collision: float,
) -> CollisionConfig:
    """A `CollisionConfig` with the paper's contact parameters; other `CollisionConfig` fields by keyword.

    Its contact section sets the time step (through k2 and γn) and nothing
    else here: the law is passed to `collide` separately, so that collisions
    differing only in the law share one compiled simulation.
    """
    contact = ContactConfig(normal_viscosity_kg_per_s=normal_viscosity_kg_per_s)
    return CollisionConfig(relative_speed_m_per_s=relative_speed_m_per_s, partner=partner, contact=contact, **collision)


_simulate_collision = jax.jit(simulate_collision, static_argnums=(1,))


def collide(config: CollisionConfig, law: ContactLaw) -> tuple[Motion, CollisionRecord, CollisionSummary]:
    """Simulate `config` with `law` (compiled once per config) and summarize it."""
    motion, record = _simulate_collision(law, config)
    return motion, record, summarize(config, record)


def paper_collision(
    relative_speed_m_per_s: float,
    adhesive_over_elastic: float = 0.2,
    normal_viscosity_kg_per_s: float = 0.0,
    partner: str = "sphere",
    **collision: float,
) -> tuple[Motion, CollisionRecord, CollisionSummary]:
    """A collision with the paper's law at the given kc/k2 and γn."""
    config = collision_config(relative_speed_m_per_s, normal_viscosity_kg_per_s, partner, **collision)
    return collide(config, paper_law(adhesive_over_elastic, normal_viscosity_kg_per_s))


def stack_laws(laws: list[ContactLaw]) -> ContactLaw:
    """One `ContactLaw` whose leaves carry a leading batch axis, one entry per law."""
    return jax.tree.map(lambda *leaves: np.stack([np.asarray(leaf, dtype=np.float64) for leaf in leaves]), *laws)


def branch_runs(branches: list[str]) -> list[str]:
    """The sequence of branches with consecutive repeats collapsed."""
    return [name for index, name in enumerate(branches) if index == 0 or branches[index - 1] != name]


# --- `jdem run` in a subprocess, for the kill-and-resume tests (tests/test_resume.py, tests/test_random_kills.py) ---

RUN_TIMEOUT_S = 180


def start_run(
    config: Path, out: Path, *extra: str, launcher: list[str] | None = None, env: dict[str, str] | None = None
) -> subprocess.Popen:
    """`jdem run CONFIG --out OUT --no-progress EXTRA...` in a subprocess (stdout and stderr together).

    `launcher` replaces the default ``python -m jdem``; `env` replaces the environment.
    """
    launcher = [sys.executable, "-m", "jdem"] if launcher is None else launcher
    command = [*launcher, "run", str(config), "--out", str(out), "--no-progress", *extra]
    return subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)


def checkpoint_attributes(path: Path) -> dict | None:
    """The checkpoint's attributes, or None while there is none (it is replaced atomically, never partial)."""
    try:
        with h5py.File(path, "r") as handle:
            return dict(handle.attrs)
    except (FileNotFoundError, OSError):
        return None


def wait_for_checkpoint_after(
    process: subprocess.Popen, path: Path, chunks_done: int, timeout_s: float = RUN_TIMEOUT_S
) -> int:
    """Wait until the running `process` has written a checkpoint beyond `chunks_done` chunks; returns its chunks."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        attributes = checkpoint_attributes(path)
        if attributes is not None and attributes["chunks_done"] > chunks_done:
            return int(attributes["chunks_done"])
        if process.poll() is not None:
            output = process.stdout.read()
            pytest.fail(f"jdem run ended (code {process.returncode}) before a checkpoint after {chunks_done}:\n{output}")
        time.sleep(0.01)
    pytest.fail("no new checkpoint within the timeout")


def finish(process: subprocess.Popen, timeout_s: float = RUN_TIMEOUT_S) -> tuple[int, str]:
    """Wait for `process`; returns (exit code, output)."""
    output, _ = process.communicate(timeout=timeout_s)
    return process.returncode, output


def attributes_but_run_id(path: Path) -> dict:
    """The HDF5 file's root attributes without its run id."""
    with h5py.File(path, "r") as handle:
        return {key: value for key, value in handle.attrs.items() if key != "run_id"}


def write_config(directory: Path, table: dict, name: str = "config.toml") -> Path:
    """`table` written as the TOML config `directory / name`."""
    path = directory / name
    path.write_text(tomli_w.dumps(table))
    return path


def run_cli(*args: str | Path) -> int:
    """`jdem ARGS` in this process: its exit code."""
    return main([str(arg) for arg in args])
