"""Strict JSON for every file a user hands us: bundle manifests, settings, tunnels, scans.

`json.loads` alone takes a duplicate key silently (the last one wins), NaN and Infinity
(not JSON), and a deeply nested document with a RecursionError. `loads` refuses all three
with a ValueError that says which, so each reader reports one line naming its file.
"""

from __future__ import annotations

import json
import math
import numbers
import os
import re

__all__ = ["MAX_DEPTH", "depth_ok", "loads", "plain", "dumps", "number"]

MAX_DEPTH = 32  # nesting of lists and objects; a bundle's provenance is the deepest we write


def _unique_keys(pairs: list) -> dict:
    keys = [k for k, _ in pairs]
    if len(set(keys)) != len(keys):
        raise ValueError(f"duplicate key {next(k for k in keys if keys.count(k) > 1)!r}")
    return dict(pairs)


def _no_constant(name: str):
    raise ValueError(f"{name} is not JSON")


def depth_ok(value, depth: int = MAX_DEPTH) -> bool:
    """False if `value` nests lists and objects more than `depth` deep. It recurses at most
    `depth` levels (a value that contains itself is too deep, not a RecursionError)."""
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


def _int_text_ok(value: int) -> bool:
    """Whether Python writes `value` in decimal (at most 4300 digits, as `loads` reads)."""
    try:
        return value.bit_length() < 1000 or bool(str(value))
    except ValueError:  # Exceeds the limit (4300 digits) for integer string conversion
        return False


def plain(value, depth: int = MAX_DEPTH):
    """`value` as strict JSON data, for every JSON file and record the project writes.

    NumPy and JAX scalars and arrays become Python numbers and lists (`.tolist()`), tuples
    lists, paths strings, other real numbers floats; a NaN or infinite float becomes None
    (JSON has neither: `null`, e.g. an open upper bin edge). Object keys must be strings
    or integers (written in decimal). TypeError for anything else; ValueError for an
    integer of over 4300 digits or nesting deeper than `depth` (a value that contains
    itself is too deep; the recursion is bounded by `depth`).
    """
    return _plain(value, depth, depth)


def _plain(value, depth: int, limit: int):
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if value is None or isinstance(value, (str, bool)):
        return value
    if isinstance(value, int):
        if not _int_text_ok(value):
            raise ValueError(f"an integer of {value.bit_length()} bits is over JSON's 4300 "
                             f"digits")
        return value
    if isinstance(value, (dict, list, tuple)):
        if depth <= 0:
            raise ValueError(f"nested deeper than {limit} (or it contains itself)")
        if isinstance(value, dict):
            out = {}
            for key, item in value.items():
                if isinstance(key, bool) or not isinstance(key, (str, int)):
                    raise TypeError(f"object keys must be strings, got "
                                    f"{type(key).__name__} {key!r:.100}")
                if isinstance(key, int) and not _int_text_ok(key):
                    raise ValueError(f"a key of {key.bit_length()} bits is over JSON's "
                                     f"4300 digits")
                out[str(key)] = _plain(item, depth - 1, limit)
            return out
        return [_plain(item, depth - 1, limit) for item in value]
    if hasattr(value, "tolist") and hasattr(value, "dtype"):  # NumPy / JAX, no import
        return _plain(value.tolist(), depth, limit)
    if isinstance(value, os.PathLike):
        return os.fspath(value)
    if isinstance(value, numbers.Real):
        return _plain(float(value), depth, limit)
    raise TypeError(f"{type(value).__name__} value {value!r:.100} is not JSON")


def dumps(value, **kwargs) -> str:
    """Strict JSON text of `plain(value)` (json.dumps' keywords: indent, ...)."""
    return json.dumps(plain(value), allow_nan=False, **kwargs)


# A number as text: ASCII decimal as JSON writes it (a leading + or . allowed), or the words
# inf, infinity and nan, which JSON lacks, for the caller to refuse as such. Python's
# float() also reads "1_0" as 10 and full-width or Arabic-Indic digits: typos and
# look-alikes that became settings without a word.
_NUMBER = re.compile(r"[+-]?(?:(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?|inf|infinity|nan)",
                     re.IGNORECASE | re.ASCII)


def number(text: str) -> float:
    """`text` (surrounding spaces allowed) as a float under `_NUMBER`; ValueError else."""
    if not isinstance(text, str) or not _NUMBER.fullmatch(text.strip()):
        raise ValueError(f"not a number: {text!r}")
    return float(text)
