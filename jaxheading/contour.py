"""Method b: darkness contour (paper section 2.2.2).

    grey -> Otsu threshold t* (256 bins) -> dark class (grey <= t*)
         -> 8-connected components -> largest by pixel area -> bounding box -> its centre

That is `mode="paper"`, the method as the paper states it. In a self-lit tunnel the dark
class often joins the unlit ceiling (or floor) to the far end, the largest region then
spans the frame and its box centre sticks near the image centre. Variants that fix it:

  - "moments": the region's moment centroid (mean pixel position) instead of its box;
  - "otsu2": a second Otsu level inside the dark class (grey <= t2 <= t*), so only the
    darkest pixels, the far end, form the region; then its box centre;
  - "band": only the horizontal band of `band` x image height around the centre row,
    where the far end of a level tunnel appears, then the box centre.

Everything here has a fixed shape: a 256-bin histogram, an `(H, W)` label map and masks.
The outer Moore-neighbour boundary of the chosen region is traced on the host by
`jaxheading.runtime.moore.moore_boundary` for overlays; the estimate needs only the box.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jax import lax

from jaxheading import label_kernel
from jaxheading import rate as _rate
from jaxheading._image import (
    grey_levels,
    map_images,
    pixel_grid,
    split_batch,
    usable_image,
)
from jaxheading._image import level_histogram as _histogram
from jaxheading._kernels import dispatch
from jaxheading.params import check_params, params_class
from jaxheading.pytree import pytree_dataclass
from jaxheading.runtime import conventions
from jaxheading.runtime.schema import CONTOUR_MODES

MODES = CONTOUR_MODES  # the variants of the module docstring

__all__ = [
    "ContourParams", "ContourResult", "contour_heading", "otsu_threshold", "label_components",
]

_MAX_PIXELS = conventions.MAX_PIXELS  # the Otsu sums stay exact in int32 up to 255 * 8.4e6


ContourParams = params_class("contour")  # every field, default and check: the schema's


@pytree_dataclass
class ContourResult:
    """Per image. Coordinates in pixels, continuous (centre of pixel i at i + 0.5).

    valid is False for an image with a single grey level (nothing to separate) or a NaN /
    inf pixel; then sx, sy sit at the image centre and yaw_rate is 0.
    """

    sx: jax.Array
    sy: jax.Array
    yaw_rate: jax.Array
    valid: jax.Array
    threshold: jax.Array  # int32 grey level; dark class is grey <= threshold (t2 in otsu2)
    box: jax.Array  # (4,) int32 inclusive pixel indices x0, y0, x1, y1
    area: jax.Array  # int32 pixels in the chosen region
    mask: jax.Array  # (H, W) bool, the chosen region


def _otsu_from_hist(hist):
    """(threshold, has_two_levels) of a 256-bin histogram; equals skimage's threshold_otsu.

    skimage maximises w1 * w2 * (m1 - m2)^2 over thresholds inside the image's range and
    returns the first maximum. We evaluate the same quantity as a^2 / (w1 * w2) with
    a = s1 * N - S * w1 = N * (s1 - q * w1) - r * w1, where S = q * N + r: the first term is
    exact in int32, so float32 rounding stays near 3e-7 relative instead of the cancellation
    of m1 - m2 in float32.
    """
    level = jnp.arange(256, dtype=jnp.int32)
    w1 = jnp.cumsum(hist)  # pixels <= t
    s1 = jnp.cumsum(hist * level)
    n, s = jnp.maximum(w1[-1], 1), s1[-1]
    q, r = s // n, s % n
    w2 = w1[-1] - w1
    exact = (s1 - q * w1).astype(jnp.float32)
    a_over_n = exact - r.astype(jnp.float32) / n.astype(jnp.float32) * w1.astype(jnp.float32)
    ok = (w1 > 0) & (w2 > 0)
    denom = jnp.where(ok, w1.astype(jnp.float32) * w2.astype(jnp.float32), 1.0)
    score = jnp.where(ok, a_over_n * a_over_n / denom, -1.0)
    occupied = hist > 0
    lo = jnp.argmax(occupied).astype(jnp.int32)
    two_levels = occupied.sum() > 1
    # A single grey level: skimage returns that level; the dark class is then everything.
    return jnp.where(two_levels, jnp.argmax(score).astype(jnp.int32), lo), two_levels


def _otsu_from_levels(levels):
    return _otsu_from_hist(_histogram(levels))


def otsu_threshold(image) -> jax.Array:
    """Otsu's threshold over 256 grey levels, int32 of shape `(...)` for `(..., H, W[, C])`.

    uint8 input gives exactly `skimage.filters.threshold_otsu`; float input in [0, 1] is
    quantised to 256 levels first (see `jaxheading._image.grey_levels`).
    """
    return map_images(lambda im: _otsu_from_levels(grey_levels(im))[0], image)


def _shift(x, dy: int, dx: int, fill):
    """x shifted so out[..., y, x] = x[..., y - dy, x - dx], with `fill` where that falls
    outside (over the last two axes)."""
    *lead, h, w = x.shape
    padded = jnp.pad(x, [(0, 0)] * len(lead) + [(1, 1), (1, 1)], constant_values=fill)
    return padded[..., 1 - dy: 1 - dy + h, 1 - dx: 1 - dx + w]


def label_components(mask, jumps: int = 2, kernel: str | None = None) -> jax.Array:
    """8-connected component labels of a boolean `(H, W)` mask (unbatched; vmap it).

    Each foreground pixel gets the raster index (y * W + x) of its component's first pixel,
    so labels order components as scipy.ndimage.label does; background gets H * W.

    `kernel` (one of `jaxheading._kernels.KERNELS`; None: `label_kernel.LABEL_KERNEL`)
    picks the block union-find kernel of `jaxheading.label_kernel` on a GPU, or
    `_label_xla`, which `jumps` tunes (always on a CPU, unless "pallas": interpreted).
    """
    def run(interpret):
        roots = label_kernel.block_roots(mask, interpret)[0]
        return jnp.where(mask, _pixels(roots, mask.shape), mask.size)
    return dispatch("label", _kernel_choice(kernel), run, lambda: _label_xla(mask, jumps))


def _kernel_choice(kernel):
    return label_kernel.LABEL_KERNEL if kernel is None else kernel


def _pixels(blocks, shape):
    """A per-2x2-block array at pixel resolution, cut to `shape`."""
    h, w = shape
    return jnp.repeat(jnp.repeat(blocks, 2, axis=-2), 2, axis=-1)[..., :h, :w]


def _label_xla(mask, jumps: int = 2) -> jax.Array:
    """`label_components` in XLA, the same labels.

    Union-find with min-hooking over 2x2 blocks, run until nothing changes, so it is exact
    for any shape (spirals, serpentines). In 8-connectivity the foreground pixels of a 2x2
    block are all connected, so a block is one node: 4x fewer nodes per pass than pixels.
    Two blocks connect when a foreground pixel of one touches one of the other across
    their shared side or corner. A node's value is the raster index of its first
    foreground pixel; `node_of` maps a value back to its block.

    A round: every block takes the smallest value among its connected neighbours; a block
    that sees a smaller value also hooks its current parent onto it (a scatter-min, which
    carries the news to the whole tree at once); then `jumps` pointer jumps. Values only
    fall and stay inside the component, so the fixed point is the component's first pixel.
    Only blocks with news scatter: a scatter from every node would pile thousands of
    atomic updates onto each root, which a GPU serialises.

    Under vmap the rounds run on the whole batch at once (`_label_rounds`), until no image
    has news: a round without news changes nothing, so the finished images need none of
    the per-image selects that vmap would put around every round.
    """
    return _label_rounds(jumps)(mask)


@functools.cache
def _label_rounds(jumps: int):
    @jax.custom_batching.custom_vmap
    def one(mask):
        return _label_batch(mask[None], jumps)[0]

    @one.def_vmap
    def batched(axis_size, in_batched, mask):
        return _label_batch(mask, jumps), True
    return one


def _label_batch(mask, jumps: int):
    """`_label_xla` of a (B, H, W) mask, all images in each round."""
    nimg, h, w = mask.shape
    n = h * w
    m = jnp.pad(mask, ((0, 0), (0, h % 2), (0, w % 2)))
    a, b, c, d = (m[:, i::2, j::2] for i, j in ((0, 0), (0, 1), (1, 0), (1, 1)))
    bh, bw = a.shape[1:]
    nb = bh * bw
    first = label_kernel.block_planes(mask)[1]  # n: empty
    # Block (i, j) joins (i, j + 1), (i + 1, j), (i + 1, j + 1), (i + 1, j - 1) when:
    right = (b | d) & _shift(a | c, 0, -1, False)
    down = (c | d) & _shift(a | b, -1, 0, False)
    down_right = d & _shift(a, -1, -1, False)
    down_left = c & _shift(b, -1, 1, False)
    # the neighbour's (dy, dx) as _shift takes it -> whether the block joins it
    links = {(0, -1): right, (0, 1): _shift(right, 0, 1, False),
             (-1, 0): down, (1, 0): _shift(down, 1, 0, False),
             (-1, -1): down_right, (1, 1): _shift(down_right, 1, 1, False),
             (-1, 1): down_left, (1, -1): _shift(down_left, 1, -1, False)}

    def node_of(v):
        return jnp.where(v >= n, nb, (v // w // 2) * bw + (v % w) // 2)

    def neighbour_min(labels):
        best = labels
        for (dy, dx), link in links.items():
            best = jnp.minimum(best, jnp.where(link, _shift(labels, dy, dx, n), n))
        return best

    image = jnp.arange(nimg)[:, None]
    background = jnp.full((nimg, 1), n, jnp.int32)

    def round_(state):
        parent, _ = state
        labels = parent[:, :nb].reshape(nimg, bh, bw)
        best = neighbour_min(labels)
        news = best < labels
        best = best.reshape(nimg, nb)
        # min with the own news first, then the scatter-min into that fresh array: the same
        # values in either order, and the scatter need not copy `parent` to work in place
        hooked = jnp.minimum(parent, jnp.concatenate([best, background], axis=1))
        hooked = hooked.at[image, jnp.where(news, node_of(labels), nb + 1).reshape(nimg, nb)
                           ].min(best, mode="drop")
        for _ in range(jumps):
            hooked = jnp.take_along_axis(hooked, node_of(hooked), axis=1)
        # A round without news changes nothing (linked blocks then share one value, a
        # member's, whose block points at it): news is the test, not hooked != parent,
        # which would keep both alive and copy the parents every round.
        return hooked, jnp.any(news)

    parent = jnp.concatenate([first.reshape(nimg, nb), background], axis=1)
    parent = lax.while_loop(lambda s: s[1], round_, (parent, True))[0]
    return jnp.where(mask, _pixels(parent[:, :nb].reshape(nimg, bh, bw), (h, w)), n)


def _largest_component(mask, kernel: str | None = None):
    """(region mask, area, box) of the largest 8-connected component, first in raster order
    on ties; box as `_bounding_box`. With the kernel (`label_components`' `kernel`) from its
    roots and areas, the box from the 2x2 blocks; otherwise in XLA."""
    def run(interpret):
        roots, areas, bits, first = label_kernel.block_roots(mask, interpret)
        area = areas.max()
        best = jnp.min(jnp.where(areas == area, first, mask.size))  # ties: first pixel
        inside = (roots == best) & (area > 0)
        return mask & _pixels(inside, mask.shape), area, _block_box(inside, bits, mask.shape)

    def xla():
        region, area = _largest_xla(mask)
        return region, area, _bounding_box(region)
    return dispatch("label", _kernel_choice(kernel), run, xla)


def _block_box(inside, bits, shape):
    """`_bounding_box` of the region made of the 2x2 blocks `inside`, from their pixel bits
    (`label_kernel.block_planes`): a block's leftmost pixel is in its left column when
    either left pixel is set, and so on; 4x fewer elements than the pixel map."""
    h, w = shape
    bh, bw = bits.shape
    y = 2 * jnp.arange(bh, dtype=jnp.int32)[:, None]
    x = 2 * jnp.arange(bw, dtype=jnp.int32)[None, :]
    edge = lambda pixels: (bits & pixels) != 0
    lo = lambda v: jnp.min(jnp.where(inside, v, max(h, w)))
    hi = lambda v: jnp.max(jnp.where(inside, v, -1))
    box = jnp.stack([lo(x + ~edge(1 | 4)), lo(y + ~edge(1 | 2)),
                     hi(x + edge(2 | 8)), hi(y + edge(4 | 8))])
    return jnp.where(inside.any(), box, jnp.array([0, 0, w - 1, h - 1])).astype(jnp.int32)


def _largest_xla(mask):
    """`_largest_component` in XLA.

    Areas are summed per horizontal run, x_end + 1 - x_start, scattered from each run's
    two ends: a few hundred updates per component instead of one per pixel, and no
    cumulative max along rows (XLA lowers that to a window as wide as the image).
    """
    h, w = mask.shape
    labels = _label_xla(mask)
    first = mask & ~_shift(mask, 0, 1, False)
    last = mask & ~_shift(mask, 0, -1, False)
    x = jnp.arange(w, dtype=jnp.int32)
    length = jnp.where(last, x + 1, 0) - jnp.where(first, x, 0)
    where = jnp.where(first | last, labels, h * w).ravel()
    areas = jnp.zeros(h * w, jnp.int32).at[where].add(length.ravel(), mode="drop")
    best = jnp.argmax(areas).astype(jnp.int32)
    return labels == best, areas[best]


def _bounding_box(region):
    h, w = region.shape
    cols, rows = region.any(axis=0), region.any(axis=1)
    x0 = jnp.argmax(cols)
    x1 = w - 1 - jnp.argmax(cols[::-1])
    y0 = jnp.argmax(rows)
    y1 = h - 1 - jnp.argmax(rows[::-1])
    return jnp.stack([x0, y0, x1, y1]).astype(jnp.int32)


def _dark_class(params: ContourParams, levels):
    """(dark mask, threshold used, has contrast) for the params' mode."""
    hist = _histogram(levels)
    threshold, contrast = _otsu_from_hist(hist)
    if params.mode == "otsu2":
        inner, split = _otsu_from_hist(jnp.where(jnp.arange(256) <= threshold, hist, 0))
        threshold = jnp.where(split, inner, threshold)
    dark = levels <= threshold
    if params.mode == "band":
        h = levels.shape[0]
        rows = jnp.arange(h) + 0.5
        dark &= (jnp.abs(rows - h / 2) <= params.band * h / 2)[:, None]
    return dark, threshold, contrast


def _contour_core(params: ContourParams, image) -> ContourResult:
    image, usable = usable_image(image)
    levels = grey_levels(image)
    h, w = levels.shape
    dark, threshold, contrast = _dark_class(params, levels)
    region, area, box = _largest_component(dark)
    if params.mode == "moments":
        xs, ys = pixel_grid(h, w)
        n = jnp.maximum(area, 1).astype(jnp.float32)
        cx, cy = (xs * region).sum() / n, (ys * region).sum() / n
    else:  # box centre in continuous coordinates: OpenCV's x + width / 2
        cx, cy = (box[0] + box[2] + 1) / 2.0, (box[1] + box[3] + 1) / 2.0
    contrast &= (area > 0) & usable
    sx = jnp.where(contrast, cx, w / 2.0).astype(jnp.float32)
    sy = jnp.where(contrast, cy, h / 2.0).astype(jnp.float32)
    alpha = w if params.alpha is None else params.alpha
    rate, valid = _rate.gate(
        _rate.centroid_to_yaw_rate(sx, alpha, params.beta, params.max_yaw_rate), contrast, params)
    return ContourResult(
        sx=sx, sy=sy, yaw_rate=rate, valid=valid,
        threshold=threshold, box=box, area=area, mask=region,
    )


def contour_heading(params: ContourParams, image) -> ContourResult:
    """Method b on `(H, W)`, `(..., H, W, 1)` or `(..., H, W, 3)` images (uint8 or float).

    Returns a `ContourResult` with the image's leading batch dims.
    """
    check_params(params, "contour")
    _, (h, w, *_) = split_batch(image)
    if h * w > _MAX_PIXELS:
        raise ValueError(f"image of {h}x{w} pixels exceeds the {_MAX_PIXELS} supported")
    return map_images(lambda im: _contour_core(params, im), image)
