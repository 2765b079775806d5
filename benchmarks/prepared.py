"""The settled bed of `benchmarks.settled_bed`, prepared once and cached (shared by
`benchmarks.batch`, `benchmarks.precision` and `benchmarks.components`).

`settled(model, count)` does what `settled_bed.run_case` does before its timed
run (tile the cached base bed, re-settle it briefly with the case's law, in
float64) and caches the result under `benchmarks/.cache/` (positions and the
contact-list capacities the re-settling grew to), so that worker processes and
repeated runs start from the same bits without re-settling. The timed runs then
start from `initialize` at those positions (velocities zero, histories empty),
as in `settled_bed.run_case`.

Also: the load average (`stack`/`unstack` for batches of pytrees are `jdem.simulate.batch`'s).
"""

from __future__ import annotations

import dataclasses
import math
import os
import resource
import sys
from pathlib import Path

import numpy as np

import jdem  # noqa: F401  (enables float64)
import jax.numpy as jnp

from jdem.contact.law import ContactLaw
from jdem.simulate.engine import System, initialize
from jdem.simulate.particles import Particles, make_particles

from benchmarks.settled_bed import CACHE, DENSITY_KG_PER_M3, bed_system, contact_law, settle, tiled_bed

# the paper's adhesion strengths kc/k2
PAPER_RATIOS = (0.0, 0.1, 0.2, 0.4, 0.6, 1.0)


@dataclasses.dataclass(frozen=True)
class Bed:
    system: System
    radius_m: np.ndarray
    position_m: np.ndarray  # settled, float64, wrapped into the box
    side_m: float
    height_m: float

    @property
    def count(self) -> int:
        return len(self.radius_m)

    @property
    def mean_radius_m(self) -> float:
        return float(np.mean(self.radius_m))

    def particles(self, dtype=jnp.float64) -> Particles:
        return make_particles(self.radius_m, DENSITY_KG_PER_M3, dtype=dtype)

    def state(self, law: ContactLaw, dtype=jnp.float64, position_m: np.ndarray | None = None):
        """The start state of a timed run: `initialize` at the settled positions (velocities zero)."""
        position = self.position_m if position_m is None else position_m
        return initialize(self.system, law, self.particles(dtype), position, dtype=dtype)


def settled(model: str, count: int) -> Bed:
    """The bed of `count` particles re-settled with `model`'s law (as in `settled_bed.run_case`), cached."""
    CACHE.mkdir(exist_ok=True)
    path = CACHE / f"resettled_{model}_{count}.npz"
    radius, position, side = tiled_bed(count)
    height = float(position[:, 2].max()) + 0.01
    system = bed_system(side, height, float(radius.max()), count)
    if path.exists():
        data = np.load(path)
        spec = dataclasses.replace(
            system.contact_list, pair_capacity=int(data["pair_capacity"]), cell_capacity=int(data["cell_capacity"])
        )
        return Bed(dataclasses.replace(system, contact_list=spec), radius, data["position_m"], side, height)
    law = contact_law(model)
    system, state, steps = settle(system, law, make_particles(radius, DENSITY_KG_PER_M3), position, max_steps=4_000)
    settled_position = np.asarray(state.motion.position_m)
    print(f"re-settled the {model} bed of {count} in {steps} steps", file=sys.stderr)
    np.savez(
        path, position_m=settled_position, pair_capacity=system.contact_list.pair_capacity,
        cell_capacity=system.contact_list.cell_capacity,
    )
    return Bed(system, radius, settled_position, side, height)


def load_average() -> str:
    one, five, fifteen = os.getloadavg()
    return f"{one:.2f} {five:.2f} {fifteen:.2f}"


def memory_MiB(compiled) -> float:
    """XLA's buffers of a compiled function (arguments + outputs + temporaries − aliased), MiB; NaN if unknown."""
    stats = compiled.memory_analysis()
    if stats is None:
        return math.nan
    total = stats.argument_size_in_bytes + stats.output_size_in_bytes + stats.temp_size_in_bytes - stats.alias_size_in_bytes
    return total / 2**20


def tree_environment(tree: Path) -> dict[str, str]:
    """This process's environment with source tree `tree` alone on PYTHONPATH: a subprocess then imports that tree's
    `jdem`, `calibration` and `benchmarks` (check it: an editable install's import hook could give another's)."""
    return {**os.environ, "PYTHONPATH": str(tree)}


def peak_rss_MiB() -> float:
    """The process's peak resident set size so far (MiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
