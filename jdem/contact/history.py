"""Per-contact state and the kinematic input of a contact law.

Shapes: every field may carry leading batch axes `...` (one entry per
contact); vectors have a trailing axis of length 3.
"""

from __future__ import annotations

import enum

import jax.numpy as jnp
from jax import Array

from jdem.pytree import pytree_dataclass, replace


@pytree_dataclass
class ContactHistory:
    """History of one contact (or a batch of contacts).

    Attributes:
        max_overlap_m: δ_max, the largest overlap the contact has seen (m), shape (...,).
            Reduced on the adhesive branch (spec section 3).
        tangential_spring_m: ξ, the tangential spring elongation (m), shape (..., 3),
            kept in the current tangent plane.
    """

    max_overlap_m: Array
    tangential_spring_m: Array

    @staticmethod
    def zeros(shape: tuple[int, ...] = (), dtype: jnp.dtype = jnp.float64) -> "ContactHistory":
        return ContactHistory(
            max_overlap_m=jnp.zeros(shape, dtype),
            tangential_spring_m=jnp.zeros(shape + (3,), dtype),
        )


@pytree_dataclass
class ContactKinematics:
    """What a contact law needs to know about one contact (spec section 2).

    Attributes:
        overlap_m: δ = a_i + a_j − |x_i − x_j| (m), shape (...,); contact iff δ > 0.
        normal: unit normal n from j to i, shape (..., 3).
        effective_diameter_m: d_eff = 2 a_i a_j / (a_i + a_j) (wall: 2 a_i) (m), shape (...,).
        normal_velocity_m_per_s: v_n = v·n, negative when approaching, shape (...,).
        tangential_velocity_m_per_s: v_t = v − v_n n, shape (..., 3).
    """

    overlap_m: Array
    normal: Array
    effective_diameter_m: Array
    normal_velocity_m_per_s: Array
    tangential_velocity_m_per_s: Array

    def only_where(self, active: Array) -> ContactKinematics:
        """These kinematics with δ = −1 (no contact) where `active` (...,) bool is False: an empty pair
        slot, a fixed particle against a wall."""
        return replace(self, overlap_m=jnp.where(active, self.overlap_m, -1.0))


class NormalBranch(enum.IntEnum):
    """Which branch of the normal force law a contact is on (stored as int8)."""

    NO_CONTACT = 0
    LOADING = 1  # first (plastic) loading, f = k1 δ
    UNLOADING = 2  # un- or reloading with stiffness k* < k2
    LIMIT = 3  # elastic limit branch, f = k2 (δ − δ_f)
    ADHESIVE = 4  # adhesive branch, f = −kc δ
