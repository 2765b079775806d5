"""The settled-bed benchmark (issues 3 and 6).

N polydisperse spheres (spec section 1 radii, ρ = 2000 kg/m³) in a box
periodic in x and y with a flat bottom wall and gravity, about 20 diameters
deep. Models: ``linear`` (spring-dashpot with tangential history, kn = 500 N/m,
kt = 20 N/m, γn = 0.002 kg/s, γt = 0.0005 kg/s, μ = 0.5) and ``luding``
(the paper's parameters, kc/k2 = 1/5). dt = 3.6·10⁻⁶ s.

Preparation: a bed of `BASE_COUNT` particles is poured from a loose lattice
and settled once with the linear law (cached under `benchmarks/.cache/`);
every case re-settles it briefly with its own law. Larger beds tile it
2×2, 4×4, ... in x–y (the box is periodic there, so the tiles join
seamlessly) and settle briefly again. A smaller bed (`--count` below
`BASE_COUNT`, e.g. 1,000) is poured and settled on its own, in a box whose
area is the base box's scaled by the count, so that it is as deep. The timed
run starts from that state.

Order (``--order``): ``tiled`` numbers the particles tile by tile, each tile in the base bed's
order (its lattice's rows); ``morton`` numbers them in the Z-order of the contact list's cells
(`jdem.simulate.particle_order`) before the re-settling, as LIGGGHTS' default ``atom_modify sort``
keeps its atoms sorted by space; ``random`` in a seeded random order, the worst case: neighbours
in space as far apart in memory as they can be (a long shear run's mixing tends towards it).

One case runs in its own process (`python -m benchmarks.settled_bed ...`), so
that its peak resident memory is its own; `runtime_floor_MiB` is that process's resident set once JAX's
runtime is up and before the case has an array (`runtime_floor_MiB`), so that the
peak's rest, peak − floor, is what the case itself takes; `run_peak_memory_MiB` is the high-water mark of
the timed run alone (its warm-up included), the preparation's (tiling, re-settling) left out. With ``--export BED.npz`` the case
writes the bed its timed run starts from (radii, positions; velocities are
zero and contact histories empty there), for the peers (`benchmarks.liggghts`,
`benchmarks.yade`) to run the same work; the same-work numbers (coordination
and bottom-wall pressure after the timed run, `benchmarks.same_work`) are in
every result.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import resource
import statistics
import sys
import time
from pathlib import Path

import numpy as np

import jdem  # noqa: F401  (enables float64)
import jax
import jax.numpy as jnp

from jdem.contact.law import ContactLaw, linear_law, luding_law
from jdem.simulate.native_library import CONTACT_IMPLEMENTATIONS, ContactImplementation
from jdem.simulate.contact_list import ContactListSpec
from jdem.simulate.engine import System, compiled_chunk, initialize, run_chunk, wall_forces
from jdem.scenarios.packing import loose_lattice
from jdem.simulate.particle_order import morton_order
from jdem.simulate.particles import make_particles, sample_radii_m
from jdem.simulate.space import PeriodicBox
from jdem.simulate.walls import PlaneWall

from benchmarks.same_work import coordination_number, weight_pressure_Pa

BASE_COUNT = 2000
DEPTH_DIAMETERS = 20.0
MEAN_RADIUS_M = 1.1e-3
DENSITY_KG_PER_M3 = 2000.0
TIME_STEP_S = 3.6e-6
SKIN_M = 0.3e-3
ORDERS = ("tiled", "morton", "random")
POUR_MAX_STEPS = 200_000  # the most steps a pour settles for
CACHE = Path(__file__).parent / ".cache"


def contact_law(model: str) -> ContactLaw:
    if model == "linear":
        return linear_law(500.0, 20.0, 0.002, 0.0005, 0.5)
    return luding_law(adhesive_over_elastic=0.2)


def base_box_side_m(volume_fraction: float = 0.6, count: int = BASE_COUNT) -> float:
    """Side of the periodic box so that `count` particles make a bed ~20 diameters deep."""
    a_max = 2.0 * MEAN_RADIUS_M / 1.5
    a_min = 0.5 * a_max
    mean_cube = (a_max**4 - a_min**4) / (4.0 * (a_max - a_min))
    solid_volume = count * 4.0 / 3.0 * math.pi * mean_cube
    return math.sqrt(solid_volume / volume_fraction / (DEPTH_DIAMETERS * 2.0 * MEAN_RADIUS_M))


def bed_system(side_m: float, height_m: float, max_radius_m: float, count: int) -> System:
    return System(
        space=PeriodicBox((0.0, 0.0, -0.01), (side_m, side_m, height_m), (True, True, False)),
        walls=(PlaneWall((0.0, 0.0, 0.0), (0.0, 0.0, 1.0)),),
        gravity_m_per_s2=(0.0, 0.0, -9.81),
        time_step_s=TIME_STEP_S,
        contact_list=ContactListSpec(SKIN_M, max_radius_m, pair_capacity=4 * count, cell_capacity=8),
    )


def settle(system, law, particles, position, velocity=None, max_steps=POUR_MAX_STEPS, steps_per_chunk=2000, rest_speed_m_per_s=1e-3):
    """Run until the rms speed is below `rest_speed_m_per_s`; returns (system, state, steps)."""
    state = initialize(system, law, particles, position, velocity)
    mass = float(jnp.sum(particles.mass_kg))
    steps = 0
    while steps < max_steps:
        system, state, _, diagnostics = run_chunk(system, state, law, particles, steps_per_chunk)
        steps += steps_per_chunk
        rms_speed = math.sqrt(2.0 * float(diagnostics.kinetic_energy_J) / mass)
        if rms_speed < rest_speed_m_per_s:
            break
    return system, state, steps


def base_bed(count: int = BASE_COUNT) -> tuple[np.ndarray, np.ndarray, float]:
    """(radii (N,), settled positions (N, 3), box side) of a bed of `count` particles poured on its own
    (the base bed, or a smaller one), cached on disk."""
    CACHE.mkdir(exist_ok=True)
    path = CACHE / f"bed_linear_{count}.npz"
    if path.exists():
        data = np.load(path)
        return data["radius_m"], data["position_m"], float(data["side_m"])
    side = base_box_side_m(count=count)
    radius = sample_radii_m(count, MEAN_RADIUS_M, 0.5, seed=2026)
    lattice_height = 4.0 * DEPTH_DIAMETERS * 2.0 * MEAN_RADIUS_M * max(1.0, math.sqrt(BASE_COUNT / count))  # a smaller box, taller: room for its sites
    position = loose_lattice(radius, (0.0, 0.0, 0.0), (side, side, lattice_height), seed=2026)
    system = bed_system(side, lattice_height, float(radius.max()), count)
    particles = make_particles(radius, DENSITY_KG_PER_M3)
    _, state, steps = settle(system, contact_law("linear"), particles, position)
    rest = "not at rest (rms speed ≥ 1 mm/s) after" if steps >= POUR_MAX_STEPS else "settled in"
    print(f"the bed of {count} particles: {rest} {steps} steps", file=sys.stderr)
    np.savez(path, radius_m=radius, position_m=np.asarray(state.motion.position_m), side_m=side)
    return radius, np.asarray(state.motion.position_m), side


def tiled_bed(count: int) -> tuple[np.ndarray, np.ndarray, float]:
    """A bed of `count` = BASE_COUNT · k² particles, the base bed tiled k × k in x–y; or, below
    BASE_COUNT, a bed poured on its own (`base_bed(count)`)."""
    if 0 < count < BASE_COUNT:
        return base_bed(count)
    tiles = int(round(math.sqrt(max(count, 0) / BASE_COUNT)))
    if tiles == 0 or tiles * tiles * BASE_COUNT != count:
        raise SystemExit(f"--count must be in [1, {BASE_COUNT}) or {BASE_COUNT} times a square number, got {count}")
    radius, position, side = base_bed()
    shifts = [(ix * side, iy * side, 0.0) for ix in range(tiles) for iy in range(tiles)]
    return np.tile(radius, len(shifts)), np.concatenate([position + s for s in shifts]), tiles * side


@dataclasses.dataclass
class BedResult:
    model: str
    count: int
    precision: str
    contact_implementation: str
    order: str
    steps: int
    compile_s: float
    seconds: list[float]
    particle_steps_per_s: float
    peak_memory_MiB: float
    runtime_floor_MiB: float
    run_peak_memory_MiB: float
    contacts: int
    backend: str
    coordination: float
    wall_pressure_Pa: float
    weight_pressure_Pa: float
    bed: str | None


def status_MiB(field: str) -> float:
    """A size of /proc/self/status (`VmRSS`: the resident set now, `VmHWM`: its high-water mark) in MiB; NaN where
    that file is not readable (not Linux)."""
    try:
        with open("/proc/self/status") as status:
            for line in status:
                if line.startswith(field + ":"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return math.nan


def reset_peak_rss() -> None:
    """Set the high-water mark `VmHWM` to the present resident set (Linux's /proc/self/clear_refs; nothing elsewhere)."""
    try:
        with open("/proc/self/clear_refs", "w") as refs:
            refs.write("5")
    except OSError:
        pass


def runtime_floor_MiB() -> float:
    """The process's resident set once JAX's runtime is up (its backend initialised, one tiny program compiled and
    run) and before anything of a case exists (MiB; NaN where /proc/self/status is not readable): the floor that no
    change to jdem removes, reported beside a case's peak so that the rest is jdem's own."""
    jax.block_until_ready(jax.jit(lambda x: x + 1.0)(jnp.zeros(1)))
    return status_MiB("VmRSS")


def bottom_wall_pressure_Pa(system: System, state, law: ContactLaw, particles, side_m: float) -> float:
    """Normal force of the bottom wall on the bed over the box area (Pa).

    The wall contact is evaluated with `jdem.simulate.engine.wall_forces` at the stored
    positions, velocities and wall-contact histories of `state` (what the next
    step would apply), not inferred from the weight.
    """
    force = wall_forces(system.walls, law, particles, state.motion, state.wall_history, system.time_step_s).force_N
    return float(jnp.sum(force[:, 2])) / side_m**2


def export_bed(path: Path, radius: np.ndarray, position: np.ndarray, side: float, height: float, model: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez(
        path, radius_m=np.asarray(radius, np.float64), position_m=np.asarray(position, np.float64),
        side_m=side, height_m=height, model=model, density_kg_per_m3=DENSITY_KG_PER_M3, time_step_s=TIME_STEP_S,
    )


def run_case(
    model: str,
    count: int,
    precision: str,
    steps: int,
    repetitions: int,
    export: Path | None = None,
    contact_implementation: ContactImplementation = "native",
    order: str = "tiled",
) -> BedResult:
    floor_MiB = runtime_floor_MiB()  # before the case has an array
    dtype = jnp.float32 if precision == "float32" else jnp.float64
    radius, position, side = tiled_bed(count)
    if order != "tiled":
        numbering = (
            morton_order(position, 2.0 * float(radius.max()) + SKIN_M) if order == "morton"  # the contact list's cell
            else np.random.default_rng(2026).permutation(count)
        )
        radius, position = radius[numbering], position[numbering]
    height = float(position[:, 2].max()) + 0.01
    law = contact_law(model)
    particles = make_particles(radius, DENSITY_KG_PER_M3, dtype=dtype)
    system = bed_system(side, height, float(radius.max()), count)
    system, state, _ = settle(system, law, particles, position, max_steps=4_000)  # re-settle the tiles briefly
    system = dataclasses.replace(system, contact_implementation=contact_implementation)  # settled with the default
    state = initialize(system, law, particles, state.motion.position_m, dtype=dtype)
    if export is not None:
        export_bed(export, radius, np.asarray(state.motion.position_m), side, height, model)
    start = time.perf_counter()
    compiled_chunk(system, steps).lower(state, law, particles).compile()  # ahead of time, to time the compilation
    compile_s = time.perf_counter() - start
    reset_peak_rss()  # from here the high-water mark is the timed run's (its warm-up included), not the preparation's
    system, state, _, diagnostics = run_chunk(system, state, law, particles, steps)  # warm-up (and any growth)
    jax.block_until_ready(state)
    seconds = []
    for _ in range(repetitions):
        start = time.perf_counter()
        system, state, _, diagnostics = run_chunk(system, state, law, particles, steps)
        jax.block_until_ready(state)
        seconds.append(time.perf_counter() - start)
    median = statistics.median(seconds)
    return BedResult(
        model=model,
        count=count,
        precision=precision,
        contact_implementation=contact_implementation,
        order=order,
        steps=steps,
        compile_s=compile_s,
        seconds=seconds,
        particle_steps_per_s=count * steps / median,
        peak_memory_MiB=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
        runtime_floor_MiB=floor_MiB,
        run_peak_memory_MiB=status_MiB("VmHWM"),
        contacts=int(diagnostics.contact_count),
        backend=jax.default_backend(),
        coordination=coordination_number(np.asarray(state.motion.position_m), radius, side),
        wall_pressure_Pa=bottom_wall_pressure_Pa(system, state, law, particles, side),
        weight_pressure_Pa=weight_pressure_Pa(radius, side, DENSITY_KG_PER_M3),
        bed=None if export is None else str(export),
    )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", choices=("linear", "luding"), default="linear")
    parser.add_argument("--count", type=int, default=BASE_COUNT)
    parser.add_argument("--precision", choices=("float64", "float32"), default="float64")
    parser.add_argument("--steps", type=int, default=10_000)
    parser.add_argument("--repetitions", type=int, default=3)
    parser.add_argument("--export", type=Path, default=None, help="write the start bed here (.npz) for the peers")
    parser.add_argument("--contact-implementation", choices=CONTACT_IMPLEMENTATIONS, default="native",
                        help="how the timed steps evaluate pairs (jdem.simulate.pair_pass; the bed settles with the default)")
    parser.add_argument("--order", choices=ORDERS, default="tiled", help="the particles' numbering (module doc)")
    args = parser.parse_args(argv)
    result = run_case(
        args.model, args.count, args.precision, args.steps, args.repetitions, args.export, args.contact_implementation, args.order
    )
    print(json.dumps(dataclasses.asdict(result)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
