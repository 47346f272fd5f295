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
    """Register a frozen dataclass as a pytree (static fields as metadata); adds `.replace`.

    Unflattening rebuilds the instance without calling `__init__`, so a class's
    `__post_init__` checks what a caller constructs (or `.replace`s), never what a tree
    map puts in its leaves: `jax.tree.map(lambda _: 0, sensor)` is an axis spec, not a
    sensor with range_max 0."""
    fields = dataclasses.fields(cls)
    data = [f.name for f in fields if not f.metadata.get("static", False)]
    meta = [f.name for f in fields if f.metadata.get("static", False)]

    def flatten_with_keys(obj):
        children = [(jax.tree_util.GetAttrKey(n), getattr(obj, n)) for n in data]
        return children, tuple(getattr(obj, n) for n in meta)

    def flatten(obj):
        return [getattr(obj, n) for n in data], tuple(getattr(obj, n) for n in meta)

    def unflatten(aux, children):
        obj = object.__new__(cls)
        for name, value in (*zip(data, children, strict=True), *zip(meta, aux, strict=True)):
            object.__setattr__(obj, name, value)
        return obj

    jax.tree_util.register_pytree_with_keys(cls, flatten_with_keys, unflatten, flatten)
    cls.replace = dataclasses.replace
    return cls


def is_finite(value) -> bool:
    """`math.isfinite`, and False for an integer too large for a float (10**400), where
    `math.isfinite` raises OverflowError."""
    try:
        return math.isfinite(value)
    except OverflowError:
        return False


def shown(value, limit: int = 40) -> str:
    """`repr(value)` for an error message, cut to `limit` characters: a 400-digit integer
    is not echoed whole (nor fails: Python refuses to print integers of over 4300 digits)."""
    try:
        text = repr(value)
    except ValueError:
        return f"an integer of {value.bit_length()} bits"
    return text if len(text) <= limit else text[:limit - 3] + "..."


def check_positive(owner: str, **values) -> None:
    """Raise ValueError for a plain Python number that is not finite and > 0.

    Arrays and tracers pass through unchecked: under `jit`/`vmap` the values are not known,
    and the estimators make their divisors safe anyway.
    """
    for name, value in values.items():
        if isinstance(value, numbers.Real) and not (is_finite(value) and value > 0):
            raise ValueError(f"{owner}.{name} must be a finite number > 0, got {shown(value)}")


def is_plain_number(value) -> bool:
    """A plain Python (or NumPy scalar) number, not a bool; arrays and tracers are not."""
    return isinstance(value, numbers.Real) and not isinstance(value, bool)


def check_in_range(owner: str, name: str, value, lo: float, hi: float,
                   lo_ok: bool = True) -> None:
    """ValueError unless a plain number is finite and in [lo, hi] (or (lo, hi] without
    `lo_ok`). Arrays and tracers (traced fields under jit or vmap) pass unchecked; bools
    and text do not."""
    if isinstance(value, (bool, str, bytes)) or (is_plain_number(value) and not (
            is_finite(value) and (lo <= value if lo_ok else lo < value) and value <= hi)):
        span = (f"{'>=' if lo_ok else '>'} {lo:g}" if math.isinf(hi) else
                f"in {'[' if lo_ok else '('}{lo:g}, {hi:g}]")
        raise ValueError(f"{owner}.{name} must be a finite number {span}, got {shown(value)}")
