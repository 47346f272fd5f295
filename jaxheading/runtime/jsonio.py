"""Strict JSON for every file a user hands us: bundle manifests, settings, tunnels, scans.

`json.loads` alone takes a duplicate key silently (the last one wins), NaN and Infinity
(not JSON), and a deeply nested document with a RecursionError. `loads` refuses all three
with a ValueError that says which, so each reader reports one line naming its file.
"""

from __future__ import annotations

import json

__all__ = ["MAX_DEPTH", "depth_ok", "loads"]

MAX_DEPTH = 32  # nesting of lists and objects; a bundle's provenance is the deepest we write


def _unique_keys(pairs: list) -> dict:
    keys = [k for k, _ in pairs]
    if len(set(keys)) != len(keys):
        raise ValueError(f"duplicate key {next(k for k in keys if keys.count(k) > 1)!r}")
    return dict(pairs)


def _no_constant(name: str):
    raise ValueError(f"{name} is not JSON")


def depth_ok(value, depth: int = MAX_DEPTH) -> bool:
    """False if `value` nests lists and objects more than `depth` deep."""
    if not isinstance(value, (dict, list)):
        return True
    items = value.values() if isinstance(value, dict) else value
    return depth > 0 and all(depth_ok(v, depth - 1) for v in items)


def loads(text: str | bytes, max_depth: int = MAX_DEPTH, constants: bool = False):
    """The JSON value of `text`; ValueError for invalid JSON, a duplicate key, NaN or
    Infinity, an integer of over 4300 digits, or nesting deeper than `max_depth`.

    `constants`: NaN and Infinity become floats, for a reader whose checks then say which
    field must be finite (a tunnel's "length must be finite" is the clearer message)."""
    try:
        value = json.loads(text, object_pairs_hook=_unique_keys,
                           parse_constant=float if constants else _no_constant)
    except RecursionError:
        raise ValueError(f"nested more than {max_depth} deep") from None
    if not depth_ok(value, max_depth):
        raise ValueError(f"nested more than {max_depth} deep")
    return value
