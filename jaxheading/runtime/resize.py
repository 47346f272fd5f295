"""Area resampling as two small matrices, shared by the JAX CNN and the NumPy runtime.

Resizing an image (H, W) to (h, w) by area averaging is `A_h @ image @ A_w.T`, where
row i of `A_n = area_weights(N, n)` holds the fraction of input pixel j covered by output
pixel i (output pixel i spans input [i N/n, (i+1) N/n)), normalised to sum 1. This is
OpenCV's INTER_AREA for shrinking (tested against cv2.resize). One definition in NumPy
keeps the two sides of the CNN's preprocessing identical.

Each row's nonzero weights are one contiguous band of at most ceil(N / n) + 1 input
pixels (2 when enlarging). `area_taps` gives that band as (index, weight) pairs, so that
a device can resize by a few multiply-adds per output pixel instead of a dense matmul
(`jaxheading._image.area_resize`).
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

__all__ = ["area_weights", "area_taps", "resize_area"]


@lru_cache(maxsize=64)
def _area_weights(n_in: int, n_out: int) -> np.ndarray:
    scale = n_in / n_out
    lo = np.arange(n_out)[:, None] * scale
    hi = lo + scale
    j = np.arange(n_in)[None, :]
    overlap = np.clip(np.minimum(hi, j + 1) - np.maximum(lo, j), 0.0, None)
    weights = overlap / overlap.sum(axis=1, keepdims=True)
    weights = weights.astype(np.float32)
    weights.setflags(write=False)
    return weights


def area_weights(n_in: int, n_out: int) -> np.ndarray:
    """(n_out, n_in) float32 area-resampling matrix (read-only; rows sum to 1)."""
    if not (isinstance(n_in, int) and isinstance(n_out, int) and n_in >= 1 and n_out >= 1):
        raise ValueError(f"sizes must be ints >= 1, got {n_in!r} -> {n_out!r}")
    return _area_weights(n_in, n_out)


@lru_cache(maxsize=64)
def _area_taps(n_in: int, n_out: int) -> tuple[np.ndarray, np.ndarray]:
    weights = _area_weights(n_in, n_out)
    nonzero = weights > 0
    first = nonzero.argmax(axis=1)
    index = first[:, None] + np.arange(int(nonzero.sum(axis=1).max()))
    inside = index < n_in
    index = np.minimum(index, n_in - 1).astype(np.int32)
    tap = np.where(inside, np.take_along_axis(weights, index, 1), 0.0).astype(np.float32)
    for a in (index, tap):
        a.setflags(write=False)
    return index, tap


def area_taps(n_in: int, n_out: int) -> tuple[np.ndarray, np.ndarray]:
    """`area_weights(n_in, n_out)` as its nonzero band: input indices (n_out, K) int32 and
    their weights (n_out, K) float32 (0 past the band's end), K the widest band."""
    area_weights(n_in, n_out)  # validates the sizes
    return _area_taps(n_in, n_out)


def resize_area(grey: np.ndarray, height: int, width: int) -> np.ndarray:
    """(H, W) grey image (any real dtype) -> (height, width) float32 by area averaging."""
    grey = np.asarray(grey, np.float32)
    if grey.ndim != 2:
        raise ValueError(f"expected a (H, W) grey image, got shape {grey.shape}")
    rows = area_weights(grey.shape[0], height)
    cols = area_weights(grey.shape[1], width)
    return rows @ grey @ cols.T
