"""Method a: single-image depth by the dark channel prior (paper section 2.2.1).

    dark channel (min over RGB, then a patch x patch min filter)
      -> atmospheric light l (brightest image values among the top 0.1% of the dark channel)
      -> transmission T = 1 - omega * darkchannel(I / l), clipped to [t_min, 1]   (eq. 1)
      -> depth D = -ln(T) / theta                                               (eq. 2)
      -> grey closing of D -> 1-D K-means on its values (fixed K and iterations)
      -> the cluster of minimum mean (the farthest) -> centroid of its pixels (sx, sy)

A uint8 frame runs the same steps on the ranks of the values its maps can take, and the
K-means on their histogram (`_depth_levels`): the same result, faster.

Orientation in a self-lit tunnel (far = dark). In daylight haze, airlight grows with
distance, so D grows with distance and far reads bright. Underground the only light is
the MAV's own LEDs: returned light falls off with distance, far pixels are black, their
dark channel is ~0, T ~ 1 and D ~ 0. The DCP map is therefore DARK where the tunnel is
far and bright on the lit walls nearby; it is better read as "how much light comes back"
than as metric depth. The paper picks the cluster of minimum mean intensity as the one
"at maximum distance from the camera", which is exactly this orientation, and so do we.
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
from jax import lax

from jaxheading import rate as _rate
from jaxheading._image import (
    as_float,
    level_histogram,
    map_images,
    pixel_grid,
    split_batch,
    usable_image,
)
from jaxheading.params import check_params, params_class
from jaxheading.pytree import pytree_dataclass

__all__ = [
    "DepthParams", "DepthResult", "depth_heading", "dark_channel", "grey_closing",
    "kmeans_1d",
]


DepthParams = params_class("depth")  # every field, default and check: the schema's


@pytree_dataclass
class DepthResult:
    """Per image. sx, sy: centroid of the far cluster, px (continuous coordinates).

    valid is False when the closed depth map is constant (no structure to cluster) or a
    pixel is NaN / inf or outside [0, 1] (`_image.usable_image`); then sx, sy sit at the
    image centre and yaw_rate is 0.
    """

    sx: jax.Array
    sy: jax.Array
    yaw_rate: jax.Array
    valid: jax.Array
    depth: jax.Array  # (H, W) D of eq. 2, before the closing; far = dark (see module doc)
    closed: jax.Array  # (H, W) after the grey closing: what is clustered
    mask: jax.Array  # (H, W) bool, pixels of the far cluster
    centres: jax.Array  # (K,) final cluster centres
    airlight: jax.Array  # (C,) l per channel


def _window_reduce(x, size: int, op, init):
    """Separable size x size window reduction over the clipped window (edge = nearest).

    For min and max filters this equals scipy.ndimage's default mode='reflect': the
    reflected samples already lie inside the clipped window. On a GPU, values of 8 or 16
    bits (method a's uint8 levels and uint16 ranks) go by `_window_parts`; the rest, and a
    CPU, by `lax.reduce_window`. For two 15-wide passes over 2048 uint16 640x480 maps the
    parts took 3.5 ms against reduce_window's 6.4 on an H200. On a 2-core CPU they were
    faster for uint8 (0.5-0.8 against 2.9 ms for 8 frames) but slower for int32, and
    method a at 160x120 ran 8% slower with them, so a CPU keeps reduce_window.
    """
    if size == 1:
        return x
    if jnp.dtype(x.dtype).itemsize > 2:
        return _window_xla(x, size, op, init)
    return lax.platform_dependent(cuda=lambda: _window_parts(x, size, op, init),
                                  default=lambda: _window_xla(x, size, op, init))


def _window_xla(x, size: int, op, init):
    """`_window_reduce` by `lax.reduce_window`, one axis after the other."""
    for axis in (0, 1):
        dims, padding = [1, 1], [(0, 0), (0, 0)]
        dims[axis], padding[axis] = size, (size // 2, size // 2)
        x = lax.reduce_window(x, init, op, tuple(dims), (1, 1), padding)
    return x


def _window_parts(x, size: int, op, init):
    """`_window_reduce` along each axis in two steps: windows of `part` ~ sqrt(size) values,
    kept in memory, then the reduction of those at offsets 0, part, 2 part, ... and
    size - part, whose union is the window (min and max do not mind the overlap). A value
    is read part + size / part times instead of size: 8 for 15."""
    part = max(1, round(math.sqrt(size)))
    offsets = sorted({*range(0, size - part + 1, part), size - part})
    for axis in (0, 1):
        n = x.shape[axis]
        edges = [(0, 0, 0)] * x.ndim
        edges[axis] = (size // 2, size // 2, 0)
        padded = lax.pad(x, init, edges)
        take = lambda y, start, length, axis=axis: lax.slice_in_dim(y, start, start + length,
                                                                   axis=axis)
        length = n + size - part
        parts = functools.reduce(op, [take(padded, k, length) for k in range(part)])
        parts = lax.optimization_barrier(parts)  # read `part` times below, not recomputed
        x = functools.reduce(op, [take(parts, k, n) for k in offsets])
    return x


def _extreme(dtype, high: bool):
    """The dtype's highest (or lowest) value: inf for floats, the integer limit else."""
    if jnp.issubdtype(dtype, jnp.floating):
        return jnp.array(jnp.inf if high else -jnp.inf, dtype)
    info = jnp.iinfo(dtype)
    return jnp.array(info.max if high else info.min, dtype)


def _min_filter(x, size: int):
    return _window_reduce(x, size, lax.min, _extreme(x.dtype, high=True))


def _max_filter(x, size: int):
    return _window_reduce(x, size, lax.max, _extreme(x.dtype, high=False))


def dark_channel(image, patch: int = 15):
    """Min over channels, then a patch x patch min filter: `(H, W[, C])` -> `(H, W)` float32.

    Equals `scipy.ndimage.minimum_filter(image.min(-1), size=patch)`.
    """
    image = jnp.asarray(image, jnp.float32)
    per_pixel = image.min(-1) if image.ndim == 3 else image
    return _min_filter(per_pixel, patch)


def grey_closing(x, size: int):
    """Grey closing (dilation then erosion) by a flat square; equals scipy's grey_closing.
    In float32, or in `x`'s integer dtype."""
    x = jnp.asarray(x)
    x = x if jnp.issubdtype(x.dtype, jnp.integer) else x.astype(jnp.float32)
    return _min_filter(_max_filter(x, size), size)


def kmeans_1d(values, k: int, iterations: int, counts=None):
    """Lloyd's K-means on a flat array of scalars; deterministic.

    Init: centres evenly spaced at the (j + 0.5) / k points of [min, max]. Each iteration
    assigns to the nearest centre (ties to the lower index) and moves every non-empty
    cluster to its mean; an empty cluster keeps its centre.
    `counts` (int32, as `values`): how many times each value occurs, for the bins of a
    histogram; a value counted 0 times takes no part. Returns (centres (k,), labels (n,)
    int32).
    """
    values = jnp.asarray(values, jnp.float32).ravel()
    if counts is None:
        lo, hi = values.min(), values.max()
    else:
        counts = jnp.asarray(counts, jnp.int32).ravel()
        lo = jnp.where(counts > 0, values, jnp.inf).min()
        hi = jnp.where(counts > 0, values, -jnp.inf).max()
    centres = lo + (hi - lo) * (jnp.arange(k, dtype=jnp.float32) + 0.5) / k

    def step(centres, _):
        count, total = _cluster_sums(_nearest(values, centres), k, values, counts)
        count = count.astype(jnp.float32)
        return jnp.where(count > 0, total / jnp.maximum(count, 1.0), centres), None

    centres, _ = lax.scan(step, centres, None, length=iterations)
    return centres, _nearest(values, centres)


def _nearest(values, centres):
    """The index of each value's nearest centre, ties to the lower index: the argmin of
    |v - c_j| over j, written as a chain of k elementwise selects so that XLA fuses it into
    the sums that use it (an argmin is a reduction, and a reduction cannot feed another
    inside one GPU fusion: the labels would go through memory every iteration)."""
    best = jnp.abs(values - centres[0])
    label = jnp.zeros(values.shape, jnp.int32)
    for j in range(1, centres.shape[0]):
        distance = jnp.abs(values - centres[j])
        closer = distance < best
        label = jnp.where(closer, j, label)
        best = jnp.where(closer, distance, best)
    return label


def _cluster_sums(labels, k: int, values=None, counts=None):
    """Per cluster j < k: the count of `labels == j`, `(k,)` int32, and the float32 sum of
    `values` there, `(k,)` (None without `values`); each label and value taken `counts`
    times where given.

    One sum per cluster: a sum over an `(n, k)` comparison read the pixels once per
    cluster (on an H100; on a 2-core CPU it was 1.5x slower too), and a scatter-add into
    k bins queues each bin's atomic updates one after another on a GPU. Float32 adds, not
    a matmul: by default JAX may run a float32 matmul in TF32 on a GPU."""
    if counts is None:
        count = jnp.stack([(labels == j).sum(dtype=jnp.int32) for j in range(k)])
    else:
        count = jnp.stack([jnp.where(labels == j, counts, 0).sum() for j in range(k)])
    if values is None:
        return count, None
    if counts is not None:
        values = values * counts.astype(jnp.float32)
    return count, jnp.stack([jnp.where(labels == j, values, 0.0).sum() for j in range(k)])


def _cluster_sizes(labels, k: int, counts=None):
    """Pixels per cluster, `(k,)` int32 (`_cluster_sums`' counts)."""
    return _cluster_sums(labels, k, counts=counts)[0]


def _airlight(frame, dark, fraction: float):
    """l per channel, float32: the brightest value of each channel among the top `fraction`
    pixels of the dark channel `dark` `(H, W)`, lax.top_k's choice of them (the n_top
    largest, ties to the lower raster index).

    `frame` is `(H, W, C)`, uint8 as it came with `dark` its uint8 levels, or float in
    [0, 1] with `dark` float32. A uint8 dark channel holds only 256 levels, so on a GPU
    `_airlight_levels` finds the same pixels without a sort, and takes their maxima in
    uint8 (1 byte a value, not 4; the conversion is monotone, so the max converts to the
    same float). On a CPU top_k stays: its sort is cheap there (2.5 ms per 640x480 frame
    on 2 cores)."""
    h, w, c = frame.shape
    n_top = max(1, int(round(fraction * h * w)))

    def by_sort():  # in float32: XLA's CPU top_k is 100x slower on integers
        _, top = lax.top_k(dark.ravel().astype(jnp.float32), n_top)
        return frame.reshape(-1, c)[top].max(0)

    if frame.dtype != jnp.uint8:
        return by_sort()
    levels = lambda: _airlight_levels(frame, dark, n_top)
    return as_float(lax.platform_dependent(cuda=levels, default=by_sort))


def _airlight_levels(frame, levels, n_top: int):
    """`_airlight`'s brightest values, in `frame`'s dtype, from integer dark-channel levels
    0..255 `(H, W)`, with no sort and no scatter:
    - the level t of the n_top-th largest pixel, bit by bit from the top: t is the largest
      level with at least n_top pixels at or above it, and each of its 8 bits is one count;
    - every pixel above t;
    - then the ties at t in raster order: whole rows by their counts, and the one row where
      the count runs out by ranks.
    On a GPU each count is one fused reduction; a 256-bin histogram was a scatter whose
    atomics on the few levels of a dark frame queue up (3 us of method a per 640x480 frame
    on an H100, and the sort it replaced 19 us)."""
    t = jnp.zeros((), levels.dtype)
    for bit in (128, 64, 32, 16, 8, 4, 2, 1):
        enough = (levels >= (t | bit)).sum(dtype=jnp.int32) >= n_top
        t = jnp.where(enough, t | bit, t)
    above = levels > t
    tie = levels == t
    wanted = n_top - above.sum(dtype=jnp.int32)  # ties at t to take, >= 1
    per_row = tie.sum(1, dtype=jnp.int32)
    before = jnp.cumsum(per_row) - per_row  # ties in the rows above
    whole = before + per_row <= wanted
    last = jnp.argmin(whole)  # the first row not taken whole (0 when all are)
    row_tie = tie[last]
    rank = jnp.cumsum(row_tie) - row_tie
    left = jnp.where(whole[last], 0, wanted - before[last])
    return jnp.maximum(_masked_max(frame, above | (tie & whole[:, None])),
                       _masked_max(frame[last][None], (row_tie & (rank < left))[None]))


def _masked_max(frame, take):
    """Per channel, the max of `frame` `(H, W, C)` over the pixels where `take` `(H, W)`;
    the dtype's lowest value where none. First a column reduction of the `(H, W * C)` view,
    then the `(W, C)` maxima: reducing the two major axes of `(H, W, C)` at once keeps only
    C outputs and runs slowly on a GPU (7 us per 640x480 frame on an H100). The barrier
    keeps XLA from merging the two reductions back into that one."""
    h, w, c = frame.shape
    flat = jnp.where(jnp.repeat(take, c, axis=1), frame.reshape(h, w * c),
                     _extreme(frame.dtype, high=False))
    return lax.optimization_barrier(flat.max(0)).reshape(w, c).max(0)


def _depth_core(params: DepthParams, image) -> DepthResult:
    raw, usable = usable_image(image)
    if raw.dtype != jnp.uint8:
        return _depth_pixels(params, as_float(raw), usable)
    frame = raw.reshape(raw.shape[:2] + (-1,))
    # ranks in uint16 on a GPU (6% faster there than int32); a CPU's uint16 window
    # reductions ran 1.6x slower than its int32 ones
    in_dtype = lambda dtype: lambda: _depth_levels(params, frame, usable, dtype)
    return lax.platform_dependent(cuda=in_dtype(jnp.uint16), default=in_dtype(jnp.int32))


def _depth_pixels(params: DepthParams, frame, usable) -> DepthResult:
    """Method a as the module doc writes it, on a float `(H, W, C)` frame in [0, 1] (or a
    uint8 one: then the airlight is found on its levels, as `_depth_levels` finds it)."""
    image = as_float(frame)
    dark = dark_channel(image, params.patch)
    if frame.dtype == jnp.uint8:  # back to the exact levels: dark = level / 255
        dark = jnp.round(dark * 255.0).astype(jnp.uint8)
    light = jnp.maximum(_airlight(frame, dark, params.airlight_fraction), 1e-3)
    transmission = 1.0 - params.omega * dark_channel(image / light, params.patch)
    transmission = jnp.clip(transmission, params.t_min, 1.0)
    depth = -jnp.log(transmission) / params.scattering
    closed = grey_closing(depth, params.closing_size)
    centres, labels = kmeans_1d(closed, params.k, params.iterations)
    counts = _cluster_sizes(labels, params.k)
    far = jnp.argmin(jnp.where(counts > 0, centres, jnp.inf))
    contrast = (closed.max() > closed.min()) & usable
    return _result(params, depth, closed, labels.reshape(closed.shape) == far, centres, light,
                   contrast)


def _depth_levels(params: DepthParams, frame, usable, rank_dtype=jnp.int32) -> DepthResult:
    """Method a on a uint8 `(H, W, C)` frame, computed on the ranks of the values its maps
    can take, and its K-means on their histogram.

    The second dark channel takes at most 256 C values, level u of channel c over l_c, and
    eq. 1 and 2 map them to depths by a non-decreasing function. So each pixel carries the
    rank of its value among those (`rank_dtype`), the min filters and the closing run on ranks
    (the min or max of depths is the depth of the min or max rank), and Lloyd's steps run
    on the 256 C bins of the closed map's ranks: one pass over the pixels for the
    histogram, instead of one per iteration over float32 maps (BENCHMARKS.md, "method a on
    ranks"). The depths are made non-decreasing in rank by a running maximum, which only
    changes a depth where float32's log is not monotone. The same maps and centres as
    `_depth_pixels` to float32 rounding (the sums add in another order)."""
    light, ranked, dark, closed = _closed_ranks(params, frame, rank_dtype)
    depth_of = _depth_of(params, ranked)
    counts = level_histogram(closed, ranked.size)
    centres, labels = kmeans_1d(depth_of, params.k, params.iterations, counts)
    sizes = _cluster_sizes(labels, params.k, counts)
    far = jnp.argmin(jnp.where(sizes > 0, centres, jnp.inf))
    present = counts > 0
    contrast = ((jnp.where(present, depth_of, -jnp.inf).max()
                 > jnp.where(present, depth_of, jnp.inf).min()) & usable)
    return _result(params, depth_of[dark], depth_of[closed], (labels == far)[closed], centres,
                   light, contrast)


def _closed_ranks(params: DepthParams, frame, rank_dtype=jnp.int32):
    """Method a's maps on ranks, up to the closing: (airlight (C,), the ranked values
    (256 C,), the second dark channel's ranks and their closing, `(H, W)` each)."""
    levels = _min_filter(frame.min(-1), params.patch)  # the dark channel, as uint8 levels
    light = jnp.maximum(_airlight(frame, levels, params.airlight_fraction), 1e-3)
    ranked, rank_of = _ranks(light, rank_dtype)
    dark = _min_filter(_pixel_ranks(frame, rank_of), params.patch)
    return light, ranked, dark, grey_closing(dark, params.closing_size)


def _ranks(light, dtype=jnp.int32):
    """The 256 C values u / 255 / l_c the second dark channel can take, ascending, and the
    rank of each in `dtype`, `(C * 256,)` indexed by 256 c + u."""
    values = ((jnp.arange(256, dtype=jnp.float32) / 255.0)[None, :] / light[:, None]).ravel()
    order = jnp.argsort(values)
    n = values.size
    return values[order], jnp.zeros(n, dtype).at[order].set(jnp.arange(n, dtype=dtype))


def _pixel_ranks(frame, rank_of):
    """`(H, W)`: the rank of each pixel's least value over l, the least of its channels'."""
    return rank_of[frame.astype(jnp.int32) + 256 * jnp.arange(frame.shape[-1])].min(-1)


def _depth_of(params: DepthParams, ranked):
    """Eq. 1 and eq. 2 on the ranked values; non-decreasing (see `_depth_levels`)."""
    transmission = jnp.clip(1.0 - params.omega * ranked, params.t_min, 1.0)
    return lax.cummax(-jnp.log(transmission) / params.scattering)


def _result(params: DepthParams, depth, closed, mask, centres, light, contrast) -> DepthResult:
    """The far cluster's centroid, the rate and the result."""
    h, w = mask.shape
    xs, ys = pixel_grid(h, w)
    n = jnp.maximum(mask.sum(), 1).astype(jnp.float32)
    sx = jnp.where(contrast, (xs * mask).sum() / n, w / 2.0)
    sy = jnp.where(contrast, (ys * mask).sum() / n, h / 2.0)
    alpha = w if params.alpha is None else params.alpha
    rate, valid = _rate.gate(
        _rate.centroid_to_yaw_rate(sx, alpha, params.beta, params.max_yaw_rate), contrast, params)
    return DepthResult(
        sx=sx, sy=sy, yaw_rate=rate, valid=valid, depth=depth,
        closed=closed, mask=mask, centres=centres, airlight=light,
    )


def depth_heading(params: DepthParams, image) -> DepthResult:
    """Method a on `(H, W)`, `(..., H, W, 1)` or `(..., H, W, 3)` images (uint8 or float).

    Returns a `DepthResult` with the image's leading batch dims.
    """
    check_params(params, "depth")
    _, (h, w, *_) = split_batch(image)
    if min(h, w) < max(params.patch, params.closing_size) // 2 + 1:
        raise ValueError(f"image of {h}x{w} is smaller than the filter radius "
                         f"(patch {params.patch}, closing {params.closing_size})")
    return map_images(lambda im: _depth_core(params, im), image)
