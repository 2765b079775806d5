"""Frozen dataclasses registered as JAX pytrees.

`pytree_dataclass` turns a class into a frozen dataclass whose fields are
pytree leaves (traced, differentiable, batchable with `vmap`), except fields
declared with `static_field()`, which are part of the tree structure (hashable
configuration such as a choice of convention).
"""

from __future__ import annotations

import dataclasses
from typing import Any, TypeVar

import jax
import jax.numpy as jnp

T = TypeVar("T")


def static_field(**kwargs: Any) -> Any:
    """A dataclass field that is static (not a pytree leaf)."""
    metadata = dict(kwargs.pop("metadata", {}))
    metadata["static"] = True
    return dataclasses.field(metadata=metadata, **kwargs)


def pytree_dataclass(cls: type[T]) -> type[T]:
    """Make `cls` a frozen dataclass and register it as a pytree."""
    cls = dataclasses.dataclass(frozen=True)(cls)
    fields = dataclasses.fields(cls)
    data_fields = [f.name for f in fields if not f.metadata.get("static", False)]
    meta_fields = [f.name for f in fields if f.metadata.get("static", False)]
    return jax.tree_util.register_dataclass(cls, data_fields=data_fields, meta_fields=meta_fields)


def replace(obj: T, **changes: Any) -> T:
    """`dataclasses.replace` for pytree dataclasses."""
    return dataclasses.replace(obj, **changes)


def with_floats_as(tree: T, dtype: jnp.dtype) -> T:
    """`tree` with every floating array leaf cast to `dtype`; the other leaves as they are (Python numbers too: JAX
    takes them in the arrays' type)."""
    return jax.tree.map(lambda leaf: leaf.astype(dtype) if hasattr(leaf, "dtype") and jnp.issubdtype(leaf.dtype, jnp.floating) else leaf, tree)
