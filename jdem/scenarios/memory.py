"""The peak memory of a run, estimated from its sizes before anything is allocated.

`estimate_memory(config)` adds up, from the config alone (no arrays are made):

- the particles and their state: N particles (free; a ring cell adds its wall
  particles, a fraction of N), each with about `PARTICLE_VECTORS` 3-vectors of
  the run's float type (motion, forces, the contact list's reference positions,
  the chunk loop's copies) and the host's copies (radii, masses, lattice);
- the contact list: C = `[contact_list] pairs_per_particle` × N slots, each
  with its pair, key, history and forces, `CONTACT_COPIES` times over (the
  list, the network of a force evaluation, the chunk loop's copies);
- the candidate search of a rebuild: 27 neighbour cells × `cell_capacity`
  slots per particle (a mask, the other particle, the flat index), what the
  JAX search needs; the native search (`jdem.simulate.contact_list`) needs none,
  but a machine without a C++ compiler runs the JAX one, so the estimate keeps it;
- the cell grid: about `CELLS_PER_PARTICLE` cells per particle (a loose
  initial lattice), `cell_capacity` slots each;
- the snapshots held in memory (one: the run appends each to its file).

It is a rough estimate (JAX's compilation, its allocator and the Python
allocator add their own), meant to refuse a run that cannot fit before it
allocates: `check_memory(config)` raises `ConfigError` naming
`run.particle_count` when the estimate exceeds the memory available
(`available_memory_bytes`: MemAvailable of /proc/meminfo, or the free pages
from `os.sysconf`, and no more than the address space left under
`ulimit -v`). This module imports no JAX.
"""

from __future__ import annotations

import dataclasses
import math
import os
import resource
from pathlib import Path
from typing import Any

from jdem.errors import ConfigError

PARTICLE_VECTORS = 48  # 3-vectors per particle, float type (state, forces, reference positions, chunk copies)
HOST_FLOATS_PER_PARTICLE = 16  # radii, masses, inertia, lattice and initial positions on the host
CONTACT_FLOATS = 16  # per slot: overlap, max overlap, tangential spring (3), forces (4), ... (float type)
CONTACT_INT_BYTES = 24  # per slot: pair (2 int32), key (int64), branch, flags
CONTACT_COPIES = 3
NEIGHBOUR_CELLS = 27
CANDIDATE_BYTES = 17  # per candidate: mask (bool), other (int32), flat index (int64), first (int32)
CELLS_PER_PARTICLE = 2.0
DEFAULT_CELL_CAPACITY = 12  # when `[contact_list] cell_capacity` is left to its default (random close packing)


@dataclasses.dataclass(frozen=True)
class MemoryEstimate:
    """Peak memory of a run (bytes) by part; `total_bytes` their sum."""

    particle_count: int
    particles_bytes: int
    contacts_bytes: int
    candidates_bytes: int
    cells_bytes: int
    snapshots_bytes: int

    @property
    def total_bytes(self) -> int:
        return self.particles_bytes + self.contacts_bytes + self.candidates_bytes + self.cells_bytes + self.snapshots_bytes

    def describe(self) -> str:
        parts = (
            ("particles", self.particles_bytes),
            ("contact list", self.contacts_bytes),
            ("candidate search", self.candidates_bytes),
            ("cell grid", self.cells_bytes),
            ("snapshot", self.snapshots_bytes),
        )
        return f"about {human_bytes(self.total_bytes)} (" + ", ".join(f"{name} {human_bytes(size)}" for name, size in parts) + ")"


def human_bytes(size: float) -> str:
    for unit in ("B", "KB", "MB", "GB", "TB"):
        if size < 1000.0 or unit == "TB":
            return f"{size:.3g} {unit}"
        size /= 1000.0
    raise AssertionError("unreachable")


def estimate_memory_for(
    particle_count: int,
    pairs_per_particle: float,
    cell_capacity: int | None,
    float_bytes: int,
    snapshots_in_memory: int = 1,
) -> MemoryEstimate:
    """The peak memory of a run of `particle_count` particles (see the module doc)."""
    n = int(particle_count)
    slots = max(1, math.ceil(pairs_per_particle * n))
    capacity = DEFAULT_CELL_CAPACITY if cell_capacity is None else int(cell_capacity)
    contact_slot = CONTACT_FLOATS * float_bytes + CONTACT_INT_BYTES
    snapshot = n * 9 * float_bytes + slots * (CONTACT_FLOATS // 2 * float_bytes + 9)
    return MemoryEstimate(
        particle_count=n,
        particles_bytes=n * (PARTICLE_VECTORS * 3 + HOST_FLOATS_PER_PARTICLE) * float_bytes,
        contacts_bytes=CONTACT_COPIES * slots * contact_slot,
        candidates_bytes=NEIGHBOUR_CELLS * capacity * n * CANDIDATE_BYTES,
        cells_bytes=int(CELLS_PER_PARTICLE * n) * capacity * 4,
        snapshots_bytes=snapshots_in_memory * snapshot,
    )


def estimate_memory(config: Any) -> MemoryEstimate:
    """The peak memory of the run of a validated config (box or ring cell), from its sizes only."""
    float_bytes = 4 if config.run.precision == "float32" else 8
    lists = config.contact_list
    return estimate_memory_for(config.run.particle_count, lists.pairs_per_particle, lists.cell_capacity, float_bytes)


def _meminfo_available(path: Path = Path("/proc/meminfo")) -> int | None:
    try:
        for line in path.read_text().splitlines():
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        return None
    return None


def _address_space_left() -> int | None:
    """What `ulimit -v` leaves of the address space (bytes), or None without a limit."""
    soft, _ = resource.getrlimit(resource.RLIMIT_AS)
    if soft == resource.RLIM_INFINITY:
        return None
    used = 0
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmSize:"):
                used = int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    return max(0, soft - used)


def available_memory_bytes() -> tuple[int | None, str]:
    """(bytes available, where that figure comes from); (None, "") if it cannot be read."""
    available, source = _meminfo_available(), "MemAvailable in /proc/meminfo"
    if available is None:
        try:
            available = os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
            source = "free pages (os.sysconf)"
        except (ValueError, OSError):
            available, source = None, ""
    left = _address_space_left()
    if left is not None and (available is None or left < available):
        available, source = left, "the address space left under `ulimit -v`"
    return available, source


def check_memory(config: Any) -> MemoryEstimate:
    """Raise `ConfigError` naming `run.particle_count` if the run of `config` would not fit in the available
    memory; returns the estimate. Allocates nothing."""
    estimate = estimate_memory(config)
    available, source = available_memory_bytes()
    if available is not None and estimate.total_bytes > available:
        per_particle = estimate.total_bytes / max(estimate.particle_count, 1)
        fitting = int(available / per_particle)
        message = (
            f"run.particle_count = {estimate.particle_count}: the run needs {estimate.describe()} of memory at its "
            f"peak, more than the {human_bytes(available)} available ({source}); lower run.particle_count "
            f"(about {fitting} would fit) or run on a machine with more memory"
        )
        raise ConfigError("run.particle_count", estimate.particle_count, f"<= about {fitting} here", message)
    return estimate
