"""Method a (dark channel prior depth -> closing -> K-means -> centroid) against references.

References: scipy.ndimage (min filter, grey closing), a NumPy Lloyd's K-means and a NumPy
transcription of the module docstring's equations 1-2.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.ndimage as ndi

from jaxheading import DepthParams, depth, depth_heading
from jaxheading._image import as_float
from jaxheading.depth import dark_channel, grey_closing, kmeans_1d

depth_jit = jax.jit(depth_heading)


def tunnel_image(h, w, fx, fy, *, noise=0.02, seed=0, size=0.16):
    """Self-lit tunnel frame, float32 RGB in [0, 1]: lit walls, a black far region at (fx, fy)."""
    rng = np.random.default_rng(seed)
    ys, xs = np.mgrid[0:h, 0:w] + 0.5
    cx, cy = fx * w, fy * h
    r = np.hypot((xs - cx) / w, (ys - cy) / h)
    walls = 0.3 + 0.65 * np.clip(r / 0.7, 0, 1) ** 0.7  # returned light grows toward the border
    d2 = ((xs - cx) / (size * w)) ** 2 + ((ys - cy) / (1.2 * size * h)) ** 2
    grey = walls * (1 - np.exp(-d2))  # light falls off to black at the far point
    tint = np.array([1.0, 0.93, 0.8])
    rgb = grey[..., None] * tint + noise * rng.standard_normal((h, w, 3))
    return np.clip(rgb, 0, 1).astype(np.float32)


def tunnel_uint8(*args, **kwargs):
    return np.round(255 * tunnel_image(*args, **kwargs)).astype(np.uint8)


# --------------------------------------------------------------------------- filters


@pytest.mark.parametrize("patch", [1, 3, 7, 13, 15, 99])  # the filter splits 7 as 3 + 1 + 3
@pytest.mark.parametrize("shape", [(48, 64, 3), (37, 29), (10, 12, 3)])
def test_dark_channel_equals_scipy(patch, shape):
    rng = np.random.default_rng(patch * 100 + shape[0])
    img = rng.random(shape, dtype=np.float32)
    per_pixel = img.min(-1) if img.ndim == 3 else img
    expected = ndi.minimum_filter(per_pixel, size=patch)
    got = np.asarray(jax.jit(dark_channel, static_argnums=1)(img, patch))
    assert got.dtype == np.float32
    np.testing.assert_array_equal(got, expected)  # exact: a min of the same float32 values


@pytest.mark.parametrize("size", [3, 5, 9, 13, 15])
@pytest.mark.parametrize("shape", [(48, 64), (9, 11)])
@pytest.mark.parametrize("dtype", [np.float32, np.uint16])
def test_grey_closing_equals_scipy(size, shape, dtype):
    rng = np.random.default_rng(size + shape[1])
    x = rng.random(shape, dtype=np.float32)
    if dtype == np.uint16:  # the ranks of method a's uint8 path
        x = (x * 767).astype(np.uint16)
    expected = ndi.grey_closing(x, size=(size, size))
    got = np.asarray(jax.jit(grey_closing, static_argnums=1)(x, size))
    assert got.dtype == dtype
    np.testing.assert_array_equal(got, expected)  # exact: max then min of the same values


@pytest.mark.parametrize("size", [3, 5, 7, 13, 15, 99])
@pytest.mark.parametrize("dtype", [np.uint8, np.uint16])
def test_the_gpu_window_in_parts_equals_scipy(size, dtype):
    # a CPU runs lax.reduce_window; a GPU runs 8- and 16-bit maps in parts: called here
    from jaxheading.depth import _extreme, _window_parts

    rng = np.random.default_rng(size)
    x = rng.integers(0, np.iinfo(dtype).max, (37, 50)).astype(dtype)
    for op, high, ref in ((jax.lax.min, True, ndi.minimum_filter),
                          (jax.lax.max, False, ndi.maximum_filter)):
        got = jax.jit(lambda x, op=op, high=high: _window_parts(
            x, size, op, _extreme(x.dtype, high)))(x)
        assert got.dtype == dtype
        np.testing.assert_array_equal(np.asarray(got), ref(x, size=size))


# --------------------------------------------------------------------------- K-means


def kmeans_reference(values, k, iterations):
    """Lloyd's in float64: the documented init, nearest centre (ties low), empty keeps."""
    v = np.asarray(values, np.float64).ravel()
    lo, hi = v.min(), v.max()
    centres = lo + (hi - lo) * (np.arange(k) + 0.5) / k

    def assign(c):
        return np.argmin(np.abs(v[:, None] - c[None, :]), axis=1)  # argmin: first on ties

    for _ in range(iterations):
        labels = assign(centres)
        for j in range(k):
            sel = labels == j
            if sel.any():
                centres[j] = v[sel].mean()
    return centres, assign(centres)


def _mixture(seed, n=20000):
    rng = np.random.default_rng(seed)
    comp = rng.choice(3, size=n, p=[0.5, 0.3, 0.2])
    return (np.array([0.2, 1.0, 2.5])[comp] + rng.normal(0, 0.25, n)).astype(np.float32)


@pytest.mark.parametrize("k", [2, 3, 4, 6])
@pytest.mark.parametrize("iterations", [1, 10])
def test_kmeans_equals_numpy(k, iterations):
    values = _mixture(k * 10 + iterations)
    centres, labels = jax.jit(kmeans_1d, static_argnums=(1, 2))(values, k, iterations)
    ref_centres, ref_labels = kmeans_reference(values, k, iterations)
    # float32 sums of 2e4 values (ours) vs float64 (reference): ~1e-5 relative at worst.
    np.testing.assert_allclose(np.asarray(centres), ref_centres, rtol=1e-4, atol=1e-6)
    assert labels.shape == values.shape and labels.dtype == jnp.int32
    # Values within float32 rounding of a decision boundary may flip: allow 0.1%.
    assert np.mean(np.asarray(labels) == ref_labels) >= 0.999


def test_kmeans_on_image_values():
    img = tunnel_image(60, 80, 0.3, 0.5)
    d = np.asarray(depth_jit(DepthParams(), img).closed)
    centres, labels = kmeans_1d(d, 3, 10)
    ref_centres, ref_labels = kmeans_reference(d, 3, 10)
    np.testing.assert_allclose(np.asarray(centres), ref_centres, rtol=1e-4, atol=1e-6)  # f32 sums
    assert np.mean(np.asarray(labels) == ref_labels) >= 0.999  # boundary flips only


def test_kmeans_empty_cluster_keeps_centre():
    values = np.array([0.0] * 50 + [1.0] * 5, np.float32)
    centres, labels = kmeans_1d(values, 3, 5)
    # init 1/6, 1/2, 5/6: nothing is nearest to 1/2, so it stays; exact in float32.
    np.testing.assert_array_equal(np.asarray(centres), np.array([0.0, 0.5, 1.0], np.float32))
    np.testing.assert_array_equal(np.asarray(labels), np.array([0] * 50 + [2] * 5))


def test_kmeans_tie_goes_to_lower_index():
    values = np.array([0.0, 2.0, 4.0], np.float32)
    centres, labels = kmeans_1d(values, 2, 3)
    # init 1, 3: the value 2 is exactly halfway and joins centre 0 -> centres (1, 4).
    np.testing.assert_array_equal(np.asarray(centres), np.array([1.0, 4.0], np.float32))
    np.testing.assert_array_equal(np.asarray(labels), [0, 0, 1])
    ref_centres, ref_labels = kmeans_reference(values, 2, 3)
    np.testing.assert_array_equal(ref_centres, [1.0, 4.0])
    np.testing.assert_array_equal(ref_labels, [0, 0, 1])


# --------------------------------------------------------------------------- DCP depth


def dcp_depth_reference(img, p: DepthParams):
    """The module docstring's eqs. 1-2 in NumPy (float32 image, float64 arithmetic)."""
    img = np.asarray(img, np.float32)
    h, w, c = img.shape
    dark = ndi.minimum_filter(img.min(-1), size=p.patch)  # exact float32 values
    n_top = max(1, int(round(p.airlight_fraction * h * w)))
    # The n_top largest dark-channel pixels, ties to the lower raster index (lax.top_k's rule).
    top = np.argsort(-dark.ravel().astype(np.float64), kind="stable")[:n_top]
    airlight = img.reshape(-1, c)[top].max(0)
    light = np.maximum(airlight.astype(np.float64), 1e-3)
    t = 1.0 - p.omega * ndi.minimum_filter((img / light).min(-1), size=p.patch)
    t = np.clip(t, p.t_min, 1.0)
    return -np.log(t) / p.scattering, airlight


@pytest.mark.parametrize("fx", [0.25, 0.75])
@pytest.mark.parametrize("params", [DepthParams(), DepthParams(patch=7, omega=0.8, t_min=0.2,
                                                               scattering=1.7)])
def test_depth_equals_numpy_dcp(fx, params):
    img = tunnel_image(120, 160, fx, 0.45, seed=int(fx * 10))
    r = depth_jit(params, img)
    depth, airlight = dcp_depth_reference(img, params)
    np.testing.assert_array_equal(np.asarray(r.airlight), airlight)  # a max of float32 values
    # float32 I / l and log vs float64: a few ulps of values up to -ln(t_min) ~ 2.3.
    np.testing.assert_allclose(np.asarray(r.depth), depth, rtol=0, atol=1e-5)
    np.testing.assert_array_equal(np.asarray(r.closed),
                                  ndi.grey_closing(np.asarray(r.depth),
                                                   size=(params.closing_size,) * 2))


def _uint8_frames():
    rng = np.random.default_rng(8)
    grey = tunnel_uint8(60, 80, 0.6, 0.4, seed=2)[..., 1]
    return {"tunnel": tunnel_uint8(60, 80, 0.3, 0.5, seed=5),
            "grey": grey,  # one channel: 256 candidate values
            "grey as RGB": np.dstack([grey] * 3),  # three equal channels: ties in the ranks
            "three levels": (rng.integers(0, 3, (60, 80, 3)) * 120).astype(np.uint8),
            "near black": rng.integers(0, 3, (60, 80, 3)).astype(np.uint8),  # l at 1e-3
            "noise": rng.integers(0, 256, (60, 80, 3)).astype(np.uint8)}


@pytest.mark.parametrize("kind", list(_uint8_frames()))
@pytest.mark.parametrize("params", [DepthParams(), DepthParams(patch=5, closing_size=9, k=4,
                                                               omega=0.8, t_min=0.05)])
def test_a_uint8_frame_on_ranks_equals_the_numpy_references(kind, params):
    # uint8 frames run on ranks and a histogram (`_depth_levels`): check every map against
    # eqs. 1-2 in NumPy, scipy's closing and a float64 Lloyd's over every pixel
    img = _uint8_frames()[kind]
    r = depth_jit(params, img)
    depth_ref, airlight = dcp_depth_reference(np.asarray(as_float(jnp.asarray(img))), params)
    np.testing.assert_array_equal(np.asarray(r.airlight), airlight)
    np.testing.assert_allclose(np.asarray(r.depth), depth_ref, rtol=0, atol=1e-5)
    closed = np.asarray(r.closed)
    size = (params.closing_size,) * 2
    np.testing.assert_array_equal(closed, ndi.grey_closing(np.asarray(r.depth), size=size))
    assert bool(r.valid) == (closed.max() > closed.min())
    if not r.valid:
        return
    centres, labels = kmeans_reference(closed, params.k, params.iterations)
    # empty clusters keep their init, which the reference takes from the same min and max
    np.testing.assert_allclose(np.asarray(r.centres), centres, rtol=1e-5, atol=1e-6)
    sizes = np.bincount(labels, minlength=params.k)
    far = np.argmin(np.where(sizes > 0, centres, np.inf))
    np.testing.assert_array_equal(np.asarray(r.mask), (labels == far).reshape(closed.shape))


@pytest.mark.parametrize("h,w", [(120, 160), (480, 640)])
@pytest.mark.parametrize("fx", [0.25, 0.75])
def test_far_region_side_and_sign(h, w, fx):
    fy = 0.45
    img = tunnel_image(h, w, fx, fy, seed=3)
    r = depth_jit(DepthParams(), img)
    assert bool(r.valid)
    sx, rate = float(r.sx), float(r.yaw_rate)
    if fx < 0.5:
        assert sx / w < 0.5 and rate > 0  # dark region left -> turn left -> positive (REP-103)
    else:
        assert sx / w > 0.5 and rate < 0  # dark region right -> turn right -> negative
    assert abs(sx - fx * w) < 0.1 * w and abs(float(r.sy) - fy * h) < 0.15 * h
    # Paper magnitude (sx / alpha - 0.5) / beta with beta = 1.25, REP-103 sign.
    assert rate == pytest.approx(-(sx / w - 0.5) / 1.25, abs=1e-6)
    # far = dark: the DCP map is smaller at the far region than on the lit walls.
    depth = np.asarray(r.depth)
    ys, xs = np.mgrid[0:h, 0:w] + 0.5
    far = np.hypot(xs - fx * w, ys - fy * h) < 0.05 * w
    walls = np.zeros((h, w), bool)
    walls[: h // 10], walls[-h // 10:], walls[:, : w // 10], walls[:, -w // 10:] = (True,) * 4
    assert depth[far].mean() < 0.5 * depth[walls].mean()
    # The mask is the NumPy K-means cluster of minimum centre, and holds the far point.
    ref_centres, ref_labels = kmeans_reference(np.asarray(r.closed), 3, 10)
    np.testing.assert_allclose(np.asarray(r.centres), ref_centres, rtol=1e-4)  # f32 sums
    ref_mask = (ref_labels == np.argmin(ref_centres)).reshape(h, w)
    assert np.mean(np.asarray(r.mask) == ref_mask) >= 0.999  # boundary flips only
    assert np.asarray(r.mask)[int(fy * h), int(fx * w)]


def test_mirror_negates_rate():
    img = tunnel_image(120, 160, 0.7, 0.5, seed=8)
    r = depth_jit(DepthParams(), img)
    m = depth_jit(DepthParams(), np.ascontiguousarray(img[:, ::-1]))
    # Mirroring is exact for min/max filters; the float32 centroid sum over a mirrored
    # region differs by rounding only: 1e-4 px on sx, ~1e-6 rad/s on the rate.
    assert float(m.sx) == pytest.approx(160 - float(r.sx), abs=1e-3)
    assert float(m.yaw_rate) == pytest.approx(-float(r.yaw_rate), abs=1e-5)


@pytest.mark.parametrize("fx,seed", [(0.3, 1), (0.65, 2), (0.5, 3)])
def test_centroid_is_mean_of_mask_pixel_centres(fx, seed):
    img = tunnel_image(120, 160, fx, 0.5, seed=seed)
    r = depth_jit(DepthParams(), img)
    ys, xs = np.nonzero(np.asarray(r.mask))
    assert len(xs) > 0
    # float32 sum of up to 2e4 coordinates vs float64 mean: ~1e-5 relative.
    assert float(r.sx) == pytest.approx(np.mean(xs + 0.5), rel=1e-5)
    assert float(r.sy) == pytest.approx(np.mean(ys + 0.5), rel=1e-5)


# --------------------------------------------------------------------------- degenerate input


@pytest.mark.parametrize("value", [0, 128, 255])
def test_constant_image_invalid(value):
    h, w = 40, 56
    r = depth_jit(DepthParams(), np.full((h, w, 3), value, np.uint8))
    assert not bool(r.valid)
    assert float(r.yaw_rate) == 0.0
    assert float(r.sx) == w / 2 and float(r.sy) == h / 2
    for field in ("sx", "sy", "yaw_rate", "depth", "closed", "centres", "airlight"):
        assert np.all(np.isfinite(np.asarray(getattr(r, field)))), field


@pytest.mark.parametrize("value", [0.0, 0.5])
def test_grad_finite_on_degenerate_input(value):
    img = jnp.full((24, 32, 3), value, jnp.float32)
    g = jax.grad(lambda im: depth_heading(DepthParams(), im).depth.sum())(img)
    assert np.all(np.isfinite(np.asarray(g)))


# --------------------------------------------------------------------------- batching, dtypes


def test_batch_equals_loop():
    imgs = np.stack([tunnel_uint8(60, 80, fx, 0.5, seed=s)
                     for s, fx in enumerate((0.2, 0.5, 0.8))] + [np.full((60, 80, 3), 7, np.uint8)])
    params = DepthParams()
    batched = depth_jit(params, imgs)
    assert batched.sx.shape == (4,) and batched.depth.shape == (4, 60, 80)
    for i in range(4):
        single = depth_jit(params, imgs[i])
        for f in ("valid", "mask", "airlight", "depth", "closed"):
            # exact: elementwise ops and min/max reductions do not depend on batching
            np.testing.assert_array_equal(getattr(batched, f)[i], getattr(single, f), err_msg=f)
        for f in ("sx", "sy", "yaw_rate", "centres"):
            # vmap may reorder the float32 sums (K-means means, centroid); a sum of 4800
            # equal values already drifts 3e-5 relative, so 1e-4 as in the K-means test.
            np.testing.assert_allclose(getattr(batched, f)[i], getattr(single, f),
                                       rtol=1e-4, atol=1e-6, err_msg=f)


def test_no_retrace_on_new_values():
    traces = 0

    def f(params, img):
        nonlocal traces
        traces += 1
        return depth_heading(params, img)

    jf = jax.jit(f)
    a = tunnel_image(60, 80, 0.3, 0.5, seed=1)
    b = tunnel_image(60, 80, 0.7, 0.4, seed=2)
    ra = jf(DepthParams(), a)
    rb = jf(DepthParams(omega=0.9, beta=2.0), b)  # new image and new traced gains
    jax.block_until_ready((ra, rb))
    assert traces == 1
    assert float(ra.sx) != float(rb.sx)
    jf(DepthParams(patch=5), a)  # a static field is part of the cache key: retraces
    assert traces == 2


def test_uint8_and_float_agree():
    u8 = tunnel_uint8(120, 160, 0.35, 0.5, seed=4)
    ru = depth_jit(DepthParams(), u8)
    rf = depth_jit(DepthParams(), u8.astype(np.float32) / 255.0)
    for f in ("valid", "mask"):
        np.testing.assert_array_equal(getattr(ru, f), getattr(rf, f), err_msg=f)
    # XLA divides u8 by 255 as a multiply by 1/255: inputs differ by <= 1 ulp (6e-8), which
    # 1 / l and the log stretch to ~1e-6 on D (values up to 2.3); centres are means of D.
    for f in ("depth", "closed", "centres", "airlight"):
        np.testing.assert_allclose(getattr(ru, f), getattr(rf, f), rtol=0, atol=2e-6,
                                   err_msg=f)
    for f in ("sx", "sy", "yaw_rate"):
        # same mask, so the same centroid up to float32 rounding
        np.testing.assert_allclose(getattr(ru, f), getattr(rf, f), rtol=1e-6, err_msg=f)


def test_grey_input_accepted():
    rgb = tunnel_image(60, 80, 0.3, 0.5)
    grey = rgb.mean(-1)
    r2, r1 = depth_jit(DepthParams(), grey), depth_jit(DepthParams(), grey[..., None])
    np.testing.assert_array_equal(r2.depth, r1.depth)  # (H, W) and (H, W, 1) are one image
    assert float(r2.sx) / 80 < 0.5


# --------------------------------------------------------------------------- bad params


@pytest.mark.parametrize("kw,match", [
    ({"patch": 4}, "patch must be an odd integer"),
    ({"patch": 0}, "patch must be an odd integer"),
    ({"closing_size": 2}, "closing_size must be an odd integer"),
    ({"k": 1}, r"k must be an integer in \[2, 64\]"),
    ({"k": 65}, r"k must be an integer in \[2, 64\]"),
    ({"iterations": 0}, r"iterations must be an integer in \[1, 1000\]"),
    ({"patch": 101}, r"patch must be an odd integer in \[1, 99\]"),
    ({"beta": 0.0}, "beta must be a number > 0"),
    ({"t_min": -0.1}, "t_min must be a number > 0"),
    ({"airlight_fraction": 0.0}, "airlight_fraction must be a number in"),
])
def test_bad_params_raise(kw, match):
    with pytest.raises(ValueError, match=match):
        DepthParams(**kw)


def test_image_smaller_than_filter_raises():
    with pytest.raises(ValueError, match="smaller than the filter radius"):
        depth_heading(DepthParams(), np.zeros((6, 40, 3), np.uint8))


def test_bad_image_raises():
    with pytest.raises(ValueError, match=r"\(H, W\)"):
        depth_heading(DepthParams(), np.zeros((20, 20, 2), np.uint8))
    with pytest.raises(TypeError, match="uint8"):
        depth_heading(DepthParams(), np.zeros((20, 20, 3), np.int16))


def _airlight_reference(img, dark, fraction):
    """The n_top largest dark-channel pixels, ties to the lower raster index, by a sort."""
    h, w, c = img.shape
    n_top = max(1, int(round(fraction * h * w)))
    top = np.argsort(-dark.ravel().astype(np.float64), kind="stable")[:n_top]
    return img.reshape(-1, c)[top].max(0)


@pytest.mark.parametrize("kind", ["random", "three levels", "black", "float", "one flat channel"])
def test_the_airlight_equals_a_stable_sort_even_with_ties(kind):
    # Few distinct dark values put many ties at the n_top-th; the raster rule then decides.
    rng = np.random.default_rng(3)
    img = {"random": lambda: rng.integers(0, 256, (37, 53, 3)).astype(np.uint8),
           "three levels": lambda: (rng.integers(0, 3, (37, 53, 3)) * 120).astype(np.uint8),
           "black": lambda: np.zeros((37, 53, 3), np.uint8),
           "float": lambda: rng.random((37, 53, 3)).astype(np.float32),
           "one flat channel": lambda: np.dstack([rng.integers(0, 256, (37, 53)),
                                                  np.full((37, 53), 200),
                                                  rng.integers(0, 256, (37, 53))]
                                                 ).astype(np.uint8)}[kind]()
    x = as_float(jnp.asarray(img))
    for patch in (1, 3):
        dark = dark_channel(x, patch)
        for fraction in (0.001, 0.05, 0.3, 1.0):
            want = _airlight_reference(np.asarray(x), np.asarray(dark), fraction)
            # a uint8 frame comes with its dark channel's uint8 levels
            given = (dark if img.dtype != np.uint8
                     else jnp.round(dark * 255).astype(jnp.uint8))
            got = jax.jit(depth._airlight, static_argnums=2)(jnp.asarray(img), given, fraction)
            np.testing.assert_array_equal(got, want, err_msg=f"fraction {fraction}")
            if img.dtype == np.uint8:  # and by the levels, as a GPU takes uint8 frames
                n_top = max(1, int(round(fraction * dark.size)))
                levels = ndi.minimum_filter(img.min(-1), size=patch)
                got = jax.jit(depth._airlight_levels, static_argnums=2)(img, levels, n_top)
                np.testing.assert_array_equal(got, _airlight_reference(img, levels, fraction))
                assert got.dtype == np.uint8  # and the same as the float frame's, converted:
                np.testing.assert_array_equal(as_float(got), want, err_msg=f"levels {fraction}")
