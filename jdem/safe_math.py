"""Numerically safe primitives whose gradients are finite everywhere.

The contact law divides by norms that vanish at zero separation, at contact
onset (zero tangential spring) and for degenerate parameters (k1 = k2, kt = 0).
The double-`where` pattern keeps both the value and the gradient finite: the
unsafe branch is evaluated on a dummy argument, so no NaN enters the backward
pass.
"""

from __future__ import annotations

import jax.numpy as jnp
from jax import Array


def safe_norm(vector: Array, axis: int = -1) -> Array:
    """Euclidean norm with a zero (not NaN) gradient at the zero vector."""
    squared = jnp.sum(vector * vector, axis=axis)
    is_zero = squared == 0.0
    return jnp.where(is_zero, 0.0, jnp.sqrt(jnp.where(is_zero, 1.0, squared)))


def safe_divide(numerator: Array, denominator: Array, fallback: Array | float = 0.0) -> Array:
    """numerator / denominator, or `fallback` where the denominator is zero."""
    is_zero = denominator == 0.0
    return jnp.where(is_zero, fallback, numerator / jnp.where(is_zero, 1.0, denominator))


def safe_reciprocal(value: Array) -> Array:
    """1 / value, or 0 where the value is zero."""
    return safe_divide(1.0, value)


def safe_unit(vector: Array) -> Array:
    """vector / |vector| along the last axis, and the zero vector for a zero input.

    One division per vector (its components are multiplied by the reciprocal norm): the contact law
    takes several unit vectors per contact and step, and divisions are its most expensive operations."""
    return vector * safe_reciprocal(safe_norm(vector))[..., None]
