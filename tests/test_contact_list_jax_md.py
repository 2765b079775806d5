"""The contact list's candidates against jax-md's neighbour list, an independent implementation.

jax-md cannot do jdem's rotated sector images, so jdem has its own cell list
(`jdem.simulate.cells`, `jdem.simulate.contact_list`); in a periodic box both must find the same pairs.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

import jdem  # noqa: F401
from jdem.simulate.contact_list import ContactListSpec, build
from jdem.simulate.space import PeriodicBox


def test_periodic_box_candidates_equal_jax_md_neighbour_pairs():
    from jax_md import partition, space  # here, not at the top: importing jax_md takes ~12 s, paid only where this runs

    rng = np.random.default_rng(7)
    count, side, skin = 400, 0.025, 3e-4
    radius = rng.uniform(0.7333e-3, 1.4667e-3, count)
    position = rng.uniform(0.0, side, (count, 3))
    cutoff = 2.0 * radius.max() + skin

    displacement, _ = space.periodic(side)
    neighbour_fn = partition.neighbor_list(
        displacement, side, cutoff, dr_threshold=0.0, format=partition.OrderedSparse, capacity_multiplier=2.0
    )
    neighbours = neighbour_fn.allocate(jnp.asarray(position))
    assert not bool(neighbours.did_buffer_overflow)
    i, j = (np.asarray(index) for index in neighbours.idx)
    listed = i < count
    i, j = i[listed], j[listed]
    separation = position[i] - position[j]
    separation -= side * np.round(separation / side)
    close = np.linalg.norm(separation, axis=-1) < radius[i] + radius[j] + skin
    expected = {(min(a, b), max(a, b)) for a, b in zip(i[close], j[close])}

    box = PeriodicBox((0.0, 0.0, 0.0), (side, side, side))
    contacts = build(box, ContactListSpec(skin, float(radius.max()), 8 * count, 32), jnp.asarray(position),
                     jnp.asarray(radius), jnp.zeros(count, bool))
    assert not bool(contacts.overflow)
    found = {tuple(pair) for pair in np.asarray(contacts.pairs)[np.asarray(contacts.valid)].tolist()}
    assert len(expected) > 100
    assert found == expected
