"""The four heading estimators in NumPy: what the onboard computer runs, with no JAX.

Each function takes one image `(H, W)`, `(H, W, 1)` or `(H, W, 3)` (uint8 in [0, 255] or
float in [0, 1], as `jaxheading._image`) or one scan, a settings dict (the fields of the
JAX estimator's params dataclass) and returns `(value, diagnostics)`:

    depth_centroid    method a, sx in px      jaxheading.depth.depth_heading
    contour_centroid  method b, sx in px      jaxheading.contour.contour_heading
    cnn_centroid      method c, sx in [0, 1]  jaxheading.cnn.cnn_heading
    lidar_yaw_rate    method d, rad/s         jaxheading.lidar.lidar_heading
    centroid_to_yaw_rate                      jaxheading.rate.centroid_to_yaw_rate

They repeat the JAX code's float32 arithmetic step by step, including two rewrites XLA
makes when it compiles for the CPU (a division by a constant or by a broadcast scalar
becomes a multiplication by its reciprocal, folded with other constant factors; `a - b * c`
becomes one fused multiply-add), so that the discrete decisions come out the same: grey
levels, Otsu levels, dark masks, components and boxes, airlight pixels, K-means cells and
lidar sector membership. Not bit for bit: sums (XLA's float32 reductions run in an order
of their own, which even changes with the batch size; ours run in float64), XLA's float32
log / sin / cos / atan2 (a few ulp from the correctly rounded values NumPy gives) and the
CNN's matmuls. Centroids agree to ~1e-5 px, CNN outputs to ~1e-6 and yaw rates to ~1e-7
rad/s: tests/runtime/test_runtime_parity.py holds them to 1e-3 px, 1e-5 and 1e-6 rad/s.

Nothing here imports JAX: this module and `jaxheading.runtime.resize` need only NumPy.
"""

from __future__ import annotations

import math
import operator

import numpy as np

from jaxheading.runtime import conventions, schema
from jaxheading.runtime.resize import resize_area

__all__ = ["grey_levels", "centroid_to_yaw_rate", "lidar_yaw_rate", "depth_centroid",
           "depth_step", "contour_step", "cnn_step", "lidar_step",
           "contour_centroid", "cnn_centroid"]

_F32 = np.float32
_GREY_WEIGHTS, _GREY_SHIFT = conventions.GREY_WEIGHTS, conventions.GREY_SHIFT
_TINY, _EDGE_TOL, _BIG = conventions.TINY, conventions.EDGE_TOL, conventions.BIG
_MIN_VECTOR, _CANCEL = conventions.MIN_VECTOR, conventions.CANCEL
_CONTOUR_MODES = schema.CONTOUR_MODES


def _fma(a, b, c):
    """float32 a * b + c rounded once, as XLA's fused multiply-add (the float64 product of
    two float32 values is exact; only a 2^-29 chance of a double-rounding difference)."""
    a, b, c = (np.asarray(v, np.float64) for v in (a, b, c))
    return (a * b + c).astype(_F32)


def _setting(settings: dict, *names):
    missing = [n for n in names if n not in settings]
    if missing:
        raise KeyError(f"settings lack {missing}; got {sorted(settings)}")
    return [settings[n] for n in names]


# --------------------------------------------------------------------------- images


def _check_image(image) -> np.ndarray:
    image = np.asarray(image)
    if not (image.dtype == np.uint8 or np.issubdtype(image.dtype, np.floating)):
        raise TypeError(f"image must be uint8 in [0, 255] or float in [0, 1], got {image.dtype}")
    if not (image.ndim == 2 or (image.ndim == 3 and image.shape[-1] in (1, 3))):
        raise ValueError(f"image must be (H, W), (H, W, 1) or (H, W, 3); got {image.shape}")
    if image.shape[0] < 2 or image.shape[1] < 2:
        raise ValueError(f"image must be at least 2x2 pixels, got shape {image.shape}")
    if image.dtype != np.uint8:  # as JAX takes it: float32, so 1e300 is inf (not finite)
        with np.errstate(over="ignore"):
            image = image.astype(_F32, copy=False)
    return image


def _usable_image(image):
    """(image, usable), as `jaxheading._image.usable_image`: a float image with NaN or inf,
    or a pixel outside [0, 1] by more than half a grey level, is no measurement; it is
    estimated with the non-finite pixels at 0 (as JAX does, so the diagnostics agree) and
    reported invalid."""
    if image.dtype == np.uint8:
        return image, True
    if conventions.usable_pixels(image, np).all():  # the common case: one pass
        return image, True
    finite = np.isfinite(image)
    return (image if finite.all() else np.where(finite, image, image.dtype.type(0))), False


def grey_levels(image) -> np.ndarray:
    """Grey levels 0..255, `(H, W)` int32, bit-identical to `jaxheading._image.grey_levels`.

    Float input is quantised first, round(255 * clip(x, 0, 1)) in float32 (JAX runs float64
    as float32), so a float image and its uint8 twin give the same levels.
    """
    image = _check_image(image)
    if image.dtype == np.uint8:
        levels = image.astype(np.int32)
    else:
        x = np.clip(image.astype(_F32), _F32(0), _F32(1))
        # NaN -> 0: XLA's float -> int conversion does that, NumPy's gives INT_MIN.
        levels = np.nan_to_num(np.round(x * _F32(255)), nan=0.0).astype(np.int32)
    if levels.ndim == 2:
        return levels
    if levels.shape[-1] == 1:
        return levels[..., 0]
    wr, wg, wb = _GREY_WEIGHTS
    total = levels[..., 0] * wr + levels[..., 1] * wg + levels[..., 2] * wb
    return (total + (1 << (_GREY_SHIFT - 1))) >> _GREY_SHIFT


def _as_float(image) -> np.ndarray:
    """`(H, W, C)` float32 in [0, 1], as `jaxheading._image.as_float` under jit."""
    image = _check_image(image)
    if image.dtype == np.uint8:
        x = image.astype(_F32) * _F32(1 / 255)  # XLA's x / 255 is x * (1 / 255)
    else:
        x = np.clip(image.astype(_F32), _F32(0), _F32(1))
    return x[..., None] if x.ndim == 2 else x


def _channel_min(x):
    # Channel by channel: np.min(axis=-1) over a 3-long axis is 30x slower.
    out = x[..., 0]
    for i in range(1, x.shape[-1]):
        out = np.minimum(out, x[..., i])
    return out


# --------------------------------------------------------------------------- yaw rate


def centroid_to_yaw_rate(sx, alpha, beta, max_yaw_rate):
    """Yaw rate (rad/s, REP-103: + turns left) from a centroid x, as `jaxheading.rate`.

    psi_dot = clip(-(sx / alpha - 0.5) / beta, +-max_yaw_rate), float32, any shape of sx;
    sx in px with alpha the image width, or sx in [0, 1] with alpha = 1 (the CNN); 0 (no
    command) where sx is not finite.
    """
    schema.check_rate(alpha, beta, max_yaw_rate)
    sx = np.asarray(sx, _F32)
    s = sx / np.maximum(_F32(alpha), _F32(_TINY))
    with np.errstate(invalid="ignore"):
        rate = -(s - _F32(0.5)) / np.maximum(_F32(beta), _F32(_TINY))
    limit = _F32(max_yaw_rate)
    return np.where(np.isfinite(sx), np.clip(rate, -limit, limit), _F32(0))


# --------------------------------------------------------------------------- method d


def _masked_median(values, mask, window: int):
    """Median over a circular window of beams; excluded beams do not vote (jaxheading.lidar)."""
    half, n = window // 2, values.shape[0]
    idx = (np.arange(n)[:, None] + np.arange(-half, half + 1)[None, :]) % n
    v, m = values[idx], mask[idx]
    count = m.sum(-1)
    ordered = np.sort(np.where(m, v, _F32(_BIG)), axis=-1)
    lo = np.clip((count - 1) // 2, 0, window - 1)
    hi = np.clip(count // 2, 0, window - 1)
    take = lambda k: np.take_along_axis(ordered, k[:, None], axis=-1)[:, 0]
    med = _F32(0.5) * (take(lo) + take(hi))
    keep = count > 0
    return np.where(keep, med, _F32(0)), keep


def lidar_yaw_rate(ranges, angles, settings: dict):
    """Method d on one scan: yaw rate (rad/s) and diagnostics.

    Args:
      ranges: `(N,)` metres (inf / 0 / > range_max: no return; NaN, negative and
        0 < r < range_min: excluded; as `jaxheading.lidar`).
      angles: `(N,)` body-frame CCW beam angles, radians; a NaN / inf angle excludes its beam,
        and finite ones that are no 2D lidar's sweep (`conventions.sweep_angles_ok`) make
        the scan invalid.
      settings: the fields of `jaxheading.lidar.LidarParams`.
    Returns:
      (rate, diag): rate a float, 0.0 when no usable beam; diag holds valid, heading (rad),
      n_beams and the body-frame sector vectors d_centre, d_left, d_right, d_sum (2,) in m.
    """
    (theta_geom, centre, left, right, range_min, range_max, max_rate, window) = _setting(
        settings, "theta_geom", "centre_sector", "left_sector", "right_sector", "range_min",
        "range_max", "max_yaw_rate", "median_window")
    ranges = np.asarray(ranges, _F32)  # JAX runs float64 (and ints) as float32
    angles = np.asarray(angles, _F32)
    if ranges.ndim != 1 or ranges.size < 1 or angles.shape != ranges.shape:
        raise ValueError(f"ranges and angles must be (N,), got {ranges.shape}, {angles.shape}")
    window = operator.index(window)  # an int (NumPy's too, from a bundle), not 3.0
    if window < 1 or window % 2 != 1:
        raise ValueError(f"median_window must be an odd int >= 1, got {window!r}")
    if window > ranges.size:
        raise ValueError(f"median_window {window} exceeds the {ranges.size} beams of the scan")
    flush = lambda x: conventions.flush_subnormal(np.asarray(x, _F32), np)  # as XLA reads them
    ranges, range_min, range_max = flush(ranges), flush(range_min), flush(range_max)
    no_return = (ranges == np.inf) | (ranges == 0) | (ranges > range_max)
    aimed = np.isfinite(angles)  # a beam with a NaN / inf angle has no direction: excluded
    usable = (no_return | ((ranges >= range_min) & (ranges <= range_max))) & aimed
    r = np.where(usable, np.where(no_return, range_max, ranges), _F32(0))
    raw_angles, angles = angles, np.where(aimed, angles, _F32(0))
    if window > 1:
        r, usable = _masked_median(r, usable, window)
        usable &= aimed  # the median fills a range, never a direction
    # Wrap to [-pi, pi) in float32 as jitted JAX does it: / (2 pi) becomes * (1 / (2 pi)).
    two_pi = _F32(2 * math.pi)
    theta = angles - two_pi * np.floor((angles + _F32(math.pi)) * (_F32(1) / two_pi))

    def inside(sector):  # the edges in float32, like the traced params
        lo, hi = _F32(sector[0]), _F32(sector[1])
        return (theta >= lo - _F32(_EDGE_TOL)) & (theta <= hi + _F32(_EDGE_TOL))

    in_c = inside(centre)
    in_l = inside(left) & ~in_c
    in_r = inside(right) & ~in_c & ~in_l
    # The sums in float64: the masks above are what must match bit for bit.
    t64, r64 = theta.astype(np.float64), r.astype(np.float64)
    xy = np.stack([r64 * np.cos(t64), r64 * np.sin(t64)], axis=-1)
    d_c, d_l, d_r = (xy[member & usable].sum(0) for member in (in_c, in_l, in_r))
    d = d_c + d_l + d_r
    counted = (in_c | in_l | in_r) & usable
    n_beams = int(counted.sum())
    noise = _MIN_VECTOR + _CANCEL * float(r64[counted].sum())  # below it d is rounding
    valid = (n_beams > 0 and (abs(d[0]) + abs(d[1])) > noise
             and bool(conventions.sweep_angles_ok(raw_angles, aimed, np)))
    heading = math.atan2(d[1], d[0]) if valid else 0.0
    rate = float(np.clip(heading / max(float(theta_geom), _TINY), -max_rate, max_rate))
    diag = {"valid": valid, "heading": heading, "n_beams": n_beams, "d_centre": d_c,
            "d_left": d_l, "d_right": d_r, "d_sum": d}
    return (rate if valid else 0.0), diag


# --------------------------------------------------------------------------- method a


def _running(x, size: int, op, axis: int):
    """`op` over windows of `size` samples along `axis` (0 or 1), clipped at the ends.

    Repeating the border samples leaves a min / max over the clipped window (edge =
    nearest) unchanged. The window grows by doubling (spans 1, 2, 4, 8, then two
    overlapping spans of 8 cover 15): 4 passes for size 15 instead of 14.
    """
    cut = (lambda a, lo, hi: a[lo:hi]) if axis == 0 else (lambda a, lo, hi: a[:, lo:hi])
    n, pad = x.shape[axis], size // 2
    first, last = cut(x, 0, 1), cut(x, n - 1, n)
    acc = np.concatenate([np.repeat(first, pad, axis), x, np.repeat(last, pad, axis)], axis)
    span = 1
    while 2 * span <= size:
        m = acc.shape[axis] - span
        acc = op(cut(acc, 0, m), cut(acc, span, span + m))
        span *= 2
    return op(cut(acc, 0, n), cut(acc, size - span, size - span + n))


def _window_reduce(x, size: int, op):
    """size x size `op` (np.minimum / np.maximum) over the clipped window, separable, as
    `jaxheading.depth._window_reduce` (exact: a min / max of the same float32 values)."""
    if size == 1:
        return x
    return _running(_running(x, size, op, 0), size, op, 1)


def _min_filter(x, size: int):
    return _window_reduce(x, size, np.minimum)


def _max_filter(x, size: int):
    return _window_reduce(x, size, np.maximum)


def _top_k_indices(values, k: int):
    """Indices of the k largest values, ties to the lower index (as `jax.lax.top_k`)."""
    cut = np.partition(values, values.size - k)[values.size - k]  # the k-th largest
    above = np.flatnonzero(values > cut)
    level = np.flatnonzero(values == cut)[: k - above.size]
    return np.concatenate([above, level])


def _assign(values, centres):
    """Nearest centre by float32 |v - c|, ties to the lower index (jnp.argmin's rule)."""
    best = np.abs(values - centres[0])
    labels = np.zeros(values.shape, np.int32)
    for j in range(1, centres.size):
        dist = np.abs(values - centres[j])
        labels[dist < best] = j
        best = np.minimum(best, dist)
    return labels


def _kmeans_1d(values, k: int, iterations: int):
    """Lloyd's K-means as `jaxheading.depth.kmeans_1d`, run on the distinct values.

    Every pixel of one value lands in the same cluster, so the distinct values and their
    counts (one sort) carry all the information: the 10 iterations cost nothing.
    Returns (centres (k,) float32, labels of `values`).
    """
    distinct, counts = np.unique(values, return_counts=True)
    lo, hi = distinct[0], distinct[-1]
    # lo + (hi - lo) * (j + 0.5) / k, as XLA computes it: / k -> * (1 / k), then one fma.
    spread = (hi - lo) * (np.arange(k, dtype=_F32) + _F32(0.5))
    centres = _fma(spread, _F32(1) / _F32(k), lo)
    for _ in range(iterations):
        cell = _assign(distinct, centres)
        count = np.bincount(cell, weights=counts, minlength=k)
        total = np.bincount(cell, weights=counts * distinct.astype(np.float64), minlength=k)
        mean = total.astype(_F32) / np.maximum(count, 1).astype(_F32)
        centres = np.where(count > 0, mean, centres)
    return centres, _assign(values, centres)


def _centroid(mask):
    """(sx, sy, n) of a mask's pixel centres (i + 0.5), exact: integer sums in float64."""
    cols, rows = mask.sum(0), mask.sum(1)
    n = int(cols.sum())
    if n == 0:
        return math.nan, math.nan, 0
    sx = float(cols @ (np.arange(cols.size) + 0.5)) / n
    sy = float(rows @ (np.arange(rows.size) + 0.5)) / n
    return sx, sy, n


def depth_centroid(image, settings: dict):
    """Method a on one image: the far cluster's centroid x (px, continuous) and diagnostics.

    settings: the fields of `jaxheading.depth.DepthParams` (beta, alpha, max_yaw_rate are
    not used here). diag: sy (px), valid (False for a constant closed depth map or a
    non-finite or out-of-range pixel: then sx, sy are the image centre), airlight (C,),
    centres (K,) float32, far (index of the far cluster), mask (H, W) bool (its pixels),
    closed (H, W) float32 (what is clustered).
    """
    omega, t_min, scattering, patch, closing, k, iterations, fraction = _setting(
        settings, "omega", "t_min", "scattering", "patch", "closing_size", "k", "iterations",
        "airlight_fraction")
    raw, usable = _usable_image(_check_image(image))
    image = _as_float(raw)
    h, w, c = image.shape
    if min(h, w) < max(patch, closing) // 2 + 1:
        raise ValueError(f"image of {h}x{w} is smaller than the filter radius "
                         f"(patch {patch}, closing {closing})")
    dark = _min_filter(_channel_min(image), patch)
    n_top = max(1, int(round(fraction * h * w)))
    light = image.reshape(-1, c)[_top_k_indices(dark.ravel(), n_top)].max(0)
    light = np.maximum(light, _F32(1e-3))
    # XLA computes image / light as image * (1 / light), and for uint8 input folds the
    # 1 / 255 of _as_float into that per-channel factor: u8 * ((1 / light) * (1 / 255)).
    if raw.dtype == np.uint8:
        scaled = raw.reshape(h, w, c).astype(_F32) * ((_F32(1) / light) * _F32(1 / 255))
    else:
        scaled = image * (_F32(1) / light)
    dark = _min_filter(_channel_min(scaled), patch)
    # 1 - omega * dc is one fma in XLA. XLA's float32 log is a few ulp off in places, ours
    # is correctly rounded (through float64): the depth maps agree to ~1e-7, not exactly.
    transmission = np.clip(_fma(-_F32(omega), dark, _F32(1)), _F32(t_min), _F32(1))
    depth = (-np.log(transmission.astype(np.float64))).astype(_F32)
    depth = depth * (_F32(1) / _F32(scattering))
    closed = _min_filter(_max_filter(depth, closing), closing)
    centres, labels = _kmeans_1d(closed.ravel(), k, iterations)
    counts = np.bincount(labels, minlength=k)
    far = int(np.argmin(np.where(counts > 0, centres, np.inf)))
    mask = (labels == far).reshape(h, w)
    valid = bool(closed.max() > closed.min()) and usable
    sx, sy, _ = _centroid(mask)
    if not valid:
        sx, sy = w / 2.0, h / 2.0
    diag = {"sy": sy, "valid": valid, "airlight": light, "centres": centres, "far": far,
            "mask": mask, "closed": closed}
    return sx, diag


# --------------------------------------------------------------------------- method b


def _otsu(hist):
    """(threshold, has two levels) of a 256-bin histogram, as jaxheading.contour's float32
    score a^2 / (w1 w2), a = N (s1 - q w1) - r w1; first maximum wins."""
    level = np.arange(256, dtype=np.int64)
    w1 = np.cumsum(hist)
    s1 = np.cumsum(hist * level)
    n, s = max(int(w1[-1]), 1), int(s1[-1])
    q, r = s // n, s % n
    w2 = w1[-1] - w1
    exact = (s1 - q * w1).astype(_F32)
    w1f = w1.astype(_F32)
    a_over_n = _fma(-(_F32(r) / _F32(n)), w1f, exact)  # XLA fuses exact - (r/n) * w1
    ok = (w1 > 0) & (w2 > 0)
    denom = np.where(ok, w1f * w2.astype(_F32), _F32(1))
    score = np.where(ok, a_over_n * a_over_n / denom, _F32(-1))
    occupied = hist > 0
    two_levels = int(occupied.sum()) > 1
    return int(np.argmax(score) if two_levels else np.argmax(occupied)), two_levels


def _runs(mask):
    """Horizontal runs of a bool (H, W) mask in raster order: (first, last) inclusive,
    as flat indices into the mask padded with one False column on each side."""
    h, w = mask.shape
    padded = np.zeros((h, w + 2), np.int8)
    padded[:, 1:-1] = mask
    step = np.diff(padded.ravel())
    return np.flatnonzero(step == 1) + 1, np.flatnonzero(step == -1)


def _run_components(first, last, stride: int):
    """Root run of each run's 8-connected component: its first run in raster order.

    Runs a (row y) and b (row y + 1) touch when b starts at most one column right of a's
    end and ends at most one column left of a's start. Runs are sorted, so the runs of
    row y + 1 touching a form one index range, found by two binary searches. Then union
    find on the run graph, vectorised: hook every root onto the smallest root it touches,
    compress paths fully, repeat until no edge joins two roots.
    """
    lo = np.searchsorted(last, first + stride - 1, side="left")
    hi = np.searchsorted(first, last + stride + 1, side="right")
    count = np.maximum(hi - lo, 0)
    a = np.repeat(np.arange(first.size), count)
    b = np.repeat(lo - np.cumsum(count) + count, count) + np.arange(count.sum())
    parent = np.arange(first.size)
    while True:
        ra, rb = parent[a], parent[b]
        join = ra != rb
        if not join.any():
            return parent
        np.minimum.at(parent, np.maximum(ra, rb)[join], np.minimum(ra, rb)[join])
        while True:
            grand = parent[parent]
            if np.array_equal(grand, parent):
                break
            parent = grand


def contour_centroid(image, settings: dict):
    """Method b on one image: the largest dark region's centre x (px) and diagnostics.

    settings: the fields of `jaxheading.contour.ContourParams` (mode, band; beta, alpha and
    max_yaw_rate are not used here). The chosen region is the largest 8-connected one,
    the first in raster order on ties, as the JAX code. diag: sy, valid (False without two
    grey levels, without a region or with a non-finite or out-of-range pixel: sx, sy are
    then the image centre), threshold (int, dark is grey <= threshold), box (x0, y0, x1,
    y1) inclusive ints, area (px), mask (H, W) bool of the region.
    """
    mode, band = _setting(settings, "mode", "band")
    if mode not in _CONTOUR_MODES:
        raise ValueError(f"mode must be one of {_CONTOUR_MODES}, got {mode!r}")
    image, usable = _usable_image(_check_image(image))
    levels = grey_levels(image)
    h, w = levels.shape
    hist = np.bincount(levels.ravel(), minlength=256)
    threshold, valid = _otsu(hist)
    if mode == "otsu2":
        inner, split = _otsu(np.where(np.arange(256) <= threshold, hist, 0))
        threshold = inner if split else threshold
    dark = levels <= threshold
    if mode == "band":  # float32 comparison, as JAX's with the static band
        rows = np.arange(h, dtype=_F32) + _F32(0.5)
        dark &= (np.abs(rows - _F32(h / 2)) <= _F32(band * h / 2))[:, None]
    first, last = _runs(dark)
    stride = w + 2
    if first.size == 0:  # only possible in band mode; JAX's box of an empty region
        box, area, region = (0, 0, w - 1, h - 1), 0, np.zeros((h, w), bool)
        cx = cy = math.nan
    else:
        root = _run_components(first, last, stride)
        length = last - first + 1
        areas = np.bincount(root, weights=length, minlength=first.size)
        best = int(np.argmax(areas))  # first maximum: the first component in raster order
        sel = root == best
        f, g, n = first[sel], last[sel], length[sel]
        row, x0, x1 = f // stride, f % stride - 1, g % stride - 1
        box = (int(x0.min()), int(row.min()), int(x1.max()), int(row.max()))
        area = int(n.sum())
        if mode == "moments":  # sum of pixel centres i + 0.5 over each run, exact in float64
            cx = float((n * (x0 + x1 + 1)).sum()) / (2 * area)
            cy = float((n * (row + 0.5)).sum()) / area
        else:  # box centre in continuous coordinates: OpenCV's x + width / 2
            cx, cy = (box[0] + box[2] + 1) / 2.0, (box[1] + box[3] + 1) / 2.0
        edges = np.zeros(h * stride + 1, np.int8)  # paint the chosen runs back
        edges[f] = 1
        edges[g + 1] = -1
        region = np.cumsum(edges[:-1], dtype=np.int8).reshape(h, stride)[:, 1:-1] > 0
    valid = valid and area > 0 and usable
    sx, sy = (cx, cy) if valid else (w / 2.0, h / 2.0)
    diag = {"sy": sy, "valid": valid, "threshold": threshold, "box": box, "area": area,
            "mask": region}
    return sx, diag


# --------------------------------------------------------------------------- method c


def _conv_valid(x, kernel, bias):
    """'VALID' 2-D convolution (cross-correlation, as nnx.Conv) of (H, W, C) by an HWIO
    kernel: im2col via a strided view, then one float32 matmul."""
    kh, kw, cin, cout = kernel.shape
    windows = np.lib.stride_tricks.sliding_window_view(x, (kh, kw), axis=(0, 1))
    oh, ow = windows.shape[:2]  # windows: (oh, ow, C, kh, kw)
    cols = windows.reshape(oh * ow, cin * kh * kw)
    weights = kernel.transpose(2, 0, 1, 3).reshape(cin * kh * kw, cout)  # same (C, kh, kw)
    return (cols @ weights + bias).reshape(oh, ow, cout)


def _max_pool(x):
    """2x2 max-pool, stride 2, 'VALID' (an odd last row / column is dropped)."""
    h, w, c = x.shape
    return x[: h // 2 * 2, : w // 2 * 2].reshape(h // 2, 2, w // 2, 2, c).max(axis=(1, 3))


def cnn_centroid(image, weights: dict, arch: dict):
    """Method c on one image: sx in [0, 1] (0 = left edge) and diagnostics.

    The forward pass of `jaxheading.cnn.HeadingCNN` in float32, dropout off:
    grey -> area resize to arch['size'] -> / 255 -> [VALID conv + bias, ReLU, 2x2 max-pool]
    per width -> flatten (H, W, C) row-major -> dense + ReLU -> head -> sigmoid.
    weights: `jaxheading.cnn.weights_dict`'s keys (convs.i.kernel HWIO, convs.i.bias,
    dense.kernel (F, D), dense.bias, head.kernel (D, 1), head.bias); arch:
    `Architecture.to_dict()`. diag: sx (px of the input image), valid (False for a
    constant, non-finite or out-of-range image or a non-finite logit, as `jaxheading.cnn`:
    sx is then the image centre, 0.5).
    """
    image, usable = _usable_image(_check_image(image))
    size = int(arch["size"])
    width = image.shape[1]
    levels = grey_levels(image)
    x = resize_area(levels, size, size) * _F32(1 / 255)  # XLA's / 255
    x = x[..., None]
    get = lambda name: np.asarray(weights[name], _F32)
    with np.errstate(all="ignore"):  # NaN / inf weights: the logit says so, judged below
        for i in range(len(arch["widths"])):
            x = _max_pool(np.maximum(_conv_valid(x, get(f"convs.{i}.kernel"),
                                                 get(f"convs.{i}.bias")), 0))
        x = np.maximum(x.reshape(-1) @ get("dense.kernel") + get("dense.bias"), 0)
        z = float((x @ get("head.kernel") + get("head.bias"))[0])
    valid = usable and levels.max() > levels.min() and math.isfinite(z)
    if not valid:
        return 0.5, {"sx": 0.5 * width, "valid": False}
    e = math.exp(-abs(z))  # the stable sigmoid: math.exp overflows for z < -709
    sx = 1.0 / (1.0 + e) if z >= 0 else e / (1.0 + e)
    return sx, {"sx": sx * width, "valid": True}


# --------------------------------------------------------------------------- steps
# One signature for the registry (`schema.Method.numpy`): (reading, settings, weights) ->
# {"yaw_rate", "valid", "sx" | "heading", "diagnostics"}; the rate is 0 when not valid.


def _camera_step(sx_px: float, centroid: float, alpha: float, settings: dict, diag: dict):
    valid = bool(diag.get("valid", True)) and math.isfinite(sx_px)
    rate = float(centroid_to_yaw_rate(centroid, alpha, settings["beta"],
                                      settings["max_yaw_rate"]))
    return {"yaw_rate": rate if valid else 0.0, "valid": valid, "sx": sx_px,
            "diagnostics": dict(diag)}


def _image_alpha(image, settings: dict) -> float:
    return float(image.shape[1] if settings["alpha"] is None else settings["alpha"])


def depth_step(image, settings: dict, weights=None) -> dict:
    sx, diag = depth_centroid(image, settings)
    return _camera_step(float(sx), float(sx), _image_alpha(image, settings), settings, diag)


def contour_step(image, settings: dict, weights=None) -> dict:
    sx, diag = contour_centroid(image, settings)
    return _camera_step(float(sx), float(sx), _image_alpha(image, settings), settings, diag)


def cnn_step(image, settings: dict, weights: dict) -> dict:
    # The CNN's output is already normalised to [0, 1]: alpha = 1 (paper 2.2.4).
    unit, diag = cnn_centroid(image, weights["cnn"], settings["arch"])
    unit = float(unit)
    return _camera_step(unit * image.shape[1], unit, 1.0, settings, {**diag, "sx_unit": unit})


def lidar_step(scan, settings: dict, weights=None) -> dict:
    ranges, angles = scan
    rate, diag = lidar_yaw_rate(ranges, angles, settings)
    rate = float(rate)
    valid = bool(diag.get("valid", True)) and math.isfinite(rate)
    heading = diag.get("heading")
    return {"yaw_rate": rate if valid else 0.0, "valid": valid,
            "heading": None if heading is None else float(heading), "diagnostics": dict(diag)}
