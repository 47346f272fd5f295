"""Method a: single-image depth by the dark channel prior (paper section 2.2.1).

    dark channel (min over RGB, then a patch x patch min filter)
      -> atmospheric light l (brightest image values among the top 0.1% of the dark channel)
      -> transmission T = 1 - omega * darkchannel(I / l), clipped to [t_min, 1]   (eq. 1)
      -> depth D = -ln(T) / theta                                               (eq. 2)
      -> grey closing of D -> 1-D K-means on its values (fixed K and iterations)
      -> the cluster of minimum mean (the farthest) -> centroid of its pixels (sx, sy)

Orientation in a self-lit tunnel (far = dark). In daylight haze, airlight grows with
distance, so D grows with distance and far reads bright. Underground the only light is
the MAV's own LEDs: returned light falls off with distance, far pixels are black, their
dark channel is ~0, T ~ 1 and D ~ 0. The DCP map is therefore DARK where the tunnel is
far and bright on the lit walls nearby; it is better read as "how much light comes back"
than as metric depth. The paper picks the cluster of minimum mean intensity as the one
"at maximum distance from the camera", which is exactly this orientation, and so do we.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import lax

from jaxheading import rate as _rate
from jaxheading._image import (
    as_float,
    map_images,
    pixel_grid,
    split_batch,
    usable_image,
)
from jaxheading.params import params_class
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
    reflected samples already lie inside the clipped window.
    """
    if size == 1:
        return x
    pad = size // 2
    for axis in (0, 1):
        dims = [1, 1]
        dims[axis] = size
        padding = [(0, 0), (0, 0)]
        padding[axis] = (pad, pad)
        x = lax.reduce_window(x, init, op, tuple(dims), (1, 1), padding)
    return x


def _min_filter(x, size: int):
    return _window_reduce(x, size, lax.min, jnp.inf)


def _max_filter(x, size: int):
    return _window_reduce(x, size, lax.max, -jnp.inf)


def dark_channel(image, patch: int = 15):
    """Min over channels, then a patch x patch min filter: `(H, W[, C])` -> `(H, W)` float32.

    Equals `scipy.ndimage.minimum_filter(image.min(-1), size=patch)`.
    """
    image = jnp.asarray(image, jnp.float32)
    per_pixel = image.min(-1) if image.ndim == 3 else image
    return _min_filter(per_pixel, patch)


def grey_closing(x, size: int):
    """Grey closing (dilation then erosion) by a flat square; equals scipy's grey_closing."""
    return _min_filter(_max_filter(jnp.asarray(x, jnp.float32), size), size)


def kmeans_1d(values, k: int, iterations: int):
    """Lloyd's K-means on a flat array of scalars; deterministic.

    Init: centres evenly spaced at the (j + 0.5) / k points of [min, max]. Each iteration
    assigns to the nearest centre (ties to the lower index) and moves every non-empty
    cluster to its mean; an empty cluster keeps its centre.
    Returns (centres (k,), labels (n,) int32).
    """
    values = jnp.asarray(values, jnp.float32).ravel()
    lo, hi = values.min(), values.max()
    centres = lo + (hi - lo) * (jnp.arange(k, dtype=jnp.float32) + 0.5) / k

    def step(centres, _):
        count, total = _cluster_sums(_nearest(values, centres), k, values)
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


def _cluster_sums(labels, k: int, values=None):
    """Per cluster j < k: the count of `labels == j`, `(k,)` int32, and the float32 sum of
    `values` there, `(k,)` (None without `values`).

    One sum per cluster: a sum over an `(n, k)` comparison read the pixels once per
    cluster (on an H100; on a 2-core CPU it was 1.5x slower too), and a scatter-add into
    k bins queues each bin's atomic updates one after another on a GPU. Float32 adds, not
    a matmul: by default JAX may run a float32 matmul in TF32 on a GPU."""
    count = jnp.stack([(labels == j).sum(dtype=jnp.int32) for j in range(k)])
    if values is None:
        return count, None
    return count, jnp.stack([jnp.where(labels == j, values, 0.0).sum() for j in range(k)])


def _cluster_sizes(labels, k: int):
    """Pixels per cluster, `(k,)` int32 (`_cluster_sums`' counts)."""
    return _cluster_sums(labels, k)[0]


def _airlight(frame, dark, fraction: float):
    """l per channel, float32: the brightest value of each channel among the top `fraction`
    pixels of the dark channel `dark` (float32 `(H, W)`), lax.top_k's choice of them (the
    n_top largest, ties to the lower raster index).

    `frame` is `(H, W, C)`, uint8 as it came or float in [0, 1]. A uint8 frame's dark
    channel holds only the 256 values u / 255, so on a GPU `_airlight_levels` finds the
    same pixels without a sort, and takes their maxima in uint8 (1 byte a value, not 4;
    the conversion is monotone, so the max converts to the same float). On a CPU top_k
    stays: its sort is cheap there (2.5 ms per 640x480 frame on 2 cores)."""
    h, w, c = frame.shape
    n_top = max(1, int(round(fraction * h * w)))

    def by_sort():
        _, top = lax.top_k(dark.ravel(), n_top)
        return frame.reshape(-1, c)[top].max(0)

    if frame.dtype != jnp.uint8:
        return by_sort()
    # the levels in uint8: each of the 8 counts below reads them again (4 bytes each was
    # a quarter of the airlight's time on an H100)
    levels = lambda: _airlight_levels(frame, jnp.round(dark * 255.0).astype(jnp.uint8), n_top)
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
    low = (-jnp.inf if jnp.issubdtype(frame.dtype, jnp.floating)
           else jnp.iinfo(frame.dtype).min)
    flat = jnp.where(jnp.repeat(take, c, axis=1), frame.reshape(h, w * c),
                     jnp.array(low, frame.dtype))
    return lax.optimization_barrier(flat.max(0)).reshape(w, c).max(0)


def _depth_core(params: DepthParams, image) -> DepthResult:
    raw, usable = usable_image(image)
    image = as_float(raw)  # (H, W, C)
    h, w, _ = image.shape
    frame = raw.reshape(image.shape) if raw.dtype == jnp.uint8 else image  # uint8 as it came
    dark = dark_channel(image, params.patch)
    light = jnp.maximum(_airlight(frame, dark, params.airlight_fraction), 1e-3)
    transmission = 1.0 - params.omega * dark_channel(image / light, params.patch)
    transmission = jnp.clip(transmission, params.t_min, 1.0)
    depth = -jnp.log(transmission) / params.scattering
    closed = grey_closing(depth, params.closing_size)
    centres, labels = kmeans_1d(closed, params.k, params.iterations)
    counts = _cluster_sizes(labels, params.k)
    far = jnp.argmin(jnp.where(counts > 0, centres, jnp.inf))
    mask = (labels == far).reshape(h, w)
    xs, ys = pixel_grid(h, w)
    n = jnp.maximum(mask.sum(), 1).astype(jnp.float32)
    contrast = (closed.max() > closed.min()) & usable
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
    _, (h, w, *_) = split_batch(image)
    if min(h, w) < max(params.patch, params.closing_size) // 2 + 1:
        raise ValueError(f"image of {h}x{w} is smaller than the filter radius "
                         f"(patch {params.patch}, closing {params.closing_size})")
    return map_images(lambda im: _depth_core(params, im), image)
