"""The Z-order of the particles' cells (jdem.simulate.particle_order), and that numbering the particles
in it changes no physical result (issue 13: "a particle reordering must not change any physical result").
"""

from __future__ import annotations

import numpy as np
import pytest

from engine_helpers import compressed_box_scene, contact_history_dict, make_scene, run_chunks
from jdem.errors import ConfigError
from jdem.simulate.particle_order import morton_codes, morton_order

TOLERANCE = 1e-10  # of each quantity's largest magnitude: round-off grown over 600 steps (measured below)


def test_the_codes_interleave_the_cell_indices_x_first() -> None:
    cell = 2e-3
    indices = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 1], [2, 0, 0], [0, 2, 0], [0, 0, 2], [3, 3, 3], [5, 6, 7]])
    corner = np.array([0.1, -0.2, 0.3])  # the lowest position, where the cells are counted from
    position = np.concatenate([[corner], (indices + 0.5) * cell + corner])
    # 5 = 101, 6 = 110, 7 = 111 in binary: bit b of x at 3b, of y at 3b + 1, of z at 3b + 2
    last = (1 << 0 | 1 << 6) | (1 << 4 | 1 << 7) | (1 << 2 | 1 << 5 | 1 << 8)
    assert morton_codes(position, cell).tolist() == [0, 0, 1, 2, 4, 7, 8, 16, 32, 63, last]


def test_the_order_is_a_stable_permutation_that_keeps_cells_together() -> None:
    generator = np.random.default_rng(4)
    position = generator.uniform(0.0, 10e-3, size=(500, 3))
    order = morton_order(position, 2.5e-3)
    assert sorted(order.tolist()) == list(range(500))
    codes = morton_codes(position, 2.5e-3)[order]
    assert np.all(np.diff(codes.astype(np.int64)) >= 0)
    for code in np.unique(codes):  # within a cell, the present order
        members = order[codes == code]
        assert np.all(np.diff(members) > 0)
    assert len(np.unique(codes)) == 64  # 4 × 4 × 4 cells, each one run of the order


@pytest.mark.parametrize(
    ("position", "cell", "name"),
    [
        (np.zeros((3, 3)), 0.0, "cell_size_m"),
        (np.zeros((3, 3)), float("nan"), "cell_size_m"),
        (np.zeros((3, 2)), 1e-3, "position_m"),
        (np.array([[0.0, 0.0, np.inf]]), 1e-3, "position_m"),
        (np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]]), 1e-7, "cell_size_m"),  # 10⁷ cells along x: more than 21 bits
    ],
)
def test_bad_input_names_the_parameter(position: np.ndarray, cell: float, name: str) -> None:
    with pytest.raises(ConfigError, match=name):
        morton_codes(position, cell)


def test_the_same_run_in_the_z_order_agrees_to_round_off() -> None:
    """The engine tests' compressed, adhesive box (200 spheres, random velocities and spins, a wall,
    rebuilds) run 3 chunks of 200 steps as numbered and in the Z-order of its cells: positions,
    velocities and every contact's history (δ_max, ξ) agree, mapped through the permutation; only the
    order of summing the same forces differs (measured, of each quantity's largest magnitude: 2e-15 in
    position, 5e-13 in velocity, 3e-13 in spin; 6e-14, 1e-11 and 2e-12 after 2,000 steps)."""
    scene = compressed_box_scene()
    order = morton_order(scene.position_m, scene.system.contact_list.cutoff_m)
    assert not np.array_equal(order, np.arange(order.size))  # the random packing was not in that order
    sorted_scene = make_scene(
        scene.system.space, scene.system.walls, scene.system.gravity_m_per_s2, scene.parameters, scene.radius_m[order],
        scene.position_m[order], scene.velocity_m_per_s[order], scene.angular_velocity_rad_per_s[order],
        skin_m=scene.system.contact_list.skin_m,
    )
    _, as_numbered = run_chunks(scene, 3, 200)
    _, in_order = run_chunks(sorted_scene, 3, 200)
    assert int(as_numbered.contacts.rebuilds) > 1 and int(as_numbered.contacts.rebuilds) == int(in_order.contacts.rebuilds)
    back = np.argsort(order)  # particle i as numbered is particle back[i] in the order
    for field in ("position_m", "velocity_m_per_s", "angular_velocity_rad_per_s"):
        expected = np.asarray(getattr(as_numbered.motion, field))
        got = np.asarray(getattr(in_order.motion, field))[back]
        np.testing.assert_allclose(got, expected, rtol=0.0, atol=TOLERANCE * np.abs(expected).max(), err_msg=field)
    numbered_history = contact_history_dict(as_numbered.contacts)
    ordered_history = {}  # the ordered run's contacts under the numbered run's labels; ξ is the first particle's
    for (i, j), (max_overlap, spring) in contact_history_dict(in_order.contacts).items():
        first, second = int(order[i]), int(order[j])
        ordered_history[(first, second) if first < second else (second, first)] = (max_overlap, spring if first < second else -spring)
    assert numbered_history.keys() == ordered_history.keys() and len(numbered_history) > 200
    largest_overlap = max(value[0] for value in numbered_history.values())
    largest_spring = max(float(np.abs(value[1]).max()) for value in numbered_history.values())
    for pair, (max_overlap, spring) in numbered_history.items():
        other_overlap, other_spring = ordered_history[pair]
        assert abs(other_overlap - max_overlap) <= TOLERANCE * largest_overlap, pair
        np.testing.assert_allclose(other_spring, spring, rtol=0.0, atol=TOLERANCE * largest_spring, err_msg=str(pair))
