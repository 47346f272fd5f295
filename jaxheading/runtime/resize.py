"""Area resampling as two small matrices, shared by the JAX CNN and the NumPy runtime.

Resizing an image (H, W) to (h, w) by area averaging is `A_h @ image @ A_w.T`, where
row i of `A_n = area_weights(N, n)` holds the fraction of input pixel j covered by output
pixel i (output pixel i spans input [i N/n, (i+1) N/n)), normalised to sum 1. This is
OpenCV's INTER_AREA for shrinking (tested against cv2.resize). One definition in NumPy
keeps the two sides of the CNN's preprocessing identical.

Each row's nonzero weights are one contiguous band of at most ceil(N / n) + 1 input
pixels (2 when enlarging). `area_taps` gives that band as (index, weight) pairs, found
from the spans alone, and both sides resize by those few multiply-adds per output pixel
(`resize_area` here, `jaxheading._image.area_resize` on a device): no dense matrix, which
for a 2 x 4e6 px frame would be gigabytes, and no GEMM over mostly zeros.
"""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np

__all__ = ["area_weights", "area_taps", "apply_taps", "resize_area"]


def _overlap(n_in: int, n_out: int, j):
    """Fraction of input pixel j (broadcast against the output rows) covered by each
    output pixel, normalised along the last axis."""
    scale = n_in / n_out
    lo = np.arange(n_out)[:, None] * scale
    overlap = np.clip(np.minimum(lo + scale, j + 1) - np.maximum(lo, j), 0.0, None)
    return overlap / overlap.sum(axis=1, keepdims=True)


@lru_cache(maxsize=8)
def _area_weights(n_in: int, n_out: int) -> np.ndarray:
    weights = _overlap(n_in, n_out, np.arange(n_in)[None, :]).astype(np.float32)
    weights.setflags(write=False)
    return weights


def _check_sizes(n_in, n_out) -> None:
    if not (isinstance(n_in, int) and isinstance(n_out, int) and n_in >= 1 and n_out >= 1):
        raise ValueError(f"sizes must be ints >= 1, got {n_in!r} -> {n_out!r}")


def area_weights(n_in: int, n_out: int) -> np.ndarray:
    """(n_out, n_in) float32 area-resampling matrix (read-only; rows sum to 1)."""
    _check_sizes(n_in, n_out)
    return _area_weights(n_in, n_out)


@lru_cache(maxsize=64)
def _area_taps(n_in: int, n_out: int) -> tuple[np.ndarray, np.ndarray]:
    # the band is found from the spans, never from the dense (n_out, n_in) matrix: a
    # 2 x 4e6 px frame's would be gigabytes
    scale = n_in / n_out
    lo = np.arange(n_out) * scale
    first = np.minimum(np.floor(lo), n_in - 1).astype(np.int64)
    last = np.minimum(np.ceil(lo + scale), n_in).astype(np.int64)  # one past the band
    index = first[:, None] + np.arange(int((last - first).max()))
    inside = index < last[:, None]
    tap = np.where(inside, _overlap(n_in, n_out, np.where(inside, index, -2)), 0.0)
    index = np.minimum(index, n_in - 1).astype(np.int32)
    tap = tap.astype(np.float32)
    for a in (index, tap):
        a.setflags(write=False)
    return index, tap


def area_taps(n_in: int, n_out: int) -> tuple[np.ndarray, np.ndarray]:
    """`area_weights(n_in, n_out)` as its nonzero band: input indices (n_out, K) int32 and
    their weights (n_out, K) float32 (0 past the band's end), K the widest band."""
    _check_sizes(n_in, n_out)
    return _area_taps(n_in, n_out)


# outputs per period up to which a resize is written as static slices (`_period`)
MAX_PERIOD = 32


@lru_cache(maxsize=64)
def _period(n_in: int, n_out: int):
    """The bands as one repeating pattern, or None: (p_in, p_out, first (p_out, K), tap
    (p_out, K)) such that output g p_out + m takes input g p_in + first[m, k] with weight
    tap[m, k], for every group g. Area weights repeat every n_out / gcd outputs (640 -> 512:
    4 outputs from each 5 inputs; 480 -> 512: 16 from 15); None where that period is over
    MAX_PERIOD. A zero weight's index is moved into its group: it adds x * 0 either way."""
    groups = math.gcd(n_in, n_out)
    p_in, p_out = n_in // groups, n_out // groups
    if p_out > MAX_PERIOD:
        return None
    index, tap = _area_taps(n_in, n_out)
    first = np.where(tap != 0, index - (np.arange(n_out) // p_out * p_in)[:, None], 0)
    first, tap_g = first.reshape(groups, p_out, -1), tap.reshape(groups, p_out, -1)
    if not ((first == first[0]).all() and (tap_g == tap_g[0]).all()
            and (0 <= first).all() and (first < p_in).all()):
        return None
    return p_in, p_out, first[0], tap_g[0]


def apply_taps(x, axis: int, size: int, xp=np):
    """Axis `axis` of `x` area-resized to `size`: its bands' few multiply-adds, in the one
    order both sides add them (`xp`: numpy here, jax.numpy on a device). Where the bands
    repeat (`_period`) each tap is a static slice of the axis split into its groups, not
    a gather by an index array: on a GPU the gathers of a 640x480 frame's resize to
    512x512 ran at a small fraction of memory bandwidth (BENCHMARKS.md)."""
    n_in = x.shape[axis]
    period = _period(n_in, size)
    if period is not None:
        p_in, p_out, first, tap = period
        split = x.reshape(x.shape[:axis] + (n_in // p_in, p_in) + x.shape[axis + 1:])
        at = lambda i: split[(slice(None),) * (axis + 1) + (slice(i, i + 1),)]
        outs = []
        for m in range(p_out):
            out = None
            for k in range(first.shape[1]):
                term = at(int(first[m, k])) * tap[m, k]
                out = term if out is None else out + term
            outs.append(out)
        joined = xp.concatenate(outs, axis=axis + 1) if p_out > 1 else outs[0]
        return joined.reshape(x.shape[:axis] + (size,) + x.shape[axis + 1:])
    index, tap = area_taps(n_in, size)
    shape = (size,) + (1,) * (x.ndim - 1 - axis)  # broadcast over the later axes
    out = None
    for k in range(index.shape[1]):
        term = xp.take(x, index[:, k], axis=axis) * tap[:, k].reshape(shape)
        out = term if out is None else out + term
    return out


def resize_area(grey: np.ndarray, height: int, width: int) -> np.ndarray:
    """(H, W) grey image (any real dtype) -> (height, width) float32 by area averaging:
    the weights' bands, rows then columns as on the device, unless that order's middle
    image would be larger than both ends (a 2 x 100000 px frame enlarged to 128 rows),
    so that memory stays of the input's and the output's size."""
    grey = np.asarray(grey, np.float32)
    if grey.ndim != 2:
        raise ValueError(f"expected a (H, W) grey image, got shape {grey.shape}")
    ends = max(grey.size, height * width)
    if height * grey.shape[1] <= ends:
        return apply_taps(apply_taps(grey, 0, height), 1, width)
    return apply_taps(apply_taps(grey, 1, width), 0, height)
