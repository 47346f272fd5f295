"""Image conventions shared by the camera estimators.

Images are RGB `(H, W, 3)`, grey `(H, W)` or `(H, W, 1)`, either uint8 in [0, 255] or
float in [0, 1]. A batch puts leading dims in front of a channel axis: `(B, H, W, 3)` or
`(B, H, W, 1)` (a 3-D array whose last axis is not 1 or 3 is rejected, so that a grey
batch can never be mistaken for one RGB image).

Pixel coordinates are continuous: pixel column i covers [i, i + 1), so the image centre
sits at x = W / 2 and the paper's normalisation sx / alpha with alpha = W maps the centre
to exactly 0.5.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from jaxheading.runtime import conventions
from jaxheading.runtime.resize import apply_taps

# BT.601 luma in 15-bit fixed point, as OpenCV >= 5 computes cv2.COLOR_RGB2GRAY on uint8
# (0.299, 0.587, 0.114) * 2^15. OpenCV 4 used 14 bits and differs by +-1 on ~0.3% of colours.
_GREY_WEIGHTS, _GREY_SHIFT = conventions.GREY_WEIGHTS, conventions.GREY_SHIFT


def split_batch(image, name: str = "image"):
    """Validate an image array; return (leading batch shape, per-image shape)."""
    conventions.refuse_masked(image, name)
    if not hasattr(image, "dtype"):
        image = np.asarray(image)
    shape, dtype = tuple(image.shape), np.dtype(image.dtype)
    if not (dtype == np.uint8 or conventions.is_float(dtype)):
        raise TypeError(f"{name} must be uint8 in [0, 255] or float in [0, 1], got dtype {dtype}")
    if len(shape) == 2:
        lead, core = (), shape
    elif len(shape) >= 3 and shape[-1] in (1, 3):
        lead, core = shape[:-3], shape[-3:]
    else:
        raise ValueError(
            f"{name} must be (H, W), (..., H, W, 1) or (..., H, W, 3); got shape {shape}"
        )
    if core[0] < 2 or core[1] < 2:
        raise ValueError(f"{name} must be at least 2x2 pixels, got shape {shape}")
    return lead, core


def as_float32(x):
    """`x` as a JAX array, float dtypes as float32 (the runtime's rule): a float16 frame is
    quantised from float32 as its NumPy twin is, and a big-endian or long double array,
    which JAX cannot take, is converted on the host."""
    if isinstance(x, np.ndarray) and x.dtype.kind == "f" and x.dtype != np.float32:
        with np.errstate(over="ignore"):
            x = x.astype(np.float32)
    x = jnp.asarray(x)
    return x.astype(jnp.float32) if jnp.issubdtype(x.dtype, jnp.floating) else x


def map_images(fn, image, name: str = "image"):
    """Apply the single-image `fn` over any leading batch dims of `image` with vmap."""
    lead, core = split_batch(image, name)
    image = as_float32(image)
    if not lead:
        return fn(image)
    flat = image.reshape((-1,) + core)
    out = jax.vmap(fn)(flat)
    return jax.tree.map(lambda a: a.reshape(lead + a.shape[1:]), out)


def usable_image(image):
    """(image, usable): a float image holding NaN or inf, or a pixel outside [0, 1] by more
    than half a grey level (`conventions.PIXEL_SLACK`), is no measurement.

    The estimators run on a copy with the non-finite pixels at 0, so nothing non-finite
    reaches their arithmetic (or a gradient), and report the image invalid (rate 0). Per
    image, so under vmap one bad frame leaves the others alone. The same rule as the
    runtime's (`conventions.usable_pixels`).
    """
    if image.dtype == jnp.uint8:
        return image, jnp.asarray(True)
    finite = jnp.isfinite(image)
    clean = jnp.where(finite, image, jnp.zeros((), image.dtype))
    return clean, conventions.usable_pixels(image, jnp).all()


def grey_levels(image) -> jax.Array:
    """Grey levels 0..255 as int32 `(H, W)`, bit-identical to OpenCV (>= 5) RGB2GRAY on uint8.

    Float input is quantised first, round(255 * clip(x, 0, 1)), so a float image and its
    uint8 twin give the same levels.
    """
    if image.dtype == jnp.uint8:
        levels = image.astype(jnp.int32)
    else:
        levels = jnp.round(jnp.clip(image.astype(jnp.float32), 0.0, 1.0) * 255.0)
        levels = levels.astype(jnp.int32)
    if levels.ndim == 2:
        return levels
    if levels.shape[-1] == 1:
        return levels[..., 0]
    r, g, b = levels[..., 0], levels[..., 1], levels[..., 2]
    wr, wg, wb = _GREY_WEIGHTS
    return (r * wr + g * wg + b * wb + (1 << (_GREY_SHIFT - 1))) >> _GREY_SHIFT


def as_float(image) -> jax.Array:
    """The image as float32 in [0, 1], keeping its channel axis: `(H, W, C)`."""
    if image.dtype == jnp.uint8:
        image = image.astype(jnp.float32) / 255.0
    else:
        image = jnp.clip(image.astype(jnp.float32), 0.0, 1.0)
    return image[..., None] if image.ndim == 2 else image


def pixel_grid(height: int, width: int):
    """Pixel-centre coordinates (x, y), each `(H, W)` float32: centres at i + 0.5."""
    ys, xs = jnp.meshgrid(
        jnp.arange(height, dtype=jnp.float32) + 0.5,
        jnp.arange(width, dtype=jnp.float32) + 0.5,
        indexing="ij",
    )
    return xs, ys


# image rows that count into one set of bins on a GPU: of 1, 2 and 8, 8 was the fastest
# on dark and on uniform 640x480 frames (BENCHMARKS.md, "the histogram as one flat scatter")
ROWS_PER_COUNT = 8
_FLAT_INDEX_LIMIT = 2**31  # a flat scatter index is int32


def level_histogram(levels, bins: int = 256):
    """`bins`-bin histogram of `(H, W)` integer levels 0..bins-1, int32 (method b's grey
    levels, method a's ranks); levels outside 0..bins-1 are not counted.
    `histogram_by_rows` on a GPU, `histogram_whole` elsewhere.

    On a GPU, bins of their own for every few rows: a dark frame puts ~100k pixels into a
    few levels, and a GPU applies atomic adds on one address one after another; split by
    rows, each address gets at most ROWS_PER_COUNT x W. On an H100 one set per row made the
    histogram 9.7x faster at 640x480. A CPU adds one after another anyway, and there the
    zeros and their sum cost more than the adds (one histogram of 768 bins took method a at
    160x120 from 1.36 to 0.85 ms a frame on 2 cores).
    """
    return jax.lax.platform_dependent(levels, cuda=lambda x: histogram_by_rows(x, bins),
                                      default=lambda x: histogram_whole(x, bins))


def histogram_whole(levels, bins: int):
    """`level_histogram` as one scatter-add of ones into `bins` counts."""
    return jnp.zeros(bins, jnp.int32).at[levels.ravel()].add(1)


def histogram_by_rows(levels, bins: int, rows: int = ROWS_PER_COUNT):
    """`level_histogram` counted into bins of their own per `rows` image rows, then summed.

    Under `jax.vmap` the whole batch is one scatter at a flat index, (image, row group)
    x bins + level. A vmapped scatter would instead have the image and the row as batching
    dimensions, which XLA turns into a written (image, row, level) index array of 12 bytes a
    pixel: on an H200 that form took 19.6 ms for 2048 dark 640x480 frames, this one 6.1."""
    return _rows_histogram(bins, rows)(levels)


@functools.cache
def _rows_histogram(bins: int, rows: int):
    @jax.custom_batching.custom_vmap
    def histogram(levels):
        return _flat_counts(levels[None], bins, rows)[0]

    @histogram.def_vmap
    def _batched(axis_size, in_batched, levels):
        if not in_batched[0]:
            return histogram(levels), False
        return _flat_counts(levels, bins, rows), True

    return histogram


def _flat_counts(levels, bins: int, rows: int):
    """`(B, H, W)` levels -> `(B, bins)` counts, by one scatter-add at a flat int32 index
    (image by image where the batch's index would pass int32)."""
    b, h, _ = levels.shape
    if b * -(-h // rows) * bins >= _FLAT_INDEX_LIMIT:
        return jax.vmap(lambda x: _scatter_counts(x[None], bins, rows)[0])(levels)
    return _scatter_counts(levels, bins, rows)


def _scatter_counts(levels, bins: int, rows: int):
    b, h, _ = levels.shape
    groups = -(-h // rows)
    group = (jax.lax.broadcasted_iota(jnp.int32, levels.shape, 0) * groups
             + jax.lax.broadcasted_iota(jnp.int32, levels.shape, 1) // rows)
    level = levels.astype(jnp.int32)
    index = jnp.where((level >= 0) & (level < bins), group * bins + level, -1)  # -1: dropped
    counts = jax.lax.scatter_add(
        jnp.zeros(b * groups * bins, jnp.int32), index[..., None], jnp.ones(index.shape, jnp.int32),
        jax.lax.ScatterDimensionNumbers(update_window_dims=(), inserted_window_dims=(0,),
                                        scatter_dims_to_operand_dims=(0,)),
        mode=jax.lax.GatherScatterMode.FILL_OR_DROP)
    return counts.reshape(b, groups, bins).sum(1)


def area_resize(x, height: int, width: int):
    """(H, W, ...) float -> (height, width, ...) by area averaging: `runtime.resize`'s
    weights, applied as their bands (a few multiply-adds per output pixel, rows then
    columns) rather than as dense matmuls, which a GPU runs as GEMMs over mostly zeros
    (BENCHMARKS.md). Equal to the dense form to float32 rounding; differentiable in x."""
    for axis, size in ((0, height), (1, width)):
        x = apply_taps(x, axis, size, jnp)
    return x
