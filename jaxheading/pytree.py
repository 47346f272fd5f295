"""Frozen dataclasses that are JAX pytrees, with static fields kept out of tracing.

The same idea as `flax.struct.dataclass`, written on `jax.tree_util.register_dataclass`
so that the estimators need nothing beyond JAX.
"""

from __future__ import annotations

import dataclasses
import math
import numbers

import jax


def static_field(default, **kwargs):
    """A dataclass field that is part of the jit cache key, never traced (sizes, counts)."""
    return dataclasses.field(default=default, metadata={"static": True}, **kwargs)


def pytree_dataclass(cls):
    """Turn `cls` into a frozen dataclass registered as a pytree; adds `.replace(**kw)`."""
    return register(dataclasses.dataclass(frozen=True)(cls))


def register(cls):
    """Register a frozen dataclass as a pytree (static fields as metadata); adds `.replace`."""
    fields = dataclasses.fields(cls)
    data = [f.name for f in fields if not f.metadata.get("static", False)]
    meta = [f.name for f in fields if f.metadata.get("static", False)]
    jax.tree_util.register_dataclass(cls, data_fields=data, meta_fields=meta)
    cls.replace = dataclasses.replace
    return cls


def check_positive(owner: str, **values) -> None:
    """Raise ValueError for a plain Python number that is not finite and > 0.

    Arrays and tracers pass through unchecked: under `jit`/`vmap` the values are not known,
    and the estimators make their divisors safe anyway.
    """
    for name, value in values.items():
        if isinstance(value, numbers.Real) and not (value > 0 and math.isfinite(value)):
            raise ValueError(f"{owner}.{name} must be a finite number > 0, got {value!r}")
