"""Inputs an adversarial review found mishandled, each against an independent reference.

- a float frame of any dtype or byte order is computed in float32, as the NumPy runtime
  computes it (the reference: the same frame cast to native float32 by NumPy);
- `scattering` only scales method a's depth map, so inside its bounds the command is the
  one of scattering = 1, in JAX and NumPy; outside them it is refused;
- section 2.2.4's map refuses a known bad gain or limit instead of a constant full turn;
- the runtime keeps the weights it checked; the area resize needs memory of its ends'
  size only, and its bands equal the dense matrix's (and OpenCV's INTER_AREA);
- a LaserScan of more than one turn, or a bad sweep given as arrays, is refused;
- image data must be bytes; an empty weight set and a CNN size mismatch are refused.
"""

from __future__ import annotations

import json
import math
import tracemalloc
from types import SimpleNamespace

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

import jaxheading as jh
from jaxheading import methods
from jaxheading._image import as_float32, grey_levels
from jaxheading.app import cli
from jaxheading.cnn import Architecture, HeadingCNN, weights_dict
from jaxheading.export import export_bundle
from jaxheading.runtime import HeadingRuntime, default_estimator, image_array, laserscan_arrays
from jaxheading.runtime import estimators as rt
from jaxheading.runtime.bundle import BundleError, read_bundle, write_bundle
from jaxheading.runtime.resize import area_taps, area_weights, resize_area
from jaxheading.synthetic import tunnel_frame, tunnel_scan

FRAME = tunnel_frame(64, 48, yaw=0.2)  # uint8 (48, 64, 3)
FLOAT = FRAME.astype(np.float32) / 255.0
ARCH = Architecture(widths=(4,), dense=4, size=32)


def _contour(frame):
    return jh.contour_heading(jh.ContourParams(mode="moments"), frame)


@pytest.mark.parametrize("dtype", [np.float16, np.float64, np.longdouble, ">f4", ">f8"])
def test_a_float_frame_of_any_dtype_is_its_float32_twin(dtype):
    frame = FLOAT.astype(dtype)
    native = frame.astype(np.float32)  # the reference: NumPy's cast
    got, want = _contour(frame), _contour(native)
    assert float(got.sx) == float(want.sx) and bool(got.valid) == bool(want.valid)
    runtime = HeadingRuntime("contour", {**default_estimator("contour"), "mode": "moments"})
    assert abs(runtime.step_image(frame).sx - float(got.sx)) < 1e-4
    np.testing.assert_array_equal(np.asarray(grey_levels(as_float32(frame))),
                                  rt.grey_levels(native))


def test_a_float16_frame_is_quantised_from_float32():
    shade = np.random.default_rng(1).uniform(0.0, 1.0, FLOAT.shape)  # not k / 255 levels
    frame = (0.5 * FLOAT + 0.5 * shade).astype(np.float16)
    want = rt.grey_levels(frame.astype(np.float32))  # round(255 x) in float32, as NumPy
    # float16 arithmetic rounds 255 x itself: 0.1627 * 255 = 41.49 became 42
    assert (np.round(frame * np.float16(255)) != np.round(frame.astype(np.float32) * 255)).any()
    np.testing.assert_array_equal(np.asarray(grey_levels(jnp.asarray(frame))), want)
    assert float(_contour(frame).sx) == float(_contour(frame.astype(np.float32)).sx)


def test_a_big_endian_scan_is_its_native_twin():
    ranges, angles = tunnel_scan(yaw=0.3)
    got = jh.lidar_heading(jh.LidarParams(), ranges.astype(">f8"), angles.astype(">f4"))
    want = jh.lidar_heading(jh.LidarParams(), ranges, angles)
    assert float(got.yaw_rate) == float(want.yaw_rate) != 0.0


@pytest.mark.parametrize("scattering", [1e-6, 1e-3, 1e3, 1e6])
def test_scattering_only_scales_the_depth_map_inside_its_bounds(scattering):
    base = jh.depth_heading(jh.DepthParams(t_min=0.01), FRAME)
    got = jh.depth_heading(jh.DepthParams(t_min=0.01, scattering=scattering), FRAME)
    assert bool(base.valid) and bool(got.valid)
    assert abs(float(got.sx) - float(base.sx)) < 1e-3
    estimator = {**default_estimator("depth"), "t_min": 0.01, "scattering": scattering}
    assert abs(HeadingRuntime("depth", estimator).step_image(FRAME).sx - float(base.sx)) < 1e-3


@pytest.mark.parametrize("scattering", [1.2e-38, 9e-7, 1.1e6, 3e38, math.nan])
def test_scattering_outside_its_bounds_is_refused(scattering):
    with pytest.raises(ValueError, match="scattering"):
        jh.DepthParams(scattering=scattering)
    with pytest.raises(ValueError, match="scattering"):
        HeadingRuntime("depth", {**default_estimator("depth"), "scattering": scattering})


@pytest.mark.parametrize("beta, limit", [(2.5, -1.0), (2.5, 0.0), (2.5, math.nan),
                                         (0.0, 1.0), (-2.5, 1.0), (math.inf, 1.0)])
def test_the_rate_map_refuses_a_known_bad_gain_or_limit(beta, limit):
    for rate in (jh.centroid_to_yaw_rate, rt.centroid_to_yaw_rate):
        with pytest.raises(ValueError):
            rate(320.0, 640.0, beta, limit)


def test_the_rate_map_under_jit_leaves_traced_gains_to_the_gate():
    rate = jax.jit(lambda b: jh.centroid_to_yaw_rate(480.0, 640.0, b, 1.0))
    assert abs(float(rate(2.5)) - (-0.1)) < 1e-6  # -(0.75 - 0.5) / 2.5


def test_the_rate_map_gives_no_command_for_a_nan_centroid_or_a_traced_bad_gain():
    """The map has no valid flag: a NaN centroid, or a gain given as an array that is out of
    its range, gives 0 (no command), never a NaN or a saturated turn; per element."""
    for rate in (jh.centroid_to_yaw_rate, rt.centroid_to_yaw_rate):
        out = np.asarray(rate(np.array([100.0, math.nan, math.inf], np.float32), 640.0, 2.5, 1.0))
        assert out[1:].tolist() == [0.0, 0.0] and abs(out[0] - 0.1375) < 1e-6
    gains = jnp.array([2.5, math.nan, -2.5, 0.0])
    by_beta = jax.jit(jax.vmap(lambda b: jh.centroid_to_yaw_rate(100.0, 640.0, b, 1.0)))(gains)
    assert np.allclose(by_beta, [0.1375, 0.0, 0.0, 0.0])
    for alpha, limit in ((jnp.array(-640.0), 1.0), (640.0, jnp.array(-1.0)),
                         (640.0, jnp.array(math.nan))):
        assert float(jh.centroid_to_yaw_rate(100.0, alpha, 2.5, limit)) == 0.0


@pytest.mark.parametrize("sx", ["320", b"320", True, np.array([True, False])])
def test_the_rate_map_refuses_a_centroid_that_is_no_number(sx):
    with pytest.raises(TypeError, match="sx must be a number"):
        jh.centroid_to_yaw_rate(sx)


@pytest.mark.parametrize("name", [["contour"], None, 3])
def test_a_method_that_is_no_name_is_a_clear_error(name):
    with pytest.raises(ValueError, match="unknown method"):
        methods.get(name)


def test_the_runtime_keeps_the_weights_it_checked():
    weights = {k: np.array(v) for k, v in weights_dict(HeadingCNN(ARCH, rngs=nnx.Rngs(2))).items()}
    estimator = {**default_estimator("cnn"), "arch": ARCH.to_dict(), "size": ARCH.size}
    runtime = HeadingRuntime("cnn", estimator, weights)
    before = runtime.step_image(FRAME)
    weights["head.bias"][:] = np.inf  # the caller's arrays change afterwards
    after = runtime.step_image(FRAME)
    assert (after.sx, after.valid, after.yaw_rate) == (before.sx, before.valid, before.yaw_rate)


@pytest.mark.parametrize("n_in, n_out", [(480, 128), (640, 128), (7, 3), (3, 7), (128, 128),
                                         (1000, 13), (2, 128), (5, 1)])
def test_area_taps_are_the_dense_matrix_band(n_in, n_out):
    index, tap = area_taps(n_in, n_out)
    dense = np.zeros((n_out, n_in), np.float64)
    np.add.at(dense, (np.arange(n_out)[:, None], index), tap)
    np.testing.assert_allclose(dense, area_weights(n_in, n_out), rtol=0, atol=1e-7)


@pytest.mark.parametrize("shape, size", [((480, 640), (128, 128)), ((2, 300), (32, 32)),
                                         ((300, 3), (32, 32)), ((97, 61), (40, 50))])
def test_resize_area_equals_opencv_inter_area(shape, size):
    grey = np.random.default_rng(0).integers(0, 256, shape).astype(np.float32)
    want = cv2.resize(grey, size[::-1], interpolation=cv2.INTER_AREA)
    if shape[0] >= size[0] and shape[1] >= size[1]:  # OpenCV's area rule is for shrinking
        np.testing.assert_allclose(resize_area(grey, *size), want, atol=1e-3)
    reference = area_weights(shape[0], size[0]).astype(np.float64) @ grey @ area_weights(
        shape[1], size[1]).astype(np.float64).T
    np.testing.assert_allclose(resize_area(grey, *size), reference, rtol=1e-5, atol=1e-3)


def test_resizing_a_long_thin_frame_needs_memory_of_its_ends_only():
    grey = np.zeros((2, 200_000), np.float32)
    grey[:, 60_000:] = 200.0
    tracemalloc.start()
    out = resize_area(grey, 128, 128)
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    # the dense (128, 200000) weights alone were 100 MB in float32 (200 MB in float64)
    assert peak < 10 * grey.nbytes, peak  # the bands and their float64 overlaps: ~7 MB
    # output column i spans input [i, i + 1) * 1562.5: column 38 is 0.4 dark, 0.6 lit
    np.testing.assert_allclose(out[:, :38], 0.0, atol=1e-4)
    np.testing.assert_allclose(out[:, 38], 120.0, rtol=1e-4)
    np.testing.assert_allclose(out[:, 39:], 200.0, rtol=1e-4)  # 1563 float32 terms each


def _scan(n, increment=2 * math.pi / 360):
    return SimpleNamespace(angle_min=0.0, angle_increment=increment, ranges=[2.0] * n,
                           range_min=0.15, range_max=12.0, intensities=[])


def test_a_laserscan_of_more_than_one_turn_is_refused():
    assert laserscan_arrays(_scan(361))["ranges"].size == 361  # its last beam on its first
    with pytest.raises(ValueError, match="sweep"):
        laserscan_arrays(_scan(362))


@pytest.mark.parametrize("start, step", [(np.array([-math.pi]), np.array([100.0])),
                                         (np.array([20.0]), 2 * math.pi / 360),
                                         (np.array([-math.pi, 0.0]), np.array(math.nan))])
def test_lidar_heading_laserscan_checks_array_sweeps(start, step):
    ranges = np.full(360, 2.0, np.float32)
    with pytest.raises(ValueError, match="sweep|finite"):
        jh.lidar_heading_laserscan(jh.LidarParams(), ranges, start, step)


def test_image_data_must_be_bytes_not_a_view_of_floats():
    def msg(data):
        return SimpleNamespace(height=2, width=2, encoding="mono8", step=2, data=data,
                               is_bigendian=0)
    pixels = np.arange(4, dtype=np.uint8)
    np.testing.assert_array_equal(image_array(msg(memoryview(pixels.tobytes()))),
                                  pixels.reshape(2, 2))
    with pytest.raises(TypeError, match="bytes"):
        image_array(msg(memoryview(np.zeros(1, np.float32))))


def test_a_bundle_with_an_empty_weight_set_is_refused_when_read(tmp_path):
    weights = weights_dict(HeadingCNN(ARCH, rngs=nnx.Rngs(2)))
    estimator = {**default_estimator("cnn"), "arch": ARCH.to_dict(), "size": ARCH.size}
    path = write_bundle(tmp_path / "b", "cnn", estimator, {"cnn": weights})
    manifest = json.loads((path / "manifest.json").read_text())
    manifest["weights"]["cnn"]["arrays"] = {}
    (path / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(BundleError, match="manifest.json.*non-empty"):
        read_bundle(path)


def test_a_cnn_export_refuses_params_of_another_size(tmp_path):
    model = HeadingCNN(ARCH, rngs=nnx.Rngs(2))
    with pytest.raises(BundleError, match="size"):
        export_bundle(tmp_path / "x", jh.CnnParams(size=64), model)
    assert not (tmp_path / "x").exists()
    ok = export_bundle(tmp_path / "ok", jh.CnnParams(size=ARCH.size), model)
    assert read_bundle(ok).estimator["size"] == ARCH.size


def test_the_export_command_refuses_a_size_the_network_does_not_take(tmp_path, capsys):
    folder = tmp_path / "run"
    folder.mkdir()
    np.savez(folder / "weights.npz", **weights_dict(HeadingCNN(ARCH, rngs=nnx.Rngs(2))))
    (folder / "arch.json").write_text(json.dumps(ARCH.to_dict()))
    argv = ["export", "--method", "cnn", "--weights", str(folder), "--out", str(tmp_path / "b")]
    rc = cli.main(argv + ["--size", "64"])
    err = capsys.readouterr().err
    assert rc == 2 and "--size 64" in err and err.count("\n") == 1, err
    assert not (tmp_path / "b").exists()
    assert cli.main(argv) == 0
    assert read_bundle(tmp_path / "b").estimator["size"] == ARCH.size


def _lidar_pair():
    return HeadingRuntime("lidar", default_estimator("lidar")), tunnel_scan(yaw=0.3)


def test_masked_arrays_are_refused_not_read_without_their_mask():
    """np.asarray drops a mask: the masked values were read as measurements."""
    runtime, (ranges, angles) = _lidar_pair()
    masked = np.ma.masked_array(ranges, mask=ranges > 5)
    frame = np.ma.masked_array(FRAME, mask=FRAME > 0)
    contour = HeadingRuntime("contour", default_estimator("contour"))
    for call in (lambda: jh.lidar_heading(jh.LidarParams(), masked, angles),
                 lambda: runtime.step_scan(masked, angles),
                 lambda: jh.contour_heading(jh.ContourParams(), frame),
                 lambda: contour.step_image(frame)):
        with pytest.raises(TypeError, match="is a masked array: fill it first"):
            call()


@pytest.mark.parametrize("dtype", [object, "<U8", "datetime64[s]", "timedelta64[ms]"])
def test_a_scan_of_no_numbers_is_the_runtimes_type_error_in_jax_too(dtype):
    runtime, (ranges, angles) = _lidar_pair()
    for call in (lambda: jh.lidar_heading(jh.LidarParams(), ranges.astype(dtype), angles),
                 lambda: runtime.step_scan(ranges.astype(dtype), angles)):
        with pytest.raises(TypeError, match="ranges must be numbers, got dtype"):
            call()


def test_bfloat16_readings_are_floats_everywhere_computed_in_float32():
    """bfloat16 (ml_dtypes', NumPy's kind 'V') is taken as a float by JAX and the runtime
    alike, as its float32 values (it was a valid scan in JAX, a TypeError in the runtime
    and for images 'must be ... float, got dtype bfloat16')."""
    import ml_dtypes

    runtime, (ranges, angles) = _lidar_pair()
    low = ranges.astype(ml_dtypes.bfloat16)
    want = runtime.step_scan(low.astype(np.float32), angles)
    assert runtime.step_scan(low, angles).yaw_rate == want.yaw_rate
    jax_rate = float(jh.lidar_heading(jh.LidarParams(), jnp.asarray(low), angles).yaw_rate)
    assert abs(jax_rate - want.yaw_rate) < 1e-6
    frame = (FRAME / 255).astype(ml_dtypes.bfloat16)
    twin = frame.astype(np.float32)
    contour = HeadingRuntime("contour", default_estimator("contour"))
    assert contour.step_image(frame).yaw_rate == contour.step_image(twin).yaw_rate
    for fn, params in ((jh.contour_heading, jh.ContourParams()),
                       (jh.depth_heading, jh.DepthParams())):
        assert float(fn(params, frame).yaw_rate) == float(fn(params, twin).yaw_rate)
