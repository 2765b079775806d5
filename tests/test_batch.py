"""A batch of parameter sets under `jax.vmap` with the batch-aware chunk (`compiled_chunk(..., batch_axis_name)`).

Three adhesion strengths (kc/k2 = 0, 1/10, 1/5) on one falling polydisperse bed: the vmapped chunk must
give each member the state of its own single run (to round-off: the batch rebuilds the contact list
whenever any member needs it, which changes only empty slots), and the rebuilds must stay rare (a plain
vmap of the chunk turns the rebuild `cond` into a `select` that builds at every step).
"""

from __future__ import annotations


import jax
import jax.numpy as jnp
import numpy as np

from engine_helpers import GRAVITY_M_PER_S2, LawParameters, make_scene, polydisperse_radii_m, random_packing_m
from jdem.simulate.engine import compiled_chunk, initialize
from jdem.simulate.space import PeriodicBox
from jdem.simulate.walls import PlaneWall

COUNT, WIDTH_M, STEPS = 60, 10e-3, 400
RATIOS = (0.0, 0.1, 0.2)


def test_vmapped_batch_matches_single_runs_and_rebuilds_rarely() -> None:
    radius = polydisperse_radii_m(COUNT, seed=7)
    height = float(np.sum(4.0 / 3.0 * np.pi * radius**3)) / (WIDTH_M**2 * 0.4)
    position = random_packing_m(radius, (0.0,) * 3, (WIDTH_M, WIDTH_M, height), (True, True, False), seed=8)
    space = PeriodicBox((0.0, 0.0, -1e-3), (WIDTH_M, WIDTH_M, height + 1e-3), (True, True, False))
    wall = PlaneWall((0.0, 0.0, 0.0), (0.0, 0.0, 1.0))
    velocity = np.zeros_like(position)
    velocity[:, 2] = -0.2  # every particle moving: rebuilds happen within the run
    scene = make_scene(space, (wall,), GRAVITY_M_PER_S2, LawParameters.paper(0.0), radius, position, velocity)
    laws = [LawParameters.paper(ratio).jdem_law() for ratio in RATIOS]
    singles = [compiled_chunk(scene.system, STEPS)(initialize(scene.system, law, scene.particles, position, velocity), law,
                                                    scene.particles) for law in laws]
    states = [initialize(scene.system, law, scene.particles, position, velocity) for law in laws]
    stacked_state = jax.tree_util.tree_map(lambda *leaves: jnp.stack(leaves), *states)
    stacked_law = jax.tree_util.tree_map(lambda *leaves: jnp.stack(leaves), *laws)
    batched = jax.vmap(compiled_chunk(scene.system, STEPS, "batch"), in_axes=(0, 0, None), axis_name="batch")
    state, _, diagnostics = batched(stacked_state, stacked_law, scene.particles)
    rebuilds = np.asarray(diagnostics.rebuilds)
    assert np.all(rebuilds == rebuilds[0]) and 1 < rebuilds[0] < STEPS // 10, rebuilds
    assert not np.any(np.asarray(diagnostics.overflow))
    for member, (single_state, _, single_diagnostics) in enumerate(singles):
        assert int(single_diagnostics.rebuilds) <= rebuilds[member]
        np.testing.assert_allclose(np.asarray(state.motion.position_m[member]), np.asarray(single_state.motion.position_m),
                                   rtol=0, atol=1e-12)
        np.testing.assert_allclose(np.asarray(state.motion.velocity_m_per_s[member]),
                                   np.asarray(single_state.motion.velocity_m_per_s), rtol=0, atol=1e-9)
    # the members differ (adhesion matters here), so the comparison above is not trivial
    assert np.max(np.abs(np.asarray(state.motion.velocity_m_per_s[0] - state.motion.velocity_m_per_s[2]))) > 1e-6
