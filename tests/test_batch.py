"""The batch runner `jdem.simulate.batch`: parameter sets under `jax.vmap` with the shared rebuild.

Three adhesion strengths (kc/k2 = 0, 1/10, 1/5) on one falling polydisperse bed. Each member of the batch
must follow its own single run (`run_chunk` with its law) to round-off: the batch rebuilds the contact list
whenever any member needs it, which changes only empty slots. The rebuilds must stay rare (a plain vmap of
the chunk turns the rebuild `cond` into a `select` that builds at every step). With capacities cut below
what the bed needs, the batch must grow them for all members (in `initialize_batch` and in a chunk, redone)
and still follow the single runs, which grow on their own.
"""

from __future__ import annotations

import dataclasses
import subprocess
import sys
import textwrap
from pathlib import Path

import jax
import numpy as np
import pytest

from engine_helpers import GRAVITY_M_PER_S2, LawParameters, make_scene, polydisperse_radii_m, random_packing_m
from jdem.errors import SimulationError
from jdem.pytree import replace
from jdem.simulate.batch import batch_size, initialize_batch, run_batch_chunk, stack, unstack
from jdem.simulate.engine import initialize, run_chunk
from jdem.simulate.space import PeriodicBox
from jdem.simulate.walls import PlaneWall

COUNT, WIDTH_M = 60, 10e-3
CHUNKS, STEPS = 2, 200
RATIOS = (0.0, 0.1, 0.2)


def falling_bed():
    """(scene, laws): a falling polydisperse bed of `COUNT` particles and the laws of `RATIOS`."""
    radius = polydisperse_radii_m(COUNT, seed=7)
    height = float(np.sum(4.0 / 3.0 * np.pi * radius**3)) / (WIDTH_M**2 * 0.4)
    position = random_packing_m(radius, (0.0,) * 3, (WIDTH_M, WIDTH_M, height), (True, True, False), seed=8)
    space = PeriodicBox((0.0, 0.0, -1e-3), (WIDTH_M, WIDTH_M, height + 1e-3), (True, True, False))
    wall = PlaneWall((0.0, 0.0, 0.0), (0.0, 0.0, 1.0))
    velocity = np.zeros_like(position)
    velocity[:, 2] = -0.2  # every particle moving: rebuilds happen within the run, and the bed compacts
    scene = make_scene(space, (wall,), GRAVITY_M_PER_S2, LawParameters.paper(0.0), radius, position, velocity)
    laws = [LawParameters.paper(ratio).jdem_law() for ratio in RATIOS]
    return scene, laws


@pytest.fixture(scope="module")
def bed():
    return falling_bed()


def _single_runs(system, laws, scene):
    """Each law's own run: `initialize` at `system`, then `run_chunk` (growing on its own) chunk by chunk."""
    finals = []
    for law in laws:
        single_system = system
        state = initialize(single_system, law, scene.particles, scene.position_m, scene.velocity_m_per_s)
        for _ in range(CHUNKS):
            single_system, state, _, diagnostics = run_chunk(single_system, state, law, scene.particles, STEPS)
        finals.append((single_system, state, diagnostics))
    return finals


def _run_batch(system, laws, scene):
    start = initialize_batch(system, laws, scene.particles, scene.position_m, scene.velocity_m_per_s)
    system, state, growths = start.system, start.state, []
    stacked_laws = stack(laws)
    for _ in range(CHUNKS):
        result = run_batch_chunk(system, state, stacked_laws, scene.particles, STEPS)
        system, state = result.system, result.state
        growths.append(result.growths)
    return start, system, state, result.diagnostics, growths


def _assert_members_follow_single_runs(state, singles) -> None:
    for member, (_, single_state, _) in zip(unstack(state), singles):
        np.testing.assert_allclose(np.asarray(member.motion.position_m), np.asarray(single_state.motion.position_m),
                                   rtol=0, atol=1e-12)
        np.testing.assert_allclose(np.asarray(member.motion.velocity_m_per_s),
                                   np.asarray(single_state.motion.velocity_m_per_s), rtol=0, atol=1e-9)
    # the members differ (adhesion matters here), so the comparison is not trivial
    assert np.max(np.abs(np.asarray(state.motion.velocity_m_per_s[0] - state.motion.velocity_m_per_s[2]))) > 1e-6


def test_batch_matches_single_runs_and_rebuilds_rarely(bed) -> None:
    scene, laws = bed
    start, system, state, diagnostics, growths = _run_batch(scene.system, laws, scene)
    assert start.growths == 0 and growths == [0] * CHUNKS and system == scene.system  # ample capacities
    assert batch_size(state) == len(laws)
    for member, law in zip(unstack(start.state), laws):  # the start is bitwise each law's own `initialize`
        single = initialize(scene.system, law, scene.particles, scene.position_m, scene.velocity_m_per_s)
        assert all(np.array_equal(a, b) for a, b in zip(jax.tree_util.tree_leaves(member), jax.tree_util.tree_leaves(single)))
    rebuilds = np.asarray(diagnostics.rebuilds)
    assert np.all(rebuilds == rebuilds[0]) and 1 < rebuilds[0] < CHUNKS * STEPS // 10, rebuilds
    assert not np.any(np.asarray(diagnostics.overflow))
    singles = _single_runs(scene.system, laws, scene)
    for rebuilt, (_, _, single_diagnostics) in zip(rebuilds, singles):
        assert int(single_diagnostics.rebuilds) <= rebuilt  # the batch rebuilds when any member needs it
    _assert_members_follow_single_runs(state, singles)


def test_overflow_in_a_batch_grows_the_capacities_of_all_members(bed) -> None:
    """One particle per cell fewer than the first build needs (`initialize_batch` grows the cells), and exactly
    the pair slots of the first build (the compacting bed needs more in a chunk, which is grown and redone)."""
    scene, laws = bed
    needs = scene.initial.contacts
    tight = dataclasses.replace(
        scene.system.contact_list, pair_capacity=int(needs.needed_pairs), cell_capacity=int(needs.needed_per_cell) - 1
    )
    system = dataclasses.replace(scene.system, contact_list=tight)
    start, grown, state, diagnostics, growths = _run_batch(system, laws, scene)
    assert start.growths == 1 and start.system.contact_list == dataclasses.replace(tight, cell_capacity=grown.contact_list.cell_capacity)
    assert grown.contact_list.cell_capacity > tight.cell_capacity
    assert sum(growths) >= 1, growths  # a chunk overflowed and was redone
    assert grown.contact_list.pair_capacity > tight.pair_capacity
    assert not np.any(np.asarray(state.contacts.overflow))
    singles = _single_runs(system, laws, scene)
    assert all(single_system.contact_list != tight for single_system, _, _ in singles)  # the singles grew too
    _assert_members_follow_single_runs(state, singles)


def test_a_batch_that_starts_overflowed_is_refused(bed) -> None:
    scene, laws = bed
    states = stack([initialize(scene.system, law, scene.particles, scene.position_m) for law in laws])
    overflowed = replace(states, contacts=replace(states.contacts, overflow=np.array([False, True, False])))
    with pytest.raises(SimulationError, match="overflowed before the chunk"):
        run_batch_chunk(scene.system, overflowed, stack(laws), scene.particles, STEPS)


SHARDED_CHECK = textwrap.dedent(
    """
    import os, sys
    os.environ["XLA_FLAGS"] = "--xla_force_host_platform_device_count=2"
    sys.path.insert(0, sys.argv[1])
    import numpy as np
    import jax
    from engine_helpers import LawParameters
    from jdem.simulate.batch import advance_batch, batch_chunk, initialize_batch, member_sharding, place_batch, stack
    from jdem.simulate.native_library import kernel_targets
    from test_batch import STEPS, falling_bed

    scene, laws = falling_bed()
    laws = laws + [LawParameters.paper(0.3).jdem_law()]  # four members, two a device
    start = initialize_batch(scene.system, laws, scene.particles, scene.position_m, scene.velocity_m_per_s)
    stacked, sharding = stack(laws), member_sharding(2)
    unsplit = advance_batch(start.system, start.state, stacked, scene.particles, STEPS)
    split = advance_batch(start.system, start.state, stacked, scene.particles, STEPS, sharding=sharding)
    for ours, theirs in zip(jax.tree_util.tree_leaves(split.state), jax.tree_util.tree_leaves(unsplit.state)):
        np.testing.assert_array_equal(np.asarray(ours), np.asarray(theirs))
    assert int(split.diagnostics.rebuilds[0]) > 1
    program = batch_chunk(
        start.system, STEPS, *place_batch(sharding, start.state, stacked, scene.particles), sharding
    ).compiled.as_text()
    assert kernel_targets().pair in program and kernel_targets().search in program, "no native kernel"
    assert "all-gather" not in program, "the members are gathered"
    print("sharded batch ok")
    """
)


def test_a_batch_split_over_two_cpu_devices_runs_the_native_kernels_and_gives_the_same_bits() -> None:
    """Four members split over 2 host devices (`jax.shard_map`, in a fresh process): every leaf of the state
    after a chunk with rebuilds equals the unsplit batch's bit for bit, and the compiled program calls the
    native pair kernel and candidate search on each device's members without gathering the batch."""
    result = subprocess.run(
        [sys.executable, "-c", SHARDED_CHECK, str(Path(__file__).parent)], capture_output=True, text=True, timeout=600
    )
    assert result.returncode == 0, result.stderr[-3000:]
    assert "sharded batch ok" in result.stdout
