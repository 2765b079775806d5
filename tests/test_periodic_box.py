"""The periodic box's wrap (`PeriodicBox.wrap`, `periodic_remainder`): `jnp.mod`'s result to the bit where a step's
positions lie, and a position in [lower, upper) on its periodic axes wherever it starts."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jdem  # noqa: F401  (float64)
from jdem.simulate.space import PeriodicBox, periodic_remainder


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_the_remainder_is_jnp_mod_to_the_bit_from_minus_one_to_two_box_lengths(dtype) -> None:
    size = dtype(0.0123)
    rng = np.random.default_rng(5)
    spacing = np.nextafter(size, dtype(np.inf)) - size
    edges = np.concatenate([
        np.array([0.0, -0.0, size, -size, 2 * size, size / 2, -size / 2, 1.5 * size], dtype),
        size + spacing * np.arange(-4, 5, dtype=dtype),       # next to the upper face
        -size + spacing * np.arange(0, 5, dtype=dtype),       # a box below
        2 * size - spacing * np.arange(1, 5, dtype=dtype),    # just under two boxes
        spacing * np.arange(-4, 5, dtype=dtype) / 1024,       # next to the lower face
        np.array([-1e-30, 1e-30, -np.finfo(dtype).tiny, np.finfo(dtype).tiny], dtype),
    ])
    shift = np.concatenate([edges, rng.uniform(-size, 2 * size, 20000).astype(dtype)])
    ours = np.asarray(jax.jit(periodic_remainder)(jnp.asarray(shift), jnp.asarray(size)))
    reference = np.asarray(jax.jit(jnp.mod)(jnp.asarray(shift), jnp.asarray(size)))
    assert np.all((ours >= 0) & (ours < size)) and not np.any(np.signbit(ours))
    inside = (reference >= 0) & (reference < size) & ~np.signbit(reference)  # where jnp.mod keeps to [0, size)
    bits = np.uint64 if dtype == np.float64 else np.uint32
    np.testing.assert_array_equal(ours[inside].view(bits), reference[inside].view(bits))
    assert inside.sum() > 20000 and np.all(ours[~inside] == 0)  # elsewhere (-0, a subnormal, size itself): 0
    assert np.any(reference[~inside] == size)  # the upper face that jnp.mod gives a shift just below 0


def test_wrap_maps_far_positions_into_the_box_and_leaves_the_closed_axis() -> None:
    box = PeriodicBox((-0.01, 0.0, 0.0), (0.02, 0.012, 0.05), periodic=(True, True, False))
    rng = np.random.default_rng(6)
    position = rng.uniform(-1.0, 1.0, (5000, 3))  # up to ~80 boxes away
    wrapped, turns = box.wrap(jnp.asarray(position))
    wrapped = np.asarray(wrapped)
    lower, upper = np.array(box.lower), np.array(box.upper)
    assert np.all((wrapped[:, :2] >= lower[:2]) & (wrapped[:, :2] < upper[:2]))
    np.testing.assert_array_equal(wrapped[:, 2], position[:, 2])
    np.testing.assert_allclose(wrapped[:, :2], lower[:2] + np.mod(position[:, :2] - lower[:2], upper[:2] - lower[:2]), rtol=0, atol=1e-15)
    assert not np.any(np.asarray(turns))
    gradient = jax.grad(lambda x: jnp.sum(box.wrap(x)[0] * jnp.array([1.0, 2.0, 3.0])))(jnp.asarray(position))
    np.testing.assert_array_equal(np.asarray(gradient), np.broadcast_to([1.0, 2.0, 3.0], position.shape))
