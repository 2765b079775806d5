"""The contact list: candidate pairs from a cell list with a skin, and their history.

Candidates are pairs (i, j), i < j, not both fixed, whose surfaces are closer
than `skin_m` (|x_i − x_j| < a_i + a_j + skin, through the space's nearest
image). The list is rebuilt when some particle has moved more than skin/2
since the last build, so that no contact can form between two rebuilds
without being a candidate.

History re-keying: the list is kept sorted by the pair key i·N + j. At each
rebuild the new keys are looked up in the old sorted keys (`searchsorted`): a
pair that persists keeps its δ_max and ξ exactly, a new pair starts at zero,
a pair that left the list is dropped (it cannot be touching: it is farther
apart than the skin).

Fixed capacity: `pair_capacity` pair slots and `cell_capacity` particles per
cell. A build that needs more sets `overflow` (sticky) and records what it
needed; the host grows the capacities and redoes the chunk (`jdem.simulate.engine`).
Empty slots hold the sentinel pair (N, N) and key N².

Two implementations of the candidate search give the same list: the JAX one (`"jax"`, the
definition), and on CPU a native kernel (`"native"`, `jdem/simulate/native/contact_search.cc`),
which scans each particle's neighbour cells in a cell list and writes its partners in key order,
without the JAX search's (K, N, cell_capacity) candidate arrays and global sort: it is about
3× faster on the 8,000-particle bed and needs memory only for the list it returns
(docs/performance.md). Under `vmap` it is one call for all members (the neighbour table is
broadcast to each). The native search ignores `cell_capacity` (it has no per-cell buffer) but
reports the same `needed_per_cell`, so a list grows the same way with either.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
from jax import Array

from jdem.contact.history import ContactHistory
from jdem.pytree import pytree_dataclass, replace
from jdem.safe_math import safe_norm
from jdem.simulate.cells import half_neighbours, symmetric_neighbours
from jdem.simulate.native_library import (
    SPACE_KINDS,
    ContactImplementation,
    check_implementation,
    kernel_targets,
    space_operand,
)
from jdem.simulate.space import Space


@dataclasses.dataclass(frozen=True)
class ContactListSpec:
    """Static sizes of the contact list (changing them recompiles).

    Attributes:
        skin_m: extra distance beyond touching within which pairs are candidates (m).
        max_radius_m: largest particle radius (m); the cell size is 2 a_max + skin.
        pair_capacity: number of pair slots.
        cell_capacity: maximal particles per cell.
    """

    skin_m: float
    max_radius_m: float
    pair_capacity: int
    cell_capacity: int

    @property
    def cutoff_m(self) -> float:
        return 2.0 * self.max_radius_m + self.skin_m

    def grown(self, needed_pairs: int, needed_per_cell: int, factor: float = 1.5) -> "ContactListSpec":
        """Capacities large enough for what a build needed, with a margin (a compacting bed needs more soon)."""
        pairs = self.pair_capacity if needed_pairs <= self.pair_capacity else int(math.ceil(needed_pairs * factor))
        cells = self.cell_capacity if needed_per_cell <= self.cell_capacity else int(math.ceil(needed_per_cell * factor))
        return dataclasses.replace(self, pair_capacity=pairs, cell_capacity=cells)

    def growth_since(self, before: "ContactListSpec") -> str:
        """What grew from `before` to these capacities, for a log line ("" if nothing did)."""
        grown = []
        if self.pair_capacity != before.pair_capacity:
            grown.append(f"{before.pair_capacity:,} -> {self.pair_capacity:,} pair slots")
        if self.cell_capacity != before.cell_capacity:
            grown.append(f"{before.cell_capacity} -> {self.cell_capacity} particles per cell")
        return ", ".join(grown)


@pytree_dataclass
class ContactList:
    """Candidate pairs and their contact history. C = pair capacity, N = particles.

    Attributes:
        pairs: (C, 2) int32, i < j, sorted by key; sentinel (N, N) in empty slots.
        keys: (C,) int64, i·N + j, ascending; N² in empty slots.
        history: `ContactHistory` with shapes (C,) and (C, 3), zero where not touching.
        reference_position_m: (N, 3) positions at the last build (m).
        needed_pairs: () int32, most candidates any build found since the last growth (may exceed C).
        needed_per_cell: () int32, largest cell occupancy any build found since the last growth.
        overflow: () bool, True if any build since the flag was cleared overflowed.
        rebuilds: () int32, number of builds.
    """

    pairs: Array
    keys: Array
    history: ContactHistory
    reference_position_m: Array
    needed_pairs: Array
    needed_per_cell: Array
    overflow: Array
    rebuilds: Array

    @property
    def valid(self) -> Array:
        """(C,) bool, slots that hold a pair."""
        return self.pairs[:, 0] < self.reference_position_m.shape[0]


def find_candidates(
    space: Space,
    spec: ContactListSpec,
    position_m: Array,
    radius_m: Array,
    fixed: Array,
    implementation: ContactImplementation = "native",
) -> tuple[Array, Array, Array, Array]:
    """All candidate pairs, sorted by key in `spec.pair_capacity` slots: the native search on CPU
    where it can be had (`implementation="native"`, see the module doc), else `reference_candidates`.

    Returns (pairs (C, 2) int32, keys (C,) int64, needed_pairs () int32, needed_per_cell () int32).
    """
    check_implementation(implementation)
    targets = kernel_targets() if implementation == "native" and type(space) in SPACE_KINDS else None
    if targets is None:
        return reference_candidates(space, spec, position_m, radius_m, fixed)
    position_m, radius_m = jax.lax.stop_gradient(position_m), jax.lax.stop_gradient(radius_m)
    native = functools.partial(_native_candidates, targets.search, space, spec)
    reference = functools.partial(reference_candidates, space, spec)
    return jax.lax.platform_dependent(position_m, radius_m, fixed, cpu=native, default=reference)


def _native_candidates(
    target: str, space: Space, spec: ContactListSpec, position_m: Array, radius_m: Array, fixed: Array
) -> tuple[Array, Array, Array, Array]:
    capacity = spec.pair_capacity
    grid = space.cell_grid(spec.cutoff_m)
    result_shapes = (
        jax.ShapeDtypeStruct((capacity, 2), jnp.int32),
        jax.ShapeDtypeStruct((capacity,), jnp.int64),
        jax.ShapeDtypeStruct((), jnp.int32),
        jax.ShapeDtypeStruct((), jnp.int32),
    )
    call = jax.ffi.ffi_call(target, result_shapes, vmap_method="broadcast_all")
    return call(
        space_operand(space, position_m.dtype),
        position_m,
        radius_m.astype(position_m.dtype),
        fixed.astype(bool),
        grid.cell_of(position_m).astype(jnp.int32),
        jnp.asarray(symmetric_neighbours(grid)),
        space_kind=SPACE_KINDS[type(space)],
        skin_m=float(spec.skin_m),
    )


def reference_candidates(
    space: Space, spec: ContactListSpec, position_m: Array, radius_m: Array, fixed: Array
) -> tuple[Array, Array, Array, Array]:
    """All candidate pairs, compacted into `spec.pair_capacity` slots and sorted by key (JAX).

    Each particle tests the particles of the cells in its cell's row of the half-shell table
    (`jdem.simulate.cells.half_neighbours`; in its own cell only those of higher index), so every
    pair is tested once. The candidates are compacted by a cumulative sum (`lax.associative_scan`) of the test mask and a
    scatter of their keys min·N + max to their ranks (those beyond the capacity are dropped and
    counted in `needed_pairs`), then sorted.

    Returns (pairs (C, 2) int32, keys (C,) int64, needed_pairs () int32, needed_per_cell () int32).
    """
    count = position_m.shape[0]
    grid = space.cell_grid(spec.cutoff_m)
    cell_id = grid.cell_of(position_m)
    order = jnp.argsort(cell_id)
    sorted_ids = cell_id[order]
    cell_range = jnp.arange(grid.num_cells + 1)  # the last cell is the always-empty padding cell
    cell_start = jnp.searchsorted(sorted_ids, cell_range, side="left")
    cell_count = jnp.searchsorted(sorted_ids, cell_range, side="right") - cell_start
    neighbour_cells = jnp.asarray(half_neighbours(grid))[cell_id]  # (N, K')
    slot = jnp.arange(spec.cell_capacity)
    particle = jnp.arange(count)

    def candidates_through(neighbour_id: Array) -> tuple[Array, Array]:
        start, occupancy = cell_start[neighbour_id], cell_count[neighbour_id]
        other = order[jnp.clip(start[:, None] + slot[None, :], 0, count - 1)]  # (N, M)
        image, _ = space.image(position_m[:, None, :], position_m[other])
        distance = safe_norm(position_m[:, None, :] - image)
        is_candidate = (
            (slot[None, :] < occupancy[:, None])
            & ((neighbour_id != cell_id)[:, None] | (other > particle[:, None]))  # own cell: i < j
            & ~(fixed[:, None] & fixed[other])
            & (distance < radius_m[:, None] + radius_m[other] + spec.skin_m)
        )
        return is_candidate, other

    is_candidate, other = jax.lax.map(candidates_through, neighbour_cells.T)  # (K', N, M)
    is_candidate = is_candidate.ravel()
    rank = jax.lax.associative_scan(jnp.add, is_candidate.astype(jnp.int32)) - 1  # 3x faster than cumsum on CPU
    needed_pairs = rank[-1] + 1
    first = jnp.broadcast_to(particle[None, :, None], other.shape).ravel().astype(jnp.int64)
    second = other.ravel().astype(jnp.int64)
    candidate_keys = jnp.minimum(first, second) * count + jnp.maximum(first, second)
    sentinel_key = jnp.int64(count) * count
    target = jnp.where(is_candidate, rank, spec.pair_capacity)  # out of range: dropped
    keys = jnp.full((spec.pair_capacity,), sentinel_key).at[target].set(candidate_keys, mode="drop")
    keys = jnp.sort(keys)
    pairs = jnp.stack([keys // count, keys % count], axis=-1).astype(jnp.int32)
    pairs = jnp.where((keys == sentinel_key)[:, None], count, pairs)
    return pairs, keys, needed_pairs, jnp.max(cell_count).astype(jnp.int32)


def rekey(history: ContactHistory, old_keys: Array, new_keys: Array) -> ContactHistory:
    """History for `new_keys` taken from the slots of equal `old_keys` (both sorted), zero for new pairs."""
    index = jnp.clip(jnp.searchsorted(old_keys, new_keys), 0, old_keys.shape[0] - 1)
    persists = old_keys[index] == new_keys
    return ContactHistory(
        max_overlap_m=jnp.where(persists, history.max_overlap_m[index], 0.0),
        tangential_spring_m=jnp.where(persists[:, None], history.tangential_spring_m[index], 0.0),
    )


def build(
    space: Space,
    spec: ContactListSpec,
    position_m: Array,
    radius_m: Array,
    fixed: Array,
    previous: ContactList | None = None,
    implementation: ContactImplementation = "native",
) -> ContactList:
    """A new contact list at `position_m`, with the history of `previous` re-keyed onto it
    (`implementation`: the candidate search's, see `find_candidates`)."""
    pairs, keys, needed_pairs, needed_per_cell = find_candidates(space, spec, position_m, radius_m, fixed, implementation)
    overflow = (needed_pairs > spec.pair_capacity) | (needed_per_cell > spec.cell_capacity)
    if previous is None:
        history = ContactHistory.zeros((spec.pair_capacity,), position_m.dtype)
        rebuilds = jnp.int32(1)
    else:
        history = rekey(previous.history, previous.keys, keys)
        overflow = overflow | previous.overflow
        needed_pairs = jnp.maximum(needed_pairs, previous.needed_pairs)
        needed_per_cell = jnp.maximum(needed_per_cell, previous.needed_per_cell)
        rebuilds = previous.rebuilds + 1
    return ContactList(
        pairs=pairs,
        keys=keys,
        history=history,
        reference_position_m=position_m,
        needed_pairs=needed_pairs,
        needed_per_cell=needed_per_cell,
        overflow=overflow,
        rebuilds=rebuilds,
    )


def needs_rebuild(contacts: ContactList, position_m: Array, skin_m: float) -> Array:
    """True if some particle moved more than skin/2 since the last build.

    In a periodic box a wrap counts as a move. A periodic sector turns the reference positions with the
    particles that cross its seam (`jdem.simulate.engine._wrap`), so there a crossing is not one: in a ring
    cell the rotating layers cross it all the time, and that alone rebuilt the list every few hundred steps.
    """
    moved = safe_norm(position_m - contacts.reference_position_m)
    return jnp.max(moved) > 0.5 * skin_m


def maybe_rebuild(
    space: Space,
    spec: ContactListSpec,
    contacts: ContactList,
    position_m: Array,
    radius_m: Array,
    fixed: Array,
    batch_axis_name: str | tuple[str, ...] | None = None,
    implementation: ContactImplementation = "native",
) -> ContactList:
    """Rebuild (under `lax.cond`) if the skin is used up, else return `contacts` unchanged
    (`implementation`: the candidate search's, see `find_candidates`).

    Under `jax.vmap(..., axis_name=batch_axis_name)` the decision is taken for the whole batch
    (every member rebuilds when any needs to): a per-member predicate would turn the `cond` into a
    `select` that builds the list at every step.
    """
    needed = needs_rebuild(contacts, position_m, spec.skin_m)
    if batch_axis_name is not None:
        needed = jax.lax.psum(needed.astype(jnp.int32), batch_axis_name) > 0
    return jax.lax.cond(
        needed,
        lambda: build(space, spec, position_m, radius_m, fixed, contacts, implementation),
        lambda: contacts,
    )


def clear_overflow(contacts: ContactList) -> ContactList:
    """The list with its overflow flag and recorded needs reset (after a growth)."""
    zero = jnp.zeros((), jnp.int32)
    return replace(contacts, overflow=jnp.zeros((), bool), needed_pairs=zero, needed_per_cell=zero)
