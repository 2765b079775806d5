"""The contact list (`jdem.simulate.contact_list`): candidates, history re-keying, overflow, and the
trajectories of runs that rebuild every step or grow their capacities mid-run (issue 3).

Unit tests compare the cell-list candidates with brute-force candidate sets
(all pairs i < j, not both fixed, whose nearest images are closer than
a_i + a_j + skin) in each space, and check `rekey` and the overflow flags.

The trajectory test runs one compacting bed (100 spheres, box periodic in x
and y on a bottom wall, gravity, the paper's Luding law, 1,000 steps) with a
contact list that never overflows, and three more ways:

- a skin of 1e-12 m, so the list is rebuilt (and the history re-keyed) every
  step: bit for bit the same trajectory;
- capacities too small for the initial state: the first `run_chunk` grows them
  and re-initializes (the initial force evaluation had missed pairs), which
  lands on the plain run's capacities: bit for bit the same trajectory;
- capacities that fit the first chunk but not the run: a later chunk
  overflows, is restored, grown and redone. The trajectory equals the plain
  run's to round-off, not bitwise: XLA compiles the per-slot arithmetic
  differently for different buffer lengths (measured: |x_i − x_j| can differ in
  the last bit), and the overlap δ = a_i + a_j − |x_i − x_j| magnifies one ulp
  of |x| (~4e-19 m) to ~1e-12 of δ. Measured differences are ~5e-17 m (5e-15
  of the box width) after 1,000 steps; a dropped contact or a lost history
  would be ~1e-3 of δ, so the tolerance (1e-12 of the box width) separates
  them by many orders of magnitude.
"""

from __future__ import annotations

import dataclasses
import math
import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from engine_helpers import (
    GRAVITY_M_PER_S2,
    LawParameters,
    Scene,
    contact_history_dict,
    history_errors,
    make_scene,
    polydisperse_radii_m,
    random_packing_m,
    random_velocities,
    run_chunks,
    touching_pair_history,
)
from jdem.contact.history import ContactHistory
from jdem.simulate.cells import RegularGrid, SectorGrid, half_neighbours, symmetric_neighbours
from jdem.simulate.contact_list import ContactListSpec, build, find_candidates, reference_candidates, rekey
from jdem.errors import ConfigError
from jdem.simulate.engine import System, grow_until_fits
from jdem.simulate.space import FreeSpace, PeriodicBox, PeriodicSector, rotation_about_z
from jdem.simulate.walls import PlaneWall

# ---------------------------------------------------------------------------------------------
# candidates against brute force

SKIN_M = 4e-4  # large, so that many non-touching pairs are candidates
_build = jax.jit(build, static_argnums=(0, 1), static_argnames=("implementation",))  # compiles faster than op by op
IMPLEMENTATIONS = ["native", "jax"]  # the native candidate search (CPU kernel) and the JAX one


def _brute_force_candidates(separation: np.ndarray, radius: np.ndarray, fixed: np.ndarray, skin_m: float) -> set:
    """Pairs (i, j), i < j, not both fixed, with |separation[i, j]| < a_i + a_j + skin."""
    distance = np.sqrt(np.sum(separation**2, axis=-1))
    close = distance < radius[:, None] + radius[None, :] + skin_m
    allowed = np.triu(np.ones(close.shape, bool), k=1) & ~(fixed[:, None] & fixed[None, :])
    return {(int(i), int(j)) for i, j in zip(*np.nonzero(close & allowed))}


def _box_separations(position: np.ndarray, size: np.ndarray, periodic: np.ndarray) -> np.ndarray:
    separation = position[:, None, :] - position[None, :, :]
    return separation - np.where(periodic, size * np.round(separation / size), 0.0)


def _sector_separations(position: np.ndarray, angle_rad: float) -> np.ndarray:
    """The shortest of x_i − R(k Φ) x_j over k = −1, 0, 1."""
    images = [np.asarray(rotation_about_z(jnp.asarray(position), k * angle_rad)) for k in (-1, 0, 1)]
    separations = np.stack([position[:, None, :] - image[None, :, :] for image in images])
    shortest = np.argmin(np.sum(separations**2, axis=-1), axis=0)
    return np.take_along_axis(separations, shortest[None, :, :, None], axis=0)[0]


def _listed_pairs(space, position: np.ndarray, radius: np.ndarray, fixed: np.ndarray, implementation: str):
    """A contact list built with skin SKIN_M and ample capacities, and the set of its pairs."""
    spec = ContactListSpec(SKIN_M, float(radius.max()), pair_capacity=4000, cell_capacity=64)
    contacts = _build(
        space, spec, jnp.asarray(position), jnp.asarray(radius), jnp.asarray(fixed), implementation=implementation
    )
    return contacts, {(int(i), int(j)) for i, j in np.asarray(contacts.pairs)[np.asarray(contacts.valid)]}


def _random_particles(count: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Radii (spec §1) and a `fixed` mask with every fifth particle fixed."""
    radius = polydisperse_radii_m(count, seed)
    return radius, np.arange(count) % 5 == 0


def _sector_positions(count: int, angle_rad: float, seed: int) -> np.ndarray:
    """Random points 20-30 mm from the axis, 0 ≤ φ < Φ (a sixth within 2° of each seam), |z| < 4 mm."""
    rng = np.random.default_rng(seed)
    radius = rng.uniform(20e-3, 30e-3, count)
    phi = rng.uniform(0.0, angle_rad, count)
    near_seam = count // 6
    phi[:near_seam] = rng.uniform(0.0, math.radians(2.0), near_seam)
    phi[near_seam : 2 * near_seam] = angle_rad - rng.uniform(1e-6, math.radians(2.0), near_seam)
    return np.stack([radius * np.cos(phi), radius * np.sin(phi), rng.uniform(-4e-3, 4e-3, count)], axis=-1)


def _assert_well_formed(contacts, count: int, expected: set) -> None:
    """Pairs sorted by key i·N + j with i < j, sentinels (N, N) / N² after them, needed_pairs counted."""
    pairs, keys, valid = np.asarray(contacts.pairs), np.asarray(contacts.keys), np.asarray(contacts.valid)
    assert np.all(np.diff(keys) >= 0)
    assert np.all(keys[valid] == pairs[valid, 0].astype(np.int64) * count + pairs[valid, 1])
    assert np.all(pairs[valid, 0] < pairs[valid, 1])
    assert np.all(pairs[~valid] == count) and np.all(keys[~valid] == count * count)
    assert int(contacts.needed_pairs) == len(expected)
    assert not bool(contacts.overflow)


@pytest.mark.parametrize("implementation", IMPLEMENTATIONS)
def test_free_space_candidates_equal_brute_force(implementation: str) -> None:
    """FreeSpace, with 70 % of the particles outside the grid bounds along some axis (binned into edge cells)."""
    radius, fixed = _random_particles(150, seed=11)
    position = np.random.default_rng(12).uniform(-3e-3, 15e-3, (150, 3))
    space = FreeSpace((0.0, 0.0, 0.0), (12e-3, 12e-3, 12e-3))
    contacts, listed = _listed_pairs(space, position, radius, fixed, implementation)
    expected = _brute_force_candidates(_box_separations(position, np.ones(3), np.zeros(3, bool)), radius, fixed, SKIN_M)
    assert len(expected) > 100
    assert listed == expected
    _assert_well_formed(contacts, 150, expected)


@pytest.mark.parametrize("implementation", IMPLEMENTATIONS)
@pytest.mark.parametrize("periodic", [(True, True, True), (True, False, True), (False, True, False)])
def test_periodic_box_candidates_equal_brute_force(periodic: tuple[bool, bool, bool], implementation: str) -> None:
    """PeriodicBox periodic along all or some axes (minimum image there), with a lower corner ≠ 0."""
    radius, fixed = _random_particles(150, seed=13)
    lower, size = np.array([-2e-3, 1e-3, 0.5e-3]), np.array([10.5e-3, 12e-3, 11e-3])
    position = lower + np.random.default_rng(14).uniform(0.0, 1.0, (150, 3)) * size
    space = PeriodicBox(tuple(lower), tuple(lower + size), periodic)
    contacts, listed = _listed_pairs(space, position, radius, fixed, implementation)
    expected = _brute_force_candidates(_box_separations(position, size, np.asarray(periodic)), radius, fixed, SKIN_M)
    across = [(i, j) for i, j in expected if np.any(np.abs(position[i] - position[j]) > 0.5 * size)]
    assert len(expected) > 100 and len(across) > 5  # pairs through the periodic boundaries
    assert listed == expected
    _assert_well_formed(contacts, 150, expected)


@pytest.mark.parametrize("implementation", IMPLEMENTATIONS)
def test_periodic_sector_candidates_equal_brute_force(implementation: str) -> None:
    """PeriodicSector (Φ = 30°): pairs across the seam φ = 0 / φ = Φ are found through the rotated image."""
    angle = math.radians(30.0)
    radius, fixed = _random_particles(150, seed=15)
    position = _sector_positions(150, angle, seed=16)
    space = PeriodicSector(angle, 15e-3, 35e-3, -5e-3, 5e-3)
    contacts, listed = _listed_pairs(space, position, radius, fixed, implementation)
    expected = _brute_force_candidates(_sector_separations(position, angle), radius, fixed, SKIN_M)
    phi = np.arctan2(position[:, 1], position[:, 0])
    across = [(i, j) for i, j in expected if abs(phi[i] - phi[j]) > 0.5 * angle]
    assert len(expected) > 100 and len(across) > 5
    assert listed == expected
    _assert_well_formed(contacts, 150, expected)


# ---------------------------------------------------------------------------------------------
# re-keying


def _history(max_overlap: list[float], springs: list[list[float]]) -> ContactHistory:
    return ContactHistory(jnp.asarray(max_overlap, jnp.float64), jnp.asarray(springs, jnp.float64))


def test_rekey_keeps_persisting_zeroes_new_and_drops_old() -> None:
    """Old keys (2, 5, 9, 14, sentinel) → new keys (5, 7, 14, 20, sentinel): 5 and 14 keep their history bit for bit."""
    sentinel = 100
    old_keys = jnp.asarray([2, 5, 9, 14, sentinel], jnp.int64)
    old = _history(
        [1.0e-5, 2.0e-5 / 3.0, 3.0e-5, math.pi * 1e-6, 0.0],
        [[1e-6, 0, 0], [0, math.e * 1e-7, 1e-8], [0, 0, 3e-6], [1 / 3 * 1e-6, -2e-7, 0], [0, 0, 0]],
    )
    new_keys = jnp.asarray([5, 7, 14, 20, sentinel], jnp.int64)
    new = rekey(old, old_keys, new_keys)
    max_overlap, spring = np.asarray(new.max_overlap_m), np.asarray(new.tangential_spring_m)
    old_max, old_spring = np.asarray(old.max_overlap_m), np.asarray(old.tangential_spring_m)
    assert max_overlap[0] == old_max[1] and np.array_equal(spring[0], old_spring[1])  # key 5 persists
    assert max_overlap[2] == old_max[3] and np.array_equal(spring[2], old_spring[3])  # key 14 persists
    for slot in (1, 3, 4):  # 7 and 20 are new, the sentinel slot is empty
        assert max_overlap[slot] == 0.0 and np.all(spring[slot] == 0.0)
    assert not np.isin(old_max[[0, 2]], max_overlap).any()  # keys 2 and 9 are dropped


def test_rebuild_rekeys_the_history_of_a_contact_list() -> None:
    """A rebuild after a move keeps the history of pairs still listed and starts new pairs at zero.

    Every slot of the first list gets a distinct history; after shifting half the particles
    the rebuilt list must hold, for each pair, exactly the value the pair had (or zero).
    """
    count = 80
    radius, fixed = polydisperse_radii_m(count, seed=17), np.zeros(count, bool)
    position = np.random.default_rng(18).uniform(0.0, 10.5e-3, (count, 3))
    space = PeriodicBox((0.0, 0.0, 0.0), (10.5e-3, 10.5e-3, 10.5e-3))
    spec = ContactListSpec(SKIN_M, float(radius.max()), 1000, 32)
    first = _build(space, spec, jnp.asarray(position), jnp.asarray(radius), jnp.asarray(fixed))
    slots = np.arange(spec.pair_capacity)
    valid = np.asarray(first.valid)
    history = _history(np.where(valid, 1e-6 * (1.0 + slots), 0.0), np.where(valid[:, None], 1e-7 * (slots[:, None] + [0.1, 0.2, 0.3]), 0.0))
    first = dataclasses.replace(first, history=history)
    before = contact_history_dict(first)
    moved = position.copy()
    moved[::2] += np.random.default_rng(19).normal(0.0, 4e-4, (count // 2, 3))
    second = _build(space, spec, jnp.asarray(moved), jnp.asarray(radius), jnp.asarray(fixed), first)
    after_pairs = {(int(i), int(j)) for i, j in np.asarray(second.pairs)[np.asarray(second.valid)]}
    after = contact_history_dict(second)
    persisting, new = after_pairs & set(before), after_pairs - set(before)
    assert len(persisting) > 50 and len(new) > 10 and len(set(before) - after_pairs) > 10
    assert set(after) == persisting  # new pairs carry no history, dropped pairs are gone
    for pair in persisting:
        assert after[pair][0] == before[pair][0] and np.array_equal(after[pair][1], before[pair][1])
    assert int(second.rebuilds) == int(first.rebuilds) + 1


# ---------------------------------------------------------------------------------------------
# overflow and grid errors


def _crowded_box() -> tuple[PeriodicBox, np.ndarray, np.ndarray]:
    radius = polydisperse_radii_m(100, seed=21)
    position = np.random.default_rng(22).uniform(0.0, 10.5e-3, (100, 3))
    return PeriodicBox((0.0, 0.0, 0.0), (10.5e-3, 10.5e-3, 10.5e-3)), position, radius


@pytest.mark.parametrize("implementation", IMPLEMENTATIONS)
@pytest.mark.parametrize(
    "pair_capacity, cell_capacity, overflows",
    [(1000, 32, False), (40, 32, True), (1000, 2, True)],
    ids=["ample", "too-few-pair-slots", "too-few-cell-slots"],
)
def test_overflow_flag_and_needs(pair_capacity: int, cell_capacity: int, overflows: bool, implementation: str) -> None:
    """A build that needs more pair or cell slots than it has sets `overflow` and records what it needed
    (the native search has no per-cell buffer, but reports the same need and so the same overflow)."""
    space, position, radius = _crowded_box()
    args = (jnp.asarray(position), jnp.asarray(radius), jnp.zeros(100, bool))
    ample = _build(space, ContactListSpec(SKIN_M, float(radius.max()), 1000, 32), *args, implementation=implementation)
    contacts = _build(
        space, ContactListSpec(SKIN_M, float(radius.max()), pair_capacity, cell_capacity), *args,
        implementation=implementation,
    )
    assert bool(contacts.overflow) == overflows
    assert int(contacts.needed_per_cell) == int(ample.needed_per_cell) > 2
    if cell_capacity >= int(ample.needed_per_cell):  # all cells seen: every candidate counted
        assert int(contacts.needed_pairs) == int(ample.needed_pairs) > 40
    listed = {tuple(pair) for pair in np.asarray(contacts.pairs)[np.asarray(contacts.valid)].tolist()}
    assert listed <= {tuple(pair) for pair in np.asarray(ample.pairs)[np.asarray(ample.valid)].tolist()}
    # the flag is sticky across rebuilds until cleared
    rebuilt = _build(
        space, ContactListSpec(SKIN_M, float(radius.max()), 1000, 32), *args, contacts, implementation=implementation
    )
    assert bool(rebuilt.overflow) == overflows


def test_grow_until_fits_grows_to_the_largest_need_of_a_batch_until_the_rebuild_fits() -> None:
    """`jdem.simulate.engine.grow_until_fits` (the one growth loop of `run_chunk`, `initialize`'s regrowth, the
    run driver and the batch runner) with a stand-in rebuild that reports batched needs."""
    spec = ContactListSpec(SKIN_M, 1e-3, pair_capacity=20, cell_capacity=4)
    system = System(FreeSpace((0.0, 0.0, 0.0), (1e-2, 1e-2, 1e-2)), (), (0.0, 0.0, 0.0), 1e-6, spec)

    def needs(overflow, pairs, cells):
        return types.SimpleNamespace(overflow=np.array(overflow), needed_pairs=np.array(pairs), needed_per_cell=np.array(cells))

    reports = iter([needs([False, True], [40, 50], [3, 4]), needs([False, False], [50, 50], [5, 6])])
    asked = []

    def rebuild(system):
        asked.append((system.contact_list.pair_capacity, system.contact_list.cell_capacity))
        return next(reports)

    chunk_needs = needs([False, True], [10, 30], [3, 2])  # an overflowed chunk of two members
    grown, last = grow_until_fits(system, rebuild, needs=chunk_needs)
    # 30 > 20 pairs: 45; then the rebuild needs 50 > 45: 75; the cells (at most 4) always fitted
    assert asked == [(45, 4), (75, 4)] and grown.contact_list == dataclasses.replace(spec, pair_capacity=75)
    assert last.needed_pairs.tolist() == [50, 50] and grown.space == system.space
    # without needs, the rebuild is tried at the given capacities first (and kept if it fits)
    fits = needs(False, 5, 1)
    assert grow_until_fits(system, lambda s: fits) == (system, fits)
    # what the logs say about a growth (jdem.runs.driver.log_growth)
    assert grown.contact_list.growth_since(spec) == "20 -> 75 pair slots"
    assert dataclasses.replace(spec, pair_capacity=2000, cell_capacity=6).growth_since(spec) == "20 -> 2,000 pair slots, 4 -> 6 particles per cell"
    assert spec.growth_since(spec) == ""
    with pytest.raises(ValueError, match="nothing to grow"):
        grow_until_fits(system, rebuild, needs=fits)


@pytest.mark.parametrize(
    "space",
    [
        PeriodicBox((0.0, 0.0, 0.0), (8e-3, 20e-3, 20e-3), (True, True, True)),  # 8 mm < 3 × 3.33 mm
        PeriodicBox((0.0, 0.0, 0.0), (20e-3, 6e-3, 20e-3), (False, True, False)),
        PeriodicSector(math.radians(8.0), 30e-3, 60e-3, 0.0, 10e-3),  # arc 4.2 mm at the inner radius < 2 cutoffs
    ],
    ids=["box-x", "box-y-only", "sector-angle"],
)
def test_periodic_axis_with_fewer_than_three_cells_raises(space) -> None:
    """A periodic box axis shorter than 3 cutoffs, or a sector whose arc at the inner radius is shorter than
    2 cutoffs (a pair could meet through two images), is a ConfigError."""
    spec = ContactListSpec(SKIN_M, 1.4667e-3, 100, 8)  # cutoff 3.33 mm
    with pytest.raises(ConfigError):
        build(space, spec, jnp.full((4, 3), 5e-3).at[:, 0].set(40e-3), jnp.full(4, 1e-3), jnp.zeros(4, bool))


@pytest.mark.parametrize("implementation", IMPLEMENTATIONS)
def test_non_periodic_axis_may_have_fewer_than_three_cells(implementation: str) -> None:
    """A thin non-periodic extent is fine (no wrap-around, no double listing)."""
    space = PeriodicBox((0.0, 0.0, 0.0), (12e-3, 12e-3, 4e-3), (True, True, False))
    radius = np.full(3, 1e-3)
    position = np.array([[1e-3, 1e-3, 1e-3], [2.9e-3, 1e-3, 1e-3], [11.5e-3, 1e-3, 1e-3]])
    contacts, listed = _listed_pairs(space, position, radius, np.zeros(3, bool), implementation)
    assert listed == {(0, 1), (0, 2)}


@pytest.mark.parametrize("dtype", [jnp.float64, jnp.float32])
def test_native_search_gives_the_jax_search_list_in_both_precisions_and_under_vmap(dtype) -> None:
    """The native candidate search (`find_candidates(..., "native")`) against the JAX one
    (`reference_candidates`): the same pairs, keys and needs, bit for bit, in a periodic sector and a
    periodic box, in float64 and float32, for one member and for a vmapped batch of two (one kernel call),
    and with a capacity too small (the same need; the first pairs in key order written)."""
    angle = math.radians(30.0)
    radius, fixed = _random_particles(150, seed=31)
    cases = [
        (PeriodicSector(angle, 15e-3, 35e-3, -5e-3, 5e-3), _sector_positions(150, angle, seed=32),
         _sector_positions(150, angle, seed=33)),
        (PeriodicBox((0.0, 0.0, 0.0), (10.5e-3, 12e-3, 11e-3), (True, True, False)),
         np.random.default_rng(34).uniform(0.0, 10.5e-3, (150, 3)), np.random.default_rng(35).uniform(0.0, 10.5e-3, (150, 3))),
    ]
    args = (jnp.asarray(radius, dtype), jnp.asarray(fixed))
    for space, first, second in cases:
        positions = jnp.stack([jnp.asarray(first, dtype), jnp.asarray(second, dtype)])
        full_spec = ContactListSpec(SKIN_M, float(radius.max()), 4000, cell_capacity=64)
        # the reference batch only: a vmapped JAX program is, member by member, the program of one member
        full = [np.asarray(a) for a in jax.jit(jax.vmap(lambda x: reference_candidates(space, full_spec, x, *args)))(positions)]
        assert np.all(full[2] > 100)
        for capacity in (4000, 60):
            spec = dataclasses.replace(full_spec, pair_capacity=capacity)
            native = jax.jit(lambda x: find_candidates(space, spec, x, *args, "native"))
            for got, member in [(native(positions[0]), 0), (jax.vmap(native)(positions), slice(None))]:
                got_pairs, got_keys, got_needed, got_per_cell = (np.asarray(a) for a in got)
                want_pairs, want_keys, want_needed, want_per_cell = (a[member] for a in full)
                np.testing.assert_array_equal(got_needed, want_needed)  # the need does not depend on the capacity
                np.testing.assert_array_equal(got_per_cell, want_per_cell)
                if capacity == 4000:
                    np.testing.assert_array_equal(got_pairs, want_pairs)
                    np.testing.assert_array_equal(got_keys, want_keys)
                else:  # overflowed: the native search keeps the first `capacity` keys of the full list
                    np.testing.assert_array_equal(got_keys.reshape(-1, capacity), np.reshape(want_keys, (-1, 4000))[:, :capacity])


@pytest.mark.parametrize("grid", [
    RegularGrid((0.0, 0.0, 0.0), (1.0, 1.0, 1.0), (4, 3, 5), (True, False, True)),
    SectorGrid.covering(15e-3, 35e-3, math.radians(30.0), -5e-3, 5e-3, 3.3e-3),
], ids=["regular", "sector"])
def test_symmetric_table_is_the_relation_the_half_table_splits(grid) -> None:
    """`symmetric_neighbours`: c' is in the row of c iff c is in the row of c', each once; and the related
    pairs of cells are exactly those the half-shell table lists (the native and JAX searches test the same pairs)."""
    table, half = symmetric_neighbours(grid), half_neighbours(grid)
    related = {(c, int(o)) for c, row in enumerate(table) for o in row if o < grid.num_cells}
    assert all((o, c) in related for c, o in related)
    assert all(len(set(row[row < grid.num_cells])) == int(np.sum(row < grid.num_cells)) for row in table)
    from_half = {pair for c, row in enumerate(half) for o in row if o < grid.num_cells for pair in ((c, int(o)), (int(o), c))}
    assert related == from_half


# ---------------------------------------------------------------------------------------------
# trajectories with rebuilds every step and with capacity growth

BED_COUNT = 100
BED_WIDTH_M = 10e-3
BED_HEIGHT_M = 14e-3
COMPACTION_RATE_PER_S = 25.0  # initial v_z = −25/s · z: the bed is squeezed onto the wall
STEPS_PER_CHUNK = 250
NUM_CHUNKS = 4
ROUND_OFF_TOLERANCE = 1e-12  # |Δx| / box width, |Δv| / max |v|


@dataclasses.dataclass(frozen=True)
class Run:
    """A run's final state and, per chunk, the list sizes and needs.

    Attributes:
        state: the state after the last chunk.
        log: per chunk (pair capacity, cell capacity, rebuilds so far).
        needs_after_chunk: per chunk (needed pairs, needed per cell), maxima since the last growth.
    """

    state: object
    log: list[tuple[int, int, int]]
    needs_after_chunk: list[tuple[int, int]]


def _bed_scene(**list_sizes) -> Scene:
    """The compacting bed; keyword arguments go to `make_scene` (skin and capacities)."""
    radius = polydisperse_radii_m(BED_COUNT, seed=7)
    position = random_packing_m(radius, (0.0, 0.0, 0.0), (BED_WIDTH_M, BED_WIDTH_M, BED_HEIGHT_M), (True, True, False), seed=2)
    velocity, angular_velocity = random_velocities(BED_COUNT, 0.01, seed=3)
    velocity[:, 2] -= COMPACTION_RATE_PER_S * position[:, 2]
    space = PeriodicBox((0.0, 0.0, -1e-3), (BED_WIDTH_M, BED_WIDTH_M, BED_HEIGHT_M + 2e-3), (True, True, False))
    walls = (PlaneWall((0.0, 0.0, 0.0), (0.0, 0.0, 1.0)),)
    return make_scene(
        space, walls, GRAVITY_M_PER_S2, LawParameters.paper(), radius, position, velocity, angular_velocity, **list_sizes
    )


def _run(scene: Scene) -> Run:
    log, needs = [], []

    def record(system, state, network, diagnostics) -> None:
        log.append((system.contact_list.pair_capacity, system.contact_list.cell_capacity, int(diagnostics.rebuilds)))
        needs.append((int(diagnostics.needed_pairs), int(diagnostics.needed_per_cell)))

    _, state = run_chunks(scene, NUM_CHUNKS, STEPS_PER_CHUNK, record)
    return Run(state, log, needs)


def _assert_same_trajectory(run: Run, expected: Run, tolerance: float, what: str) -> None:
    """Positions (relative to the box width), velocities, spins (relative to their largest value) and history."""
    for name in ("position_m", "velocity_m_per_s", "angular_velocity_rad_per_s"):
        actual, wanted = np.asarray(getattr(run.state.motion, name)), np.asarray(getattr(expected.state.motion, name))
        scale = BED_WIDTH_M if name == "position_m" else np.max(np.abs(wanted))
        error = np.max(np.abs(actual - wanted)) / scale
        assert error <= tolerance, (what, name, error)
    actual_history, expected_history = touching_pair_history(run.state), touching_pair_history(expected.state)
    assert set(actual_history) == set(expected_history) and len(expected_history) > 50, what
    assert max(history_errors(actual_history, expected_history)) <= 1e3 * tolerance, (what, history_errors(actual_history, expected_history))


def test_rebuilds_and_capacity_growth_do_not_change_the_trajectory() -> None:
    """The bed four ways, 4 chunks of 250 steps each (one test, so the runs and compilations are shared):

    1. 8 pair slots and 1 slot per cell: `initialize`'s list overflows; the first `run_chunk` grows
       the capacities and re-initializes (this also sets the capacities of the plain run);
    2. the plain run: those capacities from the start, never overflowing (same system, same compiled
       chunk as 1.): 1. must equal it bit for bit;
    3. skin 1e-12 m: rebuilt and re-keyed at every step: bit for bit the plain run;
    4. capacities that fit the plain run's first chunk but not the run: a later chunk overflows, is
       grown and redone: the plain run to round-off (see the module docstring).
    """
    overflowing_scene = _bed_scene(pair_capacity=8, cell_capacity=1)
    assert bool(overflowing_scene.initial.contacts.overflow)
    overflowing = _run(overflowing_scene)
    pair_capacity, cell_capacity, _ = overflowing.log[0]
    assert pair_capacity > 8 and cell_capacity > 1  # grown before the first chunk ran

    plain = _run(_bed_scene(pair_capacity=pair_capacity, cell_capacity=cell_capacity))
    assert all(entry[:2] == (pair_capacity, cell_capacity) for entry in plain.log)  # never grew
    assert plain.log[-1][2] < 100  # the skin was not hit often
    _assert_same_trajectory(overflowing, plain, 0.0, "initial overflow")

    every_step = _run(_bed_scene(skin_m=1e-12, pair_capacity=pair_capacity, cell_capacity=cell_capacity))
    assert every_step.log[-1][2] == NUM_CHUNKS * STEPS_PER_CHUNK + 1  # the initial build and one per step
    _assert_same_trajectory(every_step, plain, 0.0, "rebuild every step")

    first_chunk_pairs, first_chunk_cells = plain.needs_after_chunk[0]
    mid_run = _run(_bed_scene(pair_capacity=first_chunk_pairs, cell_capacity=first_chunk_cells))
    assert mid_run.log[0][:2] == (first_chunk_pairs, first_chunk_cells)  # the first chunk fitted
    assert mid_run.log[-1][0] > first_chunk_pairs  # a later chunk overflowed and grew the list
    _assert_same_trajectory(mid_run, plain, ROUND_OFF_TOLERANCE, "overflow mid-run")


# ---------------------------------------------------------------------------------------------
# the half-shell table the search uses


def _unordered_neighbour_pairs(grid) -> set:
    table = grid.neighbours
    return {
        tuple(sorted((cell, int(other))))
        for cell, row in enumerate(table)
        for other in row[row < grid.num_cells]
        if other != cell
    }


@pytest.mark.parametrize(
    "grid",
    [
        RegularGrid.covering((0.0, 0.0, 0.0), (3.0, 4.0, 5.0), 1.0, (True, True, False)),  # 3 cells: periodic images
        RegularGrid.covering((0.0, 0.0, 0.0), (7.0, 2.0, 1.0), 1.0, (False, False, False)),
        SectorGrid.covering(0.02, 0.055, math.radians(30.0), 0.0, 0.02, 2.4e-3),
    ],
    ids=["periodic-3", "open", "sector"],
)
def test_half_shell_table_holds_each_neighbouring_cell_pair_once(grid) -> None:
    """Every cell in its own row, and every unordered pair of neighbouring cells in exactly one row; the rows
    hold about half of the full table's (so no particle pair is tested twice, none is missed)."""
    half = half_neighbours(grid)
    listed = [(cell, int(other)) for cell, row in enumerate(half) for other in row[row < grid.num_cells]]
    assert all(cell in set(row[row < grid.num_cells].tolist()) for cell, row in enumerate(half))
    pairs = [tuple(sorted(pair)) for pair in listed if pair[0] != pair[1]]
    assert len(pairs) == len(set(pairs))
    assert set(pairs) == _unordered_neighbour_pairs(grid)
    assert half.shape[1] <= grid.neighbours.shape[1] // 2 + 3
