"""Method b (Otsu -> 8-connected components -> bounding box) against independent references.

References: scikit-image (Otsu), SciPy (labels, find_objects), OpenCV (grey conversion,
connected components, Otsu + findContours pipeline, contour points).
"""

from __future__ import annotations

from unittest import mock

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.ndimage as ndi
import skimage.data
from skimage.filters import threshold_otsu

import jaxheading
from jaxheading import (
    ContourParams,
    _image,
    contour,
    contour_heading,
    label_components,
    moore_boundary,
)
from jaxheading import label_kernel as label_kernel_module
from jaxheading._image import grey_levels

EIGHT = np.ones((3, 3), dtype=int)  # scipy structuring element for 8-connectivity
PAPER = ContourParams(mode="paper")  # the method as the paper states it: what the refs do

otsu_jit = jax.jit(jaxheading.otsu_threshold)
label_jit = jax.jit(label_components)
contour_jit = jax.jit(contour_heading)


# --------------------------------------------------------------------------- images


def _to_grey_uint8(a) -> np.ndarray:
    """A skimage sample as a grey uint8 image: colour via OpenCV, bool/float scaled to 0..255."""
    a = np.asarray(a)
    if a.dtype == bool:
        a = a.astype(np.uint8) * 255
    elif np.issubdtype(a.dtype, np.floating):
        a = np.round(255 * (a - a.min()) / (a.max() - a.min())).astype(np.uint8)
    if a.ndim == 3:
        a = cv2.cvtColor(np.ascontiguousarray(a[..., :3]), cv2.COLOR_RGB2GRAY)
    assert a.dtype == np.uint8 and a.ndim == 2
    return a


_SKIMAGE_SAMPLES = {
    "camera": skimage.data.camera,
    "coins": skimage.data.coins,
    "moon": skimage.data.moon,
    "page": skimage.data.page,
    "text": skimage.data.text,
    "astronaut": skimage.data.astronaut,
    "coffee": skimage.data.coffee,
    "chelsea": skimage.data.chelsea,
    "rocket": skimage.data.rocket,
    "horse": skimage.data.horse,
    "checkerboard": skimage.data.checkerboard,
    "clock": skimage.data.clock,
    "grass": skimage.data.grass,
    "gravel": skimage.data.gravel,
    "brick": skimage.data.brick,
    "cell": skimage.data.cell,
    "colorwheel": skimage.data.colorwheel,
    "hubble": skimage.data.hubble_deep_field,
    "ihc": skimage.data.immunohistochemistry,
    "logo": skimage.data.logo,
    "microaneurysms": skimage.data.microaneurysms,
    "binary_blobs": lambda: skimage.data.binary_blobs(256, rng=0),
    "shepp_logan": skimage.data.shepp_logan_phantom,
    "lfw_face": lambda: skimage.data.lfw_subset()[0],
    "motorcycle": lambda: skimage.data.stereo_motorcycle()[0],
}

_GREY_CACHE: dict[str, np.ndarray] = {}


def sample_grey(name: str) -> np.ndarray:
    if name not in _GREY_CACHE:
        if name in _SKIMAGE_SAMPLES:
            _GREY_CACHE[name] = _to_grey_uint8(_SKIMAGE_SAMPLES[name]())
        else:
            _GREY_CACHE[name] = _synthetic_grey(name)
    return _GREY_CACHE[name]


def _synthetic_grey(name: str) -> np.ndarray:
    rng = np.random.default_rng(sum(map(ord, name)))  # a fixed seed per name
    shape = (120, 160)
    if name == "uniform":
        return rng.integers(0, 256, shape, dtype=np.uint8)
    if name == "bimodal":
        a = np.where(rng.random(shape) < 0.35, rng.normal(60, 15, shape),
                     rng.normal(180, 25, shape))
        return np.clip(np.round(a), 0, 255).astype(np.uint8)
    if name == "bimodal_close":
        a = np.where(rng.random(shape) < 0.6, rng.normal(110, 6, shape), rng.normal(130, 6, shape))
        return np.clip(np.round(a), 0, 255).astype(np.uint8)
    if name == "narrow":
        return rng.integers(100, 104, shape, dtype=np.uint8)
    if name == "two_level":
        a = np.full(shape, 30, np.uint8)
        a[20:70, 40:100] = 220
        return a
    if name == "two_level_adjacent":
        a = np.full(shape, 77, np.uint8)
        a[::3] = 78
        return a
    if name == "extremes":
        a = np.zeros(shape, np.uint8)
        a[rng.random(shape) < 0.1] = 255
        return a
    raise KeyError(name)


SYNTHETIC = ["uniform", "bimodal", "bimodal_close", "narrow", "two_level",
             "two_level_adjacent", "extremes"]
OTSU_IMAGES = list(_SKIMAGE_SAMPLES) + SYNTHETIC
assert len(OTSU_IMAGES) >= 20


def small_grey(name: str) -> np.ndarray:
    """The sample at 120x160 (one jit compilation for all of them)."""
    g = sample_grey(name)
    if g.shape == (120, 160):
        return g
    return cv2.resize(g, (160, 120), interpolation=cv2.INTER_AREA)


# --------------------------------------------------------------------------- Otsu


@pytest.mark.parametrize("name", OTSU_IMAGES)
def test_otsu_equals_skimage(name):
    grey = sample_grey(name)
    expected = int(threshold_otsu(grey))
    got = otsu_jit(grey)
    assert got.dtype == jnp.int32
    assert int(got) == expected  # exact: both pick the first maximiser over integer levels


@pytest.mark.parametrize("name", ["camera", "coins", "astronaut_rgb", "bimodal", "narrow"])
def test_otsu_float_equals_uint8(name):
    im = skimage.data.astronaut() if name == "astronaut_rgb" else sample_grey(name)
    as_float = im.astype(np.float32) / 255.0
    assert int(otsu_jit(as_float)) == int(otsu_jit(im))


def test_otsu_single_level_returns_that_level():
    im = np.full((12, 9), 93, np.uint8)
    assert int(otsu_jit(im)) == int(threshold_otsu(im)) == 93


@pytest.mark.parametrize("form", ["level_histogram", "histogram_by_rows", "histogram_whole"])
@pytest.mark.parametrize("kind", ["uniform", "dark", "one level", "one row", "odd rows",
                                  "past the last bin"])
def test_the_histogram_equals_numpy_bincount(kind, form):
    """Each form of the histogram (a GPU's by rows, a CPU's whole), unbatched and batched
    as the estimators batch it, against numpy's bincount; 768 bins as method a's ranks.
    Levels past the last bin are not counted."""
    rng = np.random.default_rng(7)
    levels = {"uniform": rng.integers(0, 768, (3, 48, 64)),
              "dark": np.minimum(rng.geometric(0.3, (3, 48, 64)) - 1, 767),  # a few hot bins
              "one level": np.full((3, 48, 64), 767),
              "one row": rng.integers(0, 768, (3, 1, 640)),
              "odd rows": rng.integers(0, 768, (3, 13, 20)),  # not a multiple of the groups
              "past the last bin": rng.integers(700, 800, (3, 16, 24))}[kind]
    expected = np.stack([np.bincount(x.ravel(), minlength=800)[:768] for x in levels])
    histogram = getattr(_image, form)
    batched = jax.jit(jax.vmap(lambda x: histogram(x, 768)))(jnp.asarray(levels, jnp.uint16))
    np.testing.assert_array_equal(batched, expected)
    one = jax.jit(lambda x: histogram(x, 768))(jnp.asarray(levels[1], jnp.int32))
    np.testing.assert_array_equal(one, expected[1])


@pytest.mark.parametrize("rows", [1, 2, 8, 64])
def test_the_histogram_by_rows_in_groups_and_past_int32(rows, monkeypatch):
    """Any rows per set of bins; and a batch whose flat index would pass int32 counts image
    by image (here made small by pretending int32 ends at 2^12)."""
    levels = np.random.default_rng(rows).integers(0, 256, (4, 30, 17))
    monkeypatch.setattr(_image, "_FLAT_INDEX_LIMIT", 2**12)
    expected = np.stack([np.bincount(x.ravel(), minlength=256) for x in levels])
    by_rows = jax.vmap(lambda x: _image.histogram_by_rows(x, 256, rows))
    np.testing.assert_array_equal(by_rows(jnp.asarray(levels, jnp.uint8)), expected)
    np.testing.assert_array_equal(jax.vmap(by_rows)(jnp.asarray(levels[None], jnp.uint8))[0],
                                  expected)


# --------------------------------------------------------------------------- grey conversion


def test_grey_levels_equal_cv2_exhaustive():
    # Every one of the 2^24 RGB triples once, as a 4096x4096 image: bit for bit.
    v = np.arange(1 << 24, dtype=np.uint32)
    rgb = np.stack([(v >> 16) & 255, (v >> 8) & 255, v & 255], -1).astype(np.uint8)
    rgb = rgb.reshape(4096, 4096, 3)
    expected = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
    got = np.asarray(jax.jit(grey_levels)(rgb))
    bad = np.argwhere(got != expected)
    assert bad.size == 0, (
        f"{len(bad)} of 2^24 RGB triples differ from cv2 {cv2.__version__}; first: "
        + ", ".join(f"{tuple(int(c) for c in rgb[y, x])}: ours {got[y, x]} cv2 {expected[y, x]}"
                    for y, x in bad[:3])
    )


@pytest.mark.parametrize("name", ["astronaut", "coffee", "chelsea", "rocket"])
def test_grey_levels_equal_cv2_on_photos(name):
    rgb = np.ascontiguousarray(_SKIMAGE_SAMPLES[name]()[..., :3])
    expected = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
    got = np.asarray(jax.jit(grey_levels)(rgb))
    assert np.array_equal(got, expected), f"{(got != expected).sum()} pixels differ"


def test_grey_levels_float_equals_uint8():
    rgb = skimage.data.astronaut()
    got_u8 = np.asarray(grey_levels(jnp.asarray(rgb)))
    got_f = np.asarray(grey_levels(jnp.asarray(rgb.astype(np.float32) / 255.0)))
    assert np.array_equal(got_u8, got_f)


# --------------------------------------------------------------------------- labels


def expected_labels(mask: np.ndarray) -> np.ndarray:
    """scipy's 8-connected partition, each component named by its first raster index."""
    h, w = mask.shape
    lab, n = ndi.label(mask, structure=EIGHT)
    flat = lab.ravel()
    first = np.full(n + 1, h * w, dtype=np.int64)
    np.minimum.at(first, flat, np.arange(h * w))
    first[0] = h * w  # background
    return first[lab]


def assert_labels(mask: np.ndarray):
    got = np.asarray(label_jit(jnp.asarray(mask)))
    want = expected_labels(mask)
    assert got.shape == mask.shape and got.dtype == np.int32
    assert np.all(got[~mask] == mask.size)  # background = H * W
    # Same partition with the same names: the raster index of each component's first pixel.
    mismatch = np.argwhere(got != want)
    assert mismatch.size == 0, f"{len(mismatch)} pixels mislabelled, first at {mismatch[:3]}"


def square_spiral(n: int) -> np.ndarray:
    """One-pixel-wide square spiral in an n x n box, rings one pixel apart, one 4-path."""
    m = np.zeros((n, n), bool)
    y, x = 0, 0
    dirs = [(0, 1), (1, 0), (0, -1), (-1, 0)]  # right, down, left, up
    lengths = [n - 1, n - 1, n - 1]
    k = n - 3
    while k > 0:
        lengths += [k, k]
        k -= 2
    m[y, x] = True
    for i, length in enumerate(lengths):
        dy, dx = dirs[i % 4]
        for _ in range(length):
            y, x = y + dy, x + dx
            m[y, x] = True
    return m


def diagonal_spiral(n: int) -> np.ndarray:
    """The n x n square spiral rotated 45 degrees: every step diagonal, no 4-neighbours."""
    s = square_spiral(n)
    out = np.zeros((2 * n - 1, 2 * n - 1), bool)
    ys, xs = np.nonzero(s)
    out[ys + xs, ys - xs + n - 1] = True
    return out


def serpentine(h: int, w: int, vertical: bool = False) -> np.ndarray:
    """A one-pixel boustrophedon path that crosses the image h/2 times (or w/2 if vertical)."""
    if vertical:
        return serpentine(w, h).T.copy()
    m = np.zeros((h, w), bool)
    m[::2] = True
    for k, row in enumerate(range(1, h, 2)):
        m[row, w - 1 if k % 2 == 0 else 0] = True
    if h % 2 == 0:  # the last odd row would dangle: drop its connector
        m[h - 1] = False
    return m


def _n_components(mask, structure=EIGHT):
    return ndi.label(mask, structure=structure)[1]


@pytest.mark.parametrize("density", [0.3, 0.45, 0.55, 0.7])
@pytest.mark.parametrize("shape", [(120, 160), (37, 53)])
def test_labels_random_masks(density, shape):
    rng = np.random.default_rng(int(density * 100) + shape[0])
    mask = rng.random(shape) < density
    assert_labels(mask)


@pytest.mark.parametrize("shape", [(4, 4), (3, 5)])
def test_labels_every_small_mask(shape):
    """Every mask of 4x4 (2x2 blocks of 2x2 pixels: each way two blocks can touch, sides and
    corners) and of 3x5 (odd sizes: padded blocks), against scipy."""
    h, w = shape
    codes = np.arange(1 << (h * w))
    masks = ((codes[:, None] >> np.arange(h * w)) & 1).astype(bool).reshape(-1, h, w)
    got = np.asarray(jax.jit(jax.vmap(label_components))(jnp.asarray(masks)))
    want = np.stack([expected_labels(m) for m in masks])
    bad = np.flatnonzero((got != want).any(axis=(1, 2)))
    assert bad.size == 0, f"{bad.size} masks mislabelled, first {masks[bad[0]].astype(int)}"


def test_labels_square_spiral_one_component():
    mask = square_spiral(127)
    assert mask.shape == (127, 127)
    assert _n_components(mask) == 1
    assert _n_components(mask, None) == 1  # a single 4-connected path
    assert mask.sum() > 127 * 127 // 2 - 200  # long: the geodesic covers half the box
    assert_labels(mask)


def test_labels_diagonal_spiral_one_component():
    mask = diagonal_spiral(64)
    assert mask.shape == (127, 127)
    assert _n_components(mask) == 1
    assert _n_components(mask, None) == mask.sum()  # no two pixels 4-adjacent
    assert_labels(mask)


@pytest.mark.parametrize("vertical", [False, True])
def test_labels_serpentine(vertical):
    mask = serpentine(96, 128, vertical)
    assert _n_components(mask) == 1
    assert_labels(mask)


def test_labels_many_tiny_components():
    rng = np.random.default_rng(5)
    mask = np.zeros((120, 160), bool)
    mask[::2, ::2] = rng.random((60, 80)) < 0.8  # isolated pixels, never 8-adjacent
    mask[1::4, 1::4] = False
    assert _n_components(mask) == mask.sum() > 3000
    assert_labels(mask)


@pytest.mark.parametrize("fill", [False, True])
def test_labels_trivial_masks(fill):
    assert_labels(np.full((9, 11), fill))


def test_labels_of_a_batch_whose_images_need_different_round_counts():
    """Under vmap all images run the rounds until the slowest has settled (`_label_rounds`):
    an empty, a full and a random mask finish long before a spiral and a serpentine. Each
    must still get scipy's labels, in a flat and in a nested batch."""
    rng = np.random.default_rng(11)
    spiral = square_spiral(63)
    h, w = spiral.shape
    masks = np.stack([np.zeros((h, w), bool), spiral, rng.random((h, w)) < 0.5,
                      serpentine(h, w), np.ones((h, w), bool), diagonal_spiral(32)[:h, :w]])
    want = np.stack([expected_labels(m) for m in masks])
    flat = np.asarray(jax.jit(jax.vmap(label_components))(jnp.asarray(masks)))
    nested = np.asarray(jax.jit(jax.vmap(jax.vmap(label_components)))(
        jnp.asarray(masks).reshape(2, 3, h, w)))
    np.testing.assert_array_equal(flat, want)
    np.testing.assert_array_equal(nested.reshape(want.shape), want)


# --------------------------------------------------------------------------- largest box


def _box_scipy(dark: np.ndarray):
    lab, n = ndi.label(dark, structure=EIGHT)
    areas = np.bincount(lab.ravel(), minlength=n + 1)[1:]
    best = int(np.argmax(areas))  # first maximum: first component in raster order
    sl = ndi.find_objects(lab)[best]
    box = (sl[1].start, sl[0].start, sl[1].stop - 1, sl[0].stop - 1)
    return box, int(areas[best]), lab == best + 1, int((areas == areas[best]).sum())


def _box_cv2(dark: np.ndarray):
    n, _, stats, _ = cv2.connectedComponentsWithStats(dark.astype(np.uint8), connectivity=8)
    areas = stats[1:, cv2.CC_STAT_AREA]
    best = 1 + int(np.argmax(areas))
    x, y, w, h, area = stats[best]
    return (int(x), int(y), int(x + w - 1), int(y + h - 1)), int(area)


# two_level_adjacent is all ties (identical stripes): the tie rule has its own test below.
BOX_IMAGES = [n for n in OTSU_IMAGES if n != "two_level_adjacent"]


@pytest.mark.parametrize("name", BOX_IMAGES)
def test_largest_box_equals_scipy_and_cv2(name):
    grey = small_grey(name)
    t = int(threshold_otsu(grey))
    dark = grey <= t
    box_sp, area_sp, region_sp, n_tied = _box_scipy(dark)
    assert n_tied == 1, "pick an image whose largest component is unique (cv2 order differs)"
    box_cv, area_cv = _box_cv2(dark)
    assert box_sp == box_cv and area_sp == area_cv  # the two references agree
    r = contour_jit(PAPER, grey)
    assert int(r.threshold) == t
    assert tuple(int(v) for v in r.box) == box_sp
    assert int(r.area) == area_sp
    assert np.array_equal(np.asarray(r.mask), region_sp)
    # Box centre, continuous coordinates (pixel i covers [i, i+1)): exact in float32.
    assert float(r.sx) == (box_sp[0] + box_sp[2] + 1) / 2
    assert float(r.sy) == (box_sp[1] + box_sp[3] + 1) / 2


@pytest.mark.parametrize("name", ["camera", "coins"])
def test_largest_box_full_size(name):
    grey = sample_grey(name)
    box_sp, area_sp, region_sp, n_tied = _box_scipy(grey <= threshold_otsu(grey))
    assert n_tied == 1
    r = contour_jit(PAPER, grey)
    assert tuple(int(v) for v in r.box) == box_sp and int(r.area) == area_sp
    assert np.array_equal(np.asarray(r.mask), region_sp)


def test_largest_box_tie_picks_first_in_raster_order():
    grey = np.full((20, 30), 200, np.uint8)
    grey[10:14, 2:6] = 10  # 16 px, starts later in raster order
    grey[2:6, 20:24] = 10  # 16 px, first pixel at raster index 2 * 30 + 20
    r = contour_jit(PAPER, grey)
    assert tuple(int(v) for v in r.box) == (20, 2, 23, 5)


# --------------------------------------------------------------------------- OpenCV pipeline


def tunnel_image(h, w, fx, fy, *, shape="ellipse", noise=6.0, seed=0, size=0.15):
    """A self-lit tunnel frame: bright walls near the border, a dark far region at (fx, fy)."""
    rng = np.random.default_rng(seed)
    ys, xs = np.mgrid[0:h, 0:w] + 0.5
    cx, cy = fx * w, fy * h
    r = np.hypot((xs - cx) / w, (ys - cy) / h)
    walls = 70 + 170 * np.clip(r / 0.7, 0, 1) ** 0.7  # lit walls brighten toward the border
    d2 = ((xs - cx) / (size * w)) ** 2 + ((ys - cy) / (1.2 * size * h)) ** 2
    far = (d2 > 1).astype(float) if shape == "ellipse" else 1 - np.exp(-2 * d2)
    grey = walls * (0.12 + 0.88 * far)
    tint = np.array([1.0, 0.95, 0.85])
    rgb = grey[..., None] * tint + noise * rng.standard_normal((h, w, 3))
    return np.clip(np.round(rgb), 0, 255).astype(np.uint8)


TUNNELS = [
    (120, 160, 0.5, 0.5, "ellipse", 6.0, 0),
    (120, 160, 0.25, 0.45, "ellipse", 6.0, 1),
    (120, 160, 0.78, 0.55, "ellipse", 10.0, 2),
    (120, 160, 0.62, 0.3, "gauss", 6.0, 3),
    (120, 160, 0.35, 0.7, "gauss", 12.0, 4),
    (120, 160, 0.9, 0.5, "gauss", 4.0, 5),
    (120, 160, 0.1, 0.2, "ellipse", 8.0, 6),
    (120, 160, 0.55, 0.85, "gauss", 8.0, 7),
    (480, 640, 0.3, 0.5, "ellipse", 8.0, 8),
    (480, 640, 0.7, 0.4, "gauss", 10.0, 9),
]


def opencv_method_b(rgb):
    grey = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
    _, binary = cv2.threshold(grey, 0, 255, cv2.THRESH_BINARY_INV + cv2.THRESH_OTSU)
    contours, _ = cv2.findContours(binary, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    best = max(contours, key=cv2.contourArea)
    x, y, w, h = cv2.boundingRect(best)
    return x + w / 2, y + h / 2


@pytest.mark.parametrize("h,w,fx,fy,shape,noise,seed", TUNNELS)
def test_method_b_matches_opencv_pipeline(h, w, fx, fy, shape, noise, seed):
    rgb = tunnel_image(h, w, fx, fy, shape=shape, noise=noise, seed=seed)
    sx_cv, sy_cv = opencv_method_b(rgb)
    r = contour_jit(PAPER, rgb)
    assert bool(r.valid)
    # 1 px: cv2 picks the largest contour by polygon area (ours: pixel count), its Otsu may
    # differ by a grey level, and its grey conversion may differ by one level on some pixels.
    assert abs(float(r.sx) - sx_cv) <= 1.0
    assert abs(float(r.sy) - sy_cv) <= 1.0
    # And the estimate sits near the far region, not on a noise speck (a region cut by the
    # border has its box centre pulled inward, hence the loose bound).
    assert abs(float(r.sx) - fx * w) < 0.2 * w and abs(float(r.sy) - fy * h) < 0.2 * h
    if fx != 0.5:
        assert (float(r.sx) - w / 2) * (fx - 0.5) > 0


# --------------------------------------------------------------------------- Moore boundary


def _cv2_boundary(region: np.ndarray) -> set:
    contours, _ = cv2.findContours(region.astype(np.uint8), cv2.RETR_EXTERNAL,
                                   cv2.CHAIN_APPROX_NONE)
    assert len(contours) == 1  # one 8-connected region, one outer contour
    return {tuple(p) for p in contours[0].reshape(-1, 2).tolist()}


def _check_moore(region: np.ndarray):
    pts = moore_boundary(region)
    assert pts.ndim == 2 and pts.shape[1] == 2
    assert np.all(region[pts[:, 1], pts[:, 0]])  # boundary points lie on the region
    assert {tuple(p) for p in pts.tolist()} == _cv2_boundary(region)
    if len(pts) > 1:
        step = np.abs(np.diff(np.vstack([pts, pts[:1]]), axis=0)).max(axis=1)
        assert np.all(step == 1)  # consecutive points (and last -> first) are 8-neighbours
    return pts


def _blob_regions(seed, shape=(96, 128), sigma=4.0, n=3):
    rng = np.random.default_rng(seed)
    field = ndi.gaussian_filter(rng.standard_normal(shape), sigma)
    lab, k = ndi.label(field > 0.02, structure=EIGHT)
    areas = np.bincount(lab.ravel())[1:]
    order = np.argsort(-areas)[:n]
    return [lab == i + 1 for i in order]


@pytest.mark.parametrize("seed", range(4))
def test_moore_boundary_random_blobs(seed):
    for region in _blob_regions(seed):
        _check_moore(region)


def test_moore_boundary_of_contour_result_mask():
    rgb = tunnel_image(120, 160, 0.3, 0.5, noise=20.0, seed=11)
    r = contour_jit(PAPER, rgb)
    _check_moore(np.asarray(r.mask))


@pytest.mark.parametrize("make", [lambda: square_spiral(127), lambda: diagonal_spiral(64),
                                  lambda: serpentine(30, 40)])
def test_moore_boundary_thin_shapes(make):
    region = np.pad(make(), 2)
    pts = _check_moore(region)
    # A one-pixel-wide shape is all boundary.
    assert {tuple(p) for p in pts.tolist()} == {(x, y) for y, x in np.argwhere(region)}


@pytest.mark.parametrize("region", [
    np.pad(np.ones((1, 1), bool), 1),
    np.pad(np.ones((1, 5), bool), 1),
    np.pad(np.ones((4, 1), bool), 1),
    np.ones((3, 4), bool),
    np.pad(np.eye(5, dtype=bool), 1),
])
def test_moore_boundary_small_shapes(region):
    _check_moore(region)


def test_moore_boundary_empty():
    assert moore_boundary(np.zeros((4, 4), bool)).shape == (0, 2)


# --------------------------------------------------------------------------- degenerate input


@pytest.mark.parametrize("value", [0, 255, 128])
def test_constant_image_invalid(value):
    h, w = 30, 40
    r = contour_jit(PAPER, np.full((h, w, 3), value, np.uint8))
    assert not bool(r.valid)
    assert float(r.yaw_rate) == 0.0
    assert float(r.sx) == w / 2 and float(r.sy) == h / 2
    for v in (r.sx, r.sy, r.yaw_rate):
        assert np.isfinite(float(v))


def test_tiny_contrast_is_valid():
    grey = np.full((30, 40), 128, np.uint8)
    grey[5:9, 30:36] = 129  # one grey level of contrast
    r = contour_jit(PAPER, grey)
    assert bool(r.valid)
    assert int(r.threshold) == 128
    assert int(r.area) == 30 * 40 - 24  # the 128 class, one component around the bright patch
    assert np.isfinite(float(r.yaw_rate))


# --------------------------------------------------------------------------- sign convention


def test_dark_on_right_turns_right_and_mirror_negates():
    rgb = tunnel_image(120, 160, 0.8, 0.5, seed=21)
    r = contour_jit(PAPER, rgb)
    assert float(r.sx) / 160 > 0.5
    assert float(r.yaw_rate) < 0  # REP-103: open space right -> clockwise -> negative
    m = contour_jit(PAPER, np.ascontiguousarray(rgb[:, ::-1]))
    assert float(m.sx) / 160 < 0.5
    assert abs(float(m.yaw_rate) + float(r.yaw_rate)) <= 1e-6  # float32 rounding of sx / W
    # Magnitude is the paper's (sx / alpha - 0.5) / beta with beta = 2.5.
    assert float(r.yaw_rate) == pytest.approx(-(float(r.sx) / 160 - 0.5) / 2.5, abs=1e-6)


# --------------------------------------------------------------------------- batching, retracing


def test_batch_equals_loop():
    imgs = np.stack([tunnel_image(60, 80, fx, 0.5, seed=s)
                     for s, fx in enumerate((0.2, 0.4, 0.6, 0.85))])
    imgs[3] = 90  # one constant image in the batch
    params = PAPER
    batched = contour_jit(params, imgs)
    assert batched.sx.shape == (4,) and batched.mask.shape == (4, 60, 80)
    for i in range(4):
        single = contour_jit(params, imgs[i])
        for field in ("sx", "sy", "yaw_rate", "valid", "threshold", "box", "area", "mask"):
            np.testing.assert_array_equal(getattr(batched, field)[i], getattr(single, field),
                                          err_msg=field)  # exact: integer ops, same formula


def test_no_retrace_on_new_values():
    traces = 0

    def f(params, img):
        nonlocal traces
        traces += 1
        return contour_heading(params, img)

    jf = jax.jit(f)
    a = tunnel_image(60, 80, 0.3, 0.5, seed=1)
    b = tunnel_image(60, 80, 0.7, 0.4, seed=2)
    ra = jf(PAPER, a)
    rb = jf(PAPER.replace(beta=1.7), b)  # new image and a new traced gain
    jax.block_until_ready((ra, rb))
    assert traces == 1
    assert float(ra.sx) != float(rb.sx)
    jf(PAPER, a[:50])  # a new shape must retrace: the counter works
    assert traces == 2


def test_otsu_no_retrace():
    traces = 0

    def f(img):
        nonlocal traces
        traces += 1
        return jaxheading.otsu_threshold(img)

    jf = jax.jit(f)
    jf(sample_grey("uniform"))
    jf(sample_grey("bimodal"))
    assert traces == 1


# --------------------------------------------------------------------------- bad input


@pytest.mark.parametrize("shape", [(4, 5, 2), (10,), (4, 5, 4), (2, 4, 5, 2)])
def test_bad_shape_raises(shape):
    with pytest.raises(ValueError, match=r"\(H, W\)"):
        contour_heading(PAPER, np.zeros(shape, np.uint8))


def test_int16_raises():
    with pytest.raises(TypeError, match="uint8.*float"):
        contour_heading(PAPER, np.zeros((8, 8), np.int16))


@pytest.mark.parametrize("shape", [(1, 1), (1, 1, 3), (1, 9), (9, 1, 3)])
def test_too_small_raises(shape):
    with pytest.raises(ValueError, match="at least 2x2"):
        contour_heading(PAPER, np.zeros(shape, np.uint8))


@pytest.mark.parametrize("kw", [{"beta": 0.0}, {"beta": -2.5}, {"max_yaw_rate": 0.0},
                                {"alpha": -1.0}])
def test_bad_params_raise(kw):
    name = next(iter(kw))
    with pytest.raises(ValueError, match=f"ContourParams.{name} must be a number > 0"):
        ContourParams(**kw)


# ------------------------------------------------------------------ method b variants


@pytest.mark.parametrize("seed", range(4))
def test_variants_against_references(seed):
    from jaxheading.synthetic import tunnel_frame

    rng = np.random.default_rng(seed)
    rgb = tunnel_frame(160, 120, yaw=float(rng.uniform(-0.3, 0.3)), seed=seed)
    grey = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
    t1 = threshold_otsu(grey)
    # otsu2: a second Otsu level over the dark class alone, then the paper's box centre
    two = contour_jit(ContourParams(mode="otsu2"), rgb)
    assert int(two.threshold) == int(threshold_otsu(grey[grey <= t1]))
    labels, n = ndi.label(grey <= int(two.threshold), structure=EIGHT)
    biggest = np.argmax(np.bincount(labels.ravel())[1:]) + 1
    np.testing.assert_array_equal(np.asarray(two.mask), labels == biggest)
    # moments: the paper's region, centroid of its pixel centres (scipy's is at indices)
    mom = contour_jit(ContourParams(mode="moments"), rgb)
    region = np.asarray(contour_jit(PAPER, rgb).mask)
    cy, cx = ndi.center_of_mass(region)
    assert float(mom.sx) == pytest.approx(cx + 0.5, abs=1e-3)  # float32 sums of 19k px
    assert float(mom.sy) == pytest.approx(cy + 0.5, abs=1e-3)
    # band: only the middle third of the rows can be part of the region
    band = np.asarray(contour_jit(ContourParams(mode="band"), rgb).mask)
    rows = np.nonzero(band.any(1))[0]
    assert rows.min() >= 40 and rows.max() < 80


def test_default_mode_is_the_measured_best():
    # benchmarks/accuracy.py: band has the best worst case over the project's renderer,
    # MuJoCo's OpenGL and its raw output (BENCHMARKS.md, "Camera methods on two renderers")
    assert ContourParams().mode == "band"
    with pytest.raises(ValueError, match="mode"):
        ContourParams(mode="widest")


# --------------------------------------------------------------------------- GPU kernel
# jaxheading.label_kernel, the block union-find that method b uses on a GPU: here in
# Pallas's interpreter (its atomics lane by lane), compiled on a GPU below.

label_kernel_jit = jax.jit(lambda m: label_components(m, kernel="pallas"))


def _kernel_masks():
    rng = np.random.default_rng(11)
    masks = {f"random {d}": rng.random((37, 53)) < d for d in (0.41, 0.55, 0.7)}
    masks |= {"square spiral": square_spiral(63), "diagonal spiral": diagonal_spiral(32),
              "serpentine": serpentine(48, 64), "serpentine vertical": serpentine(48, 64, True),
              "checkerboard": np.indices((33, 47)).sum(0) % 2 == 0,
              "full": np.ones((9, 11), bool), "empty": np.zeros((9, 11), bool)}
    return masks


@pytest.mark.parametrize("name", list(_kernel_masks()))
def test_kernel_labels_equal_scipy(name):
    mask = _kernel_masks()[name]
    got = np.asarray(label_kernel_jit(jnp.asarray(mask)))
    assert got.dtype == np.int32
    mismatch = np.argwhere(got != expected_labels(mask))
    assert mismatch.size == 0, f"{len(mismatch)} pixels mislabelled, first at {mismatch[:3]}"


def test_kernel_labels_every_3x5_mask():
    """Every mask of 3x5 pixels (each way 2x2 blocks touch, odd sizes padded), against
    scipy; the blocks of one mask run as lanes of one program."""
    codes = np.arange(1 << 15)
    masks = ((codes[:, None] >> np.arange(15)) & 1).astype(bool).reshape(-1, 3, 5)
    got = np.asarray(jax.jit(jax.vmap(label_kernel_jit))(jnp.asarray(masks)))
    want = np.stack([expected_labels(m) for m in masks])
    bad = np.flatnonzero((got != want).any(axis=(1, 2)))
    assert bad.size == 0, f"{bad.size} masks mislabelled, first {masks[bad[0]].astype(int)}"


def test_kernel_areas_and_roots_across_programs():
    """Several programs of a few lanes each (unions across program boundaries, areas from
    the per-program sums and the per-block atomics): every root holds its component's
    area, against scipy, and nothing else holds any."""
    from jaxheading import label_kernel

    rng = np.random.default_rng(3)
    mask = rng.random((40, 60)) < 0.5
    roots, areas, *_ = jax.jit(lambda m: label_kernel.block_roots(m, True, block=64))(
        jnp.asarray(mask))
    roots, areas = np.asarray(roots), np.asarray(areas)
    want = expected_labels(mask)
    pixels = np.repeat(np.repeat(roots, 2, 0), 2, 1)[:40, :60]
    assert np.array_equal(np.where(mask, pixels, mask.size), want)
    first, count = np.unique(want[mask], return_counts=True)
    expected = np.zeros_like(areas)
    expected[first // 60 // 2, first % 60 // 2] = count
    assert np.array_equal(areas, expected)


def test_kernel_largest_region_equals_xla():
    """Method b's whole result with the kernel's regions equals the XLA path's, on a
    tunnel frame, two regions of equal area (the first in raster order wins) and noise."""
    tie = np.full((30, 45), 200, np.uint8)
    tie[10:14, 2:6] = tie[2:6, 20:24] = 10
    noise = np.random.default_rng(4).integers(0, 256, (30, 45)).astype(np.uint8)
    rgb = np.stack([tunnel_image(30, 45, 0.3, 0.4, noise=8.0, seed=2),
                    *(np.repeat(g[..., None], 3, -1) for g in (tie, noise))])
    results = {}
    for kernel in ("xla", "pallas"):
        with mock.patch.object(label_kernel_module, "LABEL_KERNEL", kernel):
            results[kernel] = jax.jit(lambda x: contour_heading(PAPER, x))(rgb)
    for field in ("sx", "sy", "box", "area", "mask", "threshold", "valid"):
        assert np.array_equal(getattr(results["xla"], field), getattr(results["pallas"], field))
    assert np.all(np.asarray(results["xla"].area) > 1)
    assert tuple(np.asarray(results["pallas"].box[1])) == (20, 2, 23, 5)


def test_kernel_largest_component_equals_xla_on_random_masks():
    """Region, area and box (the kernel's from 2x2 blocks) on odd-sized random masks."""

    masks = jnp.asarray(np.random.default_rng(8).random((24, 21, 33)) < 0.45)
    got, want = (jax.jit(jax.vmap(lambda m, k=k: contour._largest_component(m, k)))(masks)
                 for k in ("pallas", "xla"))
    for g, w in zip(got, want, strict=True):
        assert np.array_equal(g, w)


def test_label_kernel_is_chosen_per_platform_when_lowered():
    """'auto' lowers the Pallas kernel for CUDA and XLA for the CPU, in one trace."""
    fn = jax.jit(lambda m: label_components(m, kernel="auto"))
    arg = jax.ShapeDtypeStruct((24, 32), jnp.bool_)
    text = {p: fn.trace(arg).lower(lowering_platforms=(p,)).as_text() for p in ("cuda", "cpu")}
    assert "triton" in text["cuda"] and "triton" not in text["cpu"]
    with pytest.raises(ValueError, match="label kernel 'gpu'"):
        label_components(jnp.zeros((4, 4), bool), kernel="gpu")


def _hard_masks(h, w, n):
    """n (h, w) masks that stress the union: noise at 8-connected percolation (~0.41) and
    above, a frame-wide serpentine and spiral, a checkerboard (one diagonal component)."""
    rng = np.random.default_rng(7)
    fixed = [serpentine(h, w), serpentine(h, w, True), np.indices((h, w)).sum(0) % 2 == 0]
    spiral = np.zeros((h, w), bool)
    s = square_spiral(min(h, w) - 1)
    spiral[: s.shape[0], : s.shape[1]] = s
    fixed.append(spiral)
    noise = [rng.random((h, w)) < rng.uniform(0.38, 0.7) for _ in range(n - len(fixed))]
    return np.stack(fixed + noise)


@pytest.mark.skipif(jax.default_backend() != "gpu", reason="needs a GPU: the compiled "
                    "Triton kernel (the CPU runs it interpreted, above)")
def test_the_compiled_label_kernel_equals_scipy_at_640x480():
    """On a GPU, where blocks of many programs race: labels of hard 640x480 masks equal
    scipy's, twice (a race that loses a union would show as a difference between runs)."""
    masks = _hard_masks(480, 640, 48)
    fn = jax.jit(jax.vmap(lambda m: label_components(m, kernel="pallas")))
    want = np.stack([expected_labels(m) for m in masks])
    for _ in range(2):
        got = np.asarray(fn(jnp.asarray(masks)))
        bad = np.flatnonzero((got != want).any(axis=(1, 2)))
        assert bad.size == 0, f"{bad.size} of {len(masks)} masks mislabelled: {bad[:5]}"
