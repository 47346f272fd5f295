"""Hostile inputs: the runtime never turns a lie into a valid command.

The rules under test (README, "Conventions" and "Load and step"):
  - message limits: a range_min / range_max from a LaserScan (or passed to step_scan /
    lidar_heading_laserscan) is used only if finite and in [0, 1e4 m], else the bundle's
    (params') stands in; if the pair is then not min < max, the bundle's pair is used;
  - a beam whose angle is NaN / inf is excluded, as a NaN range is; beams that cancel
    (their sum is rounding) give no direction; subnormal ranges and limits count as 0;
  - a float image with a NaN / inf pixel, a constant image (one grey level) and a
    non-finite CNN logit give valid=False, rate 0 and sx at the image centre, in JAX and
    in NumPy, for every camera method; in a JAX batch one bad input changes nothing else;
  - everything else that is not a reading (wrong shapes, dtypes, encodings, fields, sizes
    beyond MAX_PIXELS / MAX_BEAMS) raises ValueError or TypeError, nothing else.

The property tests run JAXHEADING_FUZZ_EXAMPLES examples each (default 200).
"""

from __future__ import annotations

import math
import os
import struct
import zlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

import jaxheading as jh
from jaxheading.cnn import Architecture, HeadingCNN, load_weights, preprocess, weights_dict
from jaxheading.runtime import (
    HeadingRuntime,
    compressed_image_array,
    default_estimator,
    image_array,
    laserscan_arrays,
)
from jaxheading.runtime import estimators as rt
from jaxheading.runtime.bundle import BundleError, write_bundle
from jaxheading.runtime.conventions import FLT_MIN, MAX_BEAMS, MAX_PIXELS, MAX_RANGE
from jaxheading.synthetic import tunnel_frame, tunnel_scan

FUZZ = int(os.environ.get("JAXHEADING_FUZZ_EXAMPLES", "200"))
# The default run (CI) draws the same examples every time; a long run draws fresh ones.
FUZZ_SETTINGS = settings(max_examples=FUZZ, deadline=None, database=None,
                         derandomize="JAXHEADING_FUZZ_EXAMPLES" not in os.environ,
                         suppress_health_check=[HealthCheck.too_slow,
                                                HealthCheck.data_too_large])
REFUSED = (ValueError, TypeError)  # the only ways a step may refuse an input
N, INCREMENT = 360, 2 * math.pi / 360
RATE = 1e-6  # rad/s, the parity suite's tolerance
CAMERAS = ("depth", "contour", "cnn")
ARCH = Architecture(widths=(4, 8), dense=8, size=32)  # small: the forward pass is cheap


def _cnn_weights():
    model = HeadingCNN(ARCH, rngs=nnx.Rngs(4))
    weights = weights_dict(model)
    weights["head.kernel"] = weights["head.kernel"] * 40.0  # outputs spread over (0, 1)
    return weights


CNN_WEIGHTS = _cnn_weights()


def _runtime(method: str, **changes) -> HeadingRuntime:
    estimator = {**default_estimator(method), **changes}
    if method == "cnn":
        estimator.update(arch=ARCH.to_dict(), size=ARCH.size)
        return HeadingRuntime("cnn", estimator, CNN_WEIGHTS)
    return HeadingRuntime(method, estimator)


RUNTIMES = {m: _runtime(m) for m in ("lidar", "depth", "contour", "cnn")}
LIDAR5 = _runtime("lidar", median_window=5)


def _jax(method: str):
    """The JAX estimator of `method`, jitted, on one image or a batch."""
    if method == "cnn":
        model, params = load_weights(HeadingCNN(ARCH, rngs=nnx.Rngs(0)), CNN_WEIGHTS), \
            jh.CnnParams(size=ARCH.size)
        fn = jax.jit(lambda m, x: jh.cnn_heading(params, m, x))
        return lambda x: jax.tree.map(np.asarray, fn(model, jnp.asarray(x)))
    est = jh.methods.get(method)
    fn = jax.jit(lambda p, x: est.run(p, x))
    params = est.params()
    return lambda x: jax.tree.map(np.asarray, fn(params, jnp.asarray(x)))


JAX = {}


def _attempt(step, *args, **kwargs):
    """step(...) or None when it refuses with ValueError / TypeError (anything else fails);
    the outcome is a Hypothesis event, so --hypothesis-show-statistics shows the mix."""
    try:
        out = step(*args, **kwargs)
    except REFUSED as err:
        event(f"refused: {type(err).__name__}: {' '.join(str(err).split()[:2])}")
        return None
    event("valid" if out.valid else "not valid")
    return out


def jax_camera(method: str):
    if method not in JAX:
        JAX[method] = _jax(method)
    return JAX[method]


def _scan(yaw=0.6, offset=0.6):
    ranges, angles = tunnel_scan(N, yaw=yaw, offset=offset)
    return np.asarray(ranges, np.float32), np.asarray(angles, np.float32)


def _msg(ranges, range_min=0.15, range_max=12.0, angle_min=-math.pi, increment=INCREMENT):
    return {"angle_min": angle_min, "angle_increment": increment, "ranges": ranges,
            "range_min": range_min, "range_max": range_max}


def _frame(h=48, w=64, yaw=0.25):
    return tunnel_frame(w, h, yaw=yaw, noise=0.02)


# ------------------------------------------------------------------ the reported probes

BAD_LIMITS = {  # (range_min, range_max) a message may send; none of them is trusted
    "negative max": (0.15, -1.0), "inverted": (20.0, 10.0), "zero max": (0.15, 0.0),
    "NaN max": (0.15, math.nan), "inf max": (0.15, math.inf), "both negative": (-1.0, -2.0),
    "NaN min, max below the bundle's min": (math.nan, 0.1), "-inf, inf": (-math.inf, math.inf),
    "beyond float32": (0.15, 1e39), "equal": (3.0, 3.0), "beyond 10 km": (0.15, 2e4),
}


@pytest.mark.parametrize("limits", BAD_LIMITS)
def test_untrusted_message_limits_give_the_bundles_command(limits):
    """Probe: range_max < 0 gave +1.0 rad/s valid (a full-rate turn); inverted limits a
    valid wrong rate. Now any untrusted pair gives exactly the bundle's result."""
    ranges, angles = _scan()
    lidar = RUNTIMES["lidar"]
    want = lidar.step_scan(ranges, angles)
    assert want.valid and want.yaw_rate == pytest.approx(-0.53, abs=0.01)  # turn right
    got = lidar.step_laserscan(_msg(ranges, *BAD_LIMITS[limits]))
    assert (got.valid, got.yaw_rate) == (want.valid, want.yaw_rate)
    assert lidar.step_scan(ranges, angles, *BAD_LIMITS[limits]) == want


def test_trusted_message_limits_are_used():
    ranges, angles = _scan()
    narrow = RUNTIMES["lidar"].step_laserscan(_msg(ranges, 0.3, 4.0))
    want = rt.lidar_step((ranges, angles), {**default_estimator("lidar"), "range_min": 0.3,
                                            "range_max": 4.0})
    assert narrow.yaw_rate == want["yaw_rate"] != RUNTIMES["lidar"].step_scan(
        ranges, angles).yaw_rate
    # one bad limit falls back alone: a NaN max with a good min keeps that min
    one = RUNTIMES["lidar"].step_laserscan(_msg(ranges, 0.3, math.nan))
    both = RUNTIMES["lidar"].step_laserscan(_msg(ranges, 0.3, 12.0))
    assert one == both


@pytest.mark.parametrize("limits", BAD_LIMITS)
def test_jax_laserscan_applies_the_same_limits_rule(limits):
    """`lidar_heading_laserscan` (concrete or traced limits) agrees with the runtime."""
    ranges, _ = _scan()
    lo, hi = BAD_LIMITS[limits]
    want = RUNTIMES["lidar"].step_laserscan(_msg(ranges, lo, hi))
    p = jh.LidarParams(median_window=5)  # the bundle's default window
    with np.errstate(over="ignore"):  # 1e39 becomes inf in float32, and is not trusted
        eager = jh.lidar_heading_laserscan(p, ranges, -math.pi, INCREMENT, lo, hi)
        traced = jax.jit(lambda r, a, b: jh.lidar_heading_laserscan(
            p, r, -math.pi, INCREMENT, a, b))(ranges, lo, hi)
    for got in (eager, traced):
        assert bool(got.valid) == want.valid
        assert abs(float(got.yaw_rate) - want.yaw_rate) <= 1e-5  # float32 vs float64 angles


def test_replay_does_not_record_a_lie(tmp_path):
    """Probe: replay recorded the +1.0 of a negative range_max. A bag with one such scan."""
    pytest.importorskip("rosbags")
    from rosbags.rosbag2 import Writer
    from rosbags.typesys import Stores, get_typestore

    from jaxheading.replay import replay
    from jaxheading.runtime import write_bundle

    store = get_typestore(Stores.ROS2_HUMBLE)
    t = store.types
    ranges, angles = _scan()
    header = t["std_msgs/msg/Header"](stamp=t["builtin_interfaces/msg/Time"](sec=1, nanosec=0),
                                      frame_id="laser")
    msg = t["sensor_msgs/msg/LaserScan"](
        header=header, angle_min=-math.pi, angle_max=math.pi - INCREMENT,
        angle_increment=INCREMENT, time_increment=0.0, scan_time=0.1, range_min=0.15,
        range_max=-1.0, ranges=ranges, intensities=np.zeros(0, np.float32))
    with Writer(tmp_path / "bag", version=9) as writer:
        conn = writer.add_connection("/scan", "sensor_msgs/msg/LaserScan", typestore=store)
        writer.write(conn, 10**9, store.serialize_cdr(msg, conn.msgtype))
    bundle = write_bundle(tmp_path / "lidar", "lidar", default_estimator("lidar"))
    rows = replay(tmp_path / "bag", bundle, tmp_path / "out")
    want = HeadingRuntime.from_bundle(bundle).step_laserscan(_msg(ranges))  # good limits
    assert rows[0]["valid"] and rows[0]["yaw_rate"] == pytest.approx(want.yaw_rate, abs=1e-6)
    assert want.yaw_rate < -0.5  # a right turn, where the lie said +1.0 (left, full rate)


def test_cli_scan_file_limits_follow_the_same_rule(tmp_path, capsys):
    """Own probe: `jaxheading estimate lidar` put a file's range_min=20, range_max=10 into
    the params unchecked and printed a valid -0.625 (the truth: -0.53)."""
    import json

    from jaxheading.app import cli

    ranges, _ = _scan()
    paths = []
    for lo, hi in ((0.15, 12.0), (20.0, 10.0), (0.15, -1.0)):
        paths.append(tmp_path / f"scan_{lo}_{hi}.npz")
        np.savez(paths[-1], ranges=ranges, angle_min=-math.pi, angle_increment=INCREMENT,
                 range_min=lo, range_max=hi)
    assert cli.main(["estimate", "lidar", *map(str, paths), "--json"]) == 0
    rates = [json.loads(line)["yaw_rate"] for line in capsys.readouterr().out.splitlines()]
    assert rates[0] == rates[1] == rates[2] == pytest.approx(-0.534, abs=1e-3)


def test_depth_nan_pixel_is_invalid_not_an_error():
    """Probe: the depth runtime raised on NaN pixels; JAX's result was another story."""
    image = _frame().astype(np.float32) / 255
    image[10, 20, 1] = np.nan
    got = RUNTIMES["depth"].step_image(image)
    want = jax_camera("depth")(image)
    assert (got.valid, got.yaw_rate, got.sx) == (False, 0.0, 32.0)
    assert (bool(want.valid), float(want.yaw_rate), float(want.sx)) == (False, 0.0, 32.0)


@pytest.mark.parametrize("value", [0, 90, 255])
def test_cnn_constant_image_is_invalid(value):
    """Probe: the CNN said valid=True on a constant image; the README says valid=False."""
    image = np.full((48, 64, 3), value, np.uint8)
    got = RUNTIMES["cnn"].step_image(image)
    want = jax_camera("cnn")(image)
    assert (got.valid, got.yaw_rate, got.sx) == (False, 0.0, 32.0)
    assert (bool(want.valid), float(want.yaw_rate), float(want.sx)) == (False, 0.0, 32.0)


def test_one_grey_level_is_constant_for_the_grey_methods_only():
    """Contour and CNN see 256 grey levels: structure below one level is a constant image
    to them. The depth method takes float pixels as they are (README), so it still sees it."""
    image = _frame().astype(np.float32) / 255 * 0.001  # every pixel rounds to level 0
    for method in ("contour", "cnn"):
        got, want = RUNTIMES[method].step_image(image), jax_camera(method)(image)
        assert (got.valid, got.yaw_rate, bool(want.valid), float(want.yaw_rate)) == \
            (False, 0.0, False, 0.0)
    assert RUNTIMES["depth"].step_image(image).valid == bool(jax_camera("depth")(image).valid)


# ------------------------------------------------------------------ NaN paths, JAX = NumPy


def _bad_images():
    """Float (48, 64, 3) frames that are no reading, by name."""
    good = _frame().astype(np.float32) / 255
    out = {}
    for name, value in (("NaN pixel", np.nan), ("+inf pixel", np.inf),
                        ("-inf pixel", -np.inf)):
        x = good.copy()
        x[30, 50, 0] = value
        out[name] = x
    out["all NaN"] = np.full_like(good, np.nan)
    out["constant 0.5"] = np.full_like(good, 0.5)
    out["constant above 1 (clips to one level)"] = np.full_like(good, 7.0)
    # floats outside [0, 1]: clipped, each of these used to give a valid heading
    out["0..255 floats"] = good * 255
    for name, value in (("a pixel at 1.01", 1.01), ("a pixel at -0.01", -0.01)):
        x = good.copy()
        x[30, 50, 0] = value
        out[name] = x
    return out


BAD_IMAGES = _bad_images()


@pytest.mark.parametrize("method", CAMERAS)
def test_camera_nan_paths_agree(method):
    """Every bad image: valid=False, rate 0, sx at the centre, in JAX (one batch) and NumPy."""
    names = list(BAD_IMAGES)
    want = jax_camera(method)(np.stack([BAD_IMAGES[n] for n in names]))
    for i, name in enumerate(names):
        got = RUNTIMES[method].step_image(BAD_IMAGES[name])
        assert (got.valid, got.yaw_rate, got.sx) == (False, 0.0, 32.0), name
        assert not want.valid[i] and want.yaw_rate[i] == 0.0 and want.sx[i] == 32.0, name
    for image in (np.full((48, 64), 40, np.uint8), np.full((48, 64, 3), 200, np.uint8)):
        got, single = RUNTIMES[method].step_image(image), jax_camera(method)(image)
        assert (got.valid, got.yaw_rate, bool(single.valid), float(single.yaw_rate)) == \
            (False, 0.0, False, 0.0)


@pytest.mark.parametrize("method", CAMERAS)
def test_float_pixels_within_half_a_grey_level_of_0_1_read_as_clipped(method):
    """A renderer's 1 + 1e-4 is rounding, not a wrong scale: within PIXEL_SLACK (half a grey
    level) of [0, 1] a frame stays a reading, the same as its clipped twin."""
    from jaxheading.runtime.conventions import PIXEL_SLACK
    good = _frame().astype(np.float32) / 255
    edge = good.copy()
    edge[good >= np.quantile(good, 0.99)] = 1.0 + 0.9 * PIXEL_SLACK
    edge[good <= np.quantile(good, 0.01)] = -0.9 * PIXEL_SLACK
    want = jax_camera(method)(np.clip(edge, 0, 1))
    assert bool(want.valid)
    for got in (RUNTIMES[method].step_image(edge), jax_camera(method)(edge)):
        assert bool(got.valid) and float(got.yaw_rate) == pytest.approx(float(want.yaw_rate))
        assert float(got.sx) == pytest.approx(float(want.sx))


@pytest.mark.parametrize("method", CAMERAS)
def test_batch_one_bad_image_changes_nothing_else(method):
    good = [(_frame(yaw=y).astype(np.float32) / 255) for y in (-0.3, -0.1, 0.1, 0.3)]
    clean = jax_camera(method)(np.stack(good))
    assert clean.valid.all()
    for name, bad in BAD_IMAGES.items():
        batch = np.stack(good[:2] + [bad] + good[3:])
        out = jax_camera(method)(batch)
        assert not out.valid[2], name
        for field in ("sx", "yaw_rate", "valid"):
            np.testing.assert_array_equal(np.delete(getattr(out, field), 2, 0),
                                          np.delete(getattr(clean, field), 2, 0), err_msg=name)


def _overflowing_weights(what: str) -> dict:
    """Finite float32 weights whose logit is +inf, or NaN, on any image: every product
    overflows alike, so no order of summation can change the result. inf: dense units of
    3e38 times head weights of 2. NaN: the first convolution's bias of 3e38 makes the next
    one's sums (kernel all 1) inf, then the dense units (kernel all 1) inf, and head
    weights of +2 and -2 give inf - inf."""
    weights = {**CNN_WEIGHTS, "head.kernel": np.full((ARCH.dense, 1), 2.0, np.float32)}
    if what == "inf":
        return {**weights, "dense.bias": np.full((ARCH.dense,), 3e38, np.float32)}
    weights["head.kernel"][::2] = -2.0
    return {**weights, "convs.0.bias": np.full_like(CNN_WEIGHTS["convs.0.bias"], 3e38),
            "convs.1.kernel": np.ones_like(CNN_WEIGHTS["convs.1.kernel"]),
            "dense.kernel": np.ones_like(CNN_WEIGHTS["dense.kernel"])}


@pytest.mark.parametrize("what", ["NaN", "inf"])
def test_cnn_non_finite_logit_is_invalid(what):
    """A NaN logit, or an inf one whose sigmoid looks like a position (0 or 1), is no
    estimate. Non-finite weights are refused when loaded (test_hostile_payloads.py), so
    here finite ones overflow float32."""
    image = _frame()
    weights = _overflowing_weights(what)
    est = {**default_estimator("cnn"), "arch": ARCH.to_dict(), "size": ARCH.size}
    got = HeadingRuntime("cnn", est, weights).step_image(image)
    model = load_weights(HeadingCNN(ARCH, rngs=nnx.Rngs(0)), weights)
    want = jh.cnn_heading(jh.CnnParams(size=ARCH.size), model, image)
    assert (got.valid, got.yaw_rate, got.sx) == (False, 0.0, 32.0)
    assert (bool(want.valid), float(want.yaw_rate), float(want.sx)) == (False, 0.0, 32.0)
    logit = float(model.logit(preprocess(image, ARCH.size)[None])[0])
    assert np.isnan(logit) if what == "NaN" else logit == math.inf  # what the weights say


def _bad_scans():
    """(ranges, angles) that hold no usable beam, or only some; by name."""
    ranges, angles = _scan()
    some = angles.copy()
    some[::7] = np.nan  # a few beams without a direction
    some[3] = np.inf
    return {
        "all NaN": (np.full(N, np.nan, np.float32), angles),
        "all -inf": (np.full(N, -np.inf, np.float32), angles),
        "all negative": (np.full(N, -1.0, np.float32), angles),
        "all below range_min": (np.full(N, 0.05, np.float32), angles),
        "all angles NaN": (ranges, np.full(N, np.nan, np.float32)),
        "all angles inf": (ranges, np.full(N, np.inf, np.float32)),
        "some angles NaN": (ranges, some),  # valid: the other beams still count
        "NaN ranges and angles": (np.where(np.arange(N) % 2 == 0, np.nan, ranges)
                                  .astype(np.float32), some),
        # Own probe (found by the fuzz): two beams at +-90 deg cancel; float32 cos(pi/2)
        # (-4e-8) pointed d backwards and NumPy gave +1.0 rad/s valid from 12 m on.
        "two beams cancelling at +-90 deg": (np.where(np.isin(np.arange(N), (90, 270)), 12.0,
                                                      np.nan).astype(np.float32), angles),
    }


BAD_SCANS = _bad_scans()


@pytest.mark.parametrize("window", [1, 5])
def test_lidar_nan_paths_agree(window):
    """JAX once multiplied a NaN angle's cos by a 0 weight, NaN, and voided the whole scan,
    where NumPy kept the other beams; a beam without a direction is now excluded in both."""
    params = jh.LidarParams(median_window=window)
    runtime = _runtime("lidar", median_window=window)
    names = list(BAD_SCANS)
    r = np.stack([BAD_SCANS[n][0] for n in names])
    a = np.stack([BAD_SCANS[n][1] for n in names])
    want = jax.tree.map(np.asarray, jax.jit(lambda p, r, a: jh.lidar_heading(p, r, a))(
        params, r, a))
    for i, name in enumerate(names):
        got = runtime.step_scan(r[i], a[i])
        assert got.valid == bool(want.valid[i]), name
        assert got.diagnostics["n_beams"] == int(want.n_beams[i]), name
        assert abs(got.yaw_rate - float(want.yaw_rate[i])) <= RATE, name
        # (with the median, the two +-90 deg beams fill their neighbours, which do not cancel)
        assert got.valid == (name.startswith(("some", "NaN ranges"))
                             or (name.startswith("two") and window > 1)), name
        if not got.valid:
            assert got.yaw_rate == 0.0 == float(want.yaw_rate[i])
    # a beam without a direction counts nowhere, even where the median fills its range
    ranges, angles = _scan()
    some = BAD_SCANS["some angles NaN"][1]
    lost = int((~np.isfinite(some[90:271])).sum())  # beams 90..270 span the three sectors
    assert runtime.step_scan(ranges, some).diagnostics["n_beams"] == \
        runtime.step_scan(ranges, angles).diagnostics["n_beams"] - lost == 181 - lost


def test_lidar_batch_one_bad_scan_changes_nothing_else():
    params = jh.LidarParams()
    good = np.stack([_scan(yaw=y)[0] for y in (-0.4, -0.2, 0.2, 0.4)])
    angles = np.broadcast_to(_scan()[1], good.shape).copy()
    fn = jax.jit(lambda p, r, a: jh.lidar_heading(p, r, a))
    clean = jax.tree.map(np.asarray, fn(params, good, angles))
    for name, (r, a) in BAD_SCANS.items():
        rb, ab = good.copy(), angles.copy()
        rb[2], ab[2] = r, a
        out = jax.tree.map(np.asarray, fn(params, rb, ab))
        for field in ("yaw_rate", "valid", "n_beams", "sx", "sy"):
            np.testing.assert_array_equal(np.delete(getattr(out, field), 2, 0),
                                          np.delete(getattr(clean, field), 2, 0), err_msg=name)
    # a batch of messages with their own limits, under vmap: one bad pair, the rest alone
    lo = np.array([0.15, 0.3, 0.15, 0.15], np.float32)
    hi = np.array([12.0, 8.0, -1.0, 12.0], np.float32)
    vm = jax.jit(jax.vmap(lambda r, a, b: jh.lidar_heading_laserscan(
        params, r, -math.pi, INCREMENT, a, b)))
    out = vm(good, lo, hi)
    for i in range(4):
        want = RUNTIMES["lidar"].step_laserscan(_msg(good[i], float(lo[i]), float(hi[i])))
        assert bool(out.valid[i]) == want.valid
        assert abs(float(out.yaw_rate[i]) - want.yaw_rate) <= 1e-5


def test_lidar_gradient_is_finite_with_nan_angles_and_ranges():
    r, a = BAD_SCANS["NaN ranges and angles"]
    r = np.where(np.isnan(r), 3.0, r).astype(np.float32)  # differentiate at finite ranges
    r[5] = np.nan  # and one NaN range
    grad = jax.grad(lambda x: jh.lidar_heading(jh.LidarParams(), x, a).yaw_rate)(r)
    assert np.isfinite(np.asarray(grad)).all()


# ------------------------------------------------------------------ refusals: one clear error

CAMERA_REFUSALS = {
    "two channels": (np.zeros((48, 64, 2), np.uint8), None, ValueError),
    "four dims": (np.zeros((1, 48, 64, 3), np.uint8), None, ValueError),
    "one dim": (np.zeros(64, np.uint8), None, ValueError),
    "a scalar": (np.uint8(3), None, ValueError),
    "empty": (np.zeros((0, 64, 3), np.uint8), None, ValueError),
    "one row": (np.zeros((1, 64, 3), np.uint8), None, ValueError),
    "bool": (np.zeros((48, 64), bool), None, TypeError),
    "int16": (np.zeros((48, 64, 3), np.int16), None, TypeError),
    "complex": (np.zeros((48, 64, 3), complex), None, TypeError),
    "strings": ([["a", "b"], ["c", "d"]], None, TypeError),
    "ragged": ([[1, 2], [3]], None, ValueError),
    "None": (None, None, TypeError),
    "unknown encoding": (np.zeros((48, 64, 3), np.uint8), "yuv422", ValueError),
    "encoding not a string": (np.zeros((48, 64, 3), np.uint8), ["rgb8"], TypeError),
    "rgba8 of three channels": (np.zeros((48, 64, 3), np.uint8), "rgba8", ValueError),
    "too many pixels": (np.zeros((2, MAX_PIXELS // 2 + 1), np.uint8), None, ValueError),
}


@pytest.mark.parametrize("case", CAMERA_REFUSALS)
@pytest.mark.parametrize("method", CAMERAS)
def test_step_image_refuses_clearly(method, case):
    image, encoding, error = CAMERA_REFUSALS[case]
    with pytest.raises(error):
        RUNTIMES[method].step_image(image, encoding=encoding)


def test_depth_smaller_than_its_filter_refuses():
    with pytest.raises(ValueError, match="filter radius"):
        RUNTIMES["depth"].step_image(np.zeros((5, 64, 3), np.uint8))


SCAN_REFUSALS = {
    "strings": (["a"] * N, None, TypeError),
    "None ranges": (None, None, TypeError),
    "None entries": ([1.0, None] * 180, None, TypeError),
    "bools": (np.ones(N, bool), None, TypeError),
    "two dims": (np.ones((2, 180), np.float32), np.zeros((2, 180), np.float32), ValueError),
    "(N, 1)": (np.ones((N, 1), np.float32), np.zeros((N, 1), np.float32), ValueError),
    "mismatched": (np.ones(N, np.float32), np.zeros(N - 1, np.float32), ValueError),
    "empty": (np.zeros(0, np.float32), np.zeros(0, np.float32), ValueError),
    "too many beams": (np.ones(MAX_BEAMS + 1, np.float32),
                       np.zeros(MAX_BEAMS + 1, np.float32), ValueError),
    "ragged": ([[1.0], [1.0, 2.0]], None, ValueError),
    "fewer beams than the median window": (np.ones(3, np.float32), np.zeros(3, np.float32),
                                           ValueError),
}


@pytest.mark.parametrize("case", SCAN_REFUSALS)
def test_step_scan_refuses_clearly(case):
    ranges, angles, error = SCAN_REFUSALS[case]
    angles = np.zeros(N, np.float32) if angles is None else angles
    with pytest.raises(error):
        LIDAR5.step_scan(ranges, angles)


@pytest.mark.parametrize("limit", ["12", object(), [12.0], True, {"m": 1}])
def test_step_scan_refuses_ill_typed_limits(limit):
    ranges, angles = _scan()
    with pytest.raises(TypeError, match="range_max must be a number"):
        RUNTIMES["lidar"].step_scan(ranges, angles, 0.15, limit)


DROP = object()  # the field is missing from the message


def _changed(msg: dict, change: dict) -> dict:
    msg = {**msg, **change}
    return {k: v for k, v in msg.items() if v is not DROP}


LASERSCAN_REFUSALS = {
    "no ranges field": ({"ranges": DROP}, ValueError),
    "no angle_min": ({"angle_min": DROP}, ValueError),
    "no range_max": ({"range_max": DROP}, ValueError),
    "ranges None": ({"ranges": None}, TypeError),
    "ranges a dict": ({"ranges": {"a": 1}}, TypeError),
    "angle_min a string": ({"angle_min": "0.5"}, TypeError),
    "increment a list": ({"angle_increment": [0.1]}, TypeError),
    "range_min None": ({"range_min": None}, TypeError),
    "NaN angle_min": ({"angle_min": math.nan}, ValueError),
    "inf increment": ({"angle_increment": math.inf}, ValueError),
    "zero increment": ({"angle_increment": 0.0}, ValueError),
    "empty ranges": ({"ranges": []}, ValueError),
    "intensities too short": ({"intensities": [1.0, 2.0]}, ValueError),
    "intensities strings": ({"intensities": ["x"] * N}, TypeError),
}


@pytest.mark.parametrize("case", LASERSCAN_REFUSALS)
def test_laserscan_adapter_refuses_clearly(case):
    change, error = LASERSCAN_REFUSALS[case]
    msg = _changed(_msg(_scan()[0]), change)
    with pytest.raises(error):
        laserscan_arrays(msg)
    with pytest.raises(error):
        RUNTIMES["lidar"].step_laserscan(msg)


def _image_msg(h=30, w=40, encoding="rgb8", pad=0):
    frame = _frame(h, w)
    channels = 1 if encoding == "mono8" else 3
    pixels = frame[..., :1] if channels == 1 else frame
    step = w * channels + pad
    rows = np.zeros((h, step), np.uint8)
    rows[:, : w * channels] = pixels.reshape(h, -1)
    return {"height": h, "width": w, "encoding": encoding, "step": step,
            "data": rows.tobytes()}


IMAGE_MSG_REFUSALS = {
    "no data": ({"data": DROP}, ValueError),
    "no encoding": ({"encoding": DROP}, ValueError),
    "data None": ({"data": None}, TypeError),
    "encoding None": ({"encoding": None}, TypeError),
    "height a string": ({"height": "30"}, TypeError),
    "width a float": ({"width": 40.0}, TypeError),
    "step a bool": ({"step": True}, TypeError),
    "encoding bytes": ({"encoding": b"rgb8"}, TypeError),
    "encoding yuv": ({"encoding": "yuv422"}, ValueError),
    "zero height": ({"height": 0}, ValueError),
    "negative width": ({"width": -40}, ValueError),
    "step too small": ({"step": 119}, ValueError),
    "data short": ({"data": bytes(30 * 120 - 1)}, ValueError),
    "data long (the header lies)": ({"data": bytes(30 * 120 * 2)}, ValueError),
    "data of floats": ({"data": np.zeros(30 * 120, np.float32)}, TypeError),
    "data above 255": ({"data": [300] * (30 * 120)}, TypeError),
    "data strings": ({"data": ["a"] * (30 * 120)}, TypeError),
    "data an int": ({"data": 30 * 120}, TypeError),
    "huge, data short": ({"height": 10**6, "width": 10**6, "step": 3 * 10**6}, ValueError),
    "huge step": ({"step": 10**15}, ValueError),
}


@pytest.mark.parametrize("case", IMAGE_MSG_REFUSALS)
def test_image_adapter_refuses_clearly(case):
    change, error = IMAGE_MSG_REFUSALS[case]
    msg = _changed(_image_msg(), change)
    with pytest.raises(error):
        image_array(msg)
    with pytest.raises(error):
        RUNTIMES["contour"].step_image_msg(msg)


def test_image_adapter_padded_and_list_data_still_work():
    msg = _image_msg(pad=5)
    base = image_array(msg)
    np.testing.assert_array_equal(image_array({**msg, "data": list(msg["data"])}), base)
    np.testing.assert_array_equal(image_array({**msg, "data": bytearray(msg["data"])}), base)
    assert RUNTIMES["contour"].step_image_msg(msg).valid


def _png(width: int, height: int) -> bytes:
    """A PNG whose header claims width x height (its pixel data is one empty row)."""
    def chunk(kind, body):
        return struct.pack(">I", len(body)) + kind + body + struct.pack(
            ">I", zlib.crc32(kind + body))
    ihdr = struct.pack(">IIBBBBB", width, height, 8, 0, 0, 0, 0)
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(b"\0"))
            + chunk(b"IEND", b""))


def _jpeg_header(width: int, height: int) -> bytes:
    """SOI, an APP0 segment, then a baseline SOF0 claiming width x height."""
    app0 = b"\xff\xe0" + struct.pack(">H", 16) + b"JFIF\0" + bytes(9)
    sof = b"\xff\xc0" + struct.pack(">HBHHB", 11, 8, height, width, 1) + b"\x01\x11\x00"
    return b"\xff\xd8" + app0 + sof + b"\xff\xd9"


COMPRESSED_REFUSALS = {
    "no data": ({"format": "png"}, ValueError),
    "data None": ({"format": "png", "data": None}, TypeError),
    "data an int (would allocate that many bytes)": ({"format": "png", "data": 10**12},
                                                     TypeError),
    "garbage": ({"format": "jpeg", "data": b"\xff\xd8not a jpeg"}, ValueError),
    "empty": ({"format": "png", "data": b""}, ValueError),
    "PNG claiming 10^5 x 10^5": ({"format": "png", "data": _png(10**5, 10**5)}, ValueError),
    "JPEG claiming 65535 x 65535": ({"format": "jpeg", "data": _jpeg_header(65535, 65535)},
                                    ValueError),
    "depth": ({"format": "16UC1; compressedDepth", "data": b"x"}, ValueError),
}


@pytest.mark.parametrize("case", COMPRESSED_REFUSALS)
def test_compressed_adapter_refuses_clearly(case):
    msg, error = COMPRESSED_REFUSALS[case]
    with pytest.raises(error) as err:
        compressed_image_array(msg)
    if "claiming" in case:
        assert "exceeds" in str(err.value)  # refused from the header, before decoding
    with pytest.raises(error):
        RUNTIMES["depth"].step_image_msg(msg)


def test_compressed_size_read_from_real_headers():
    import imageio.v3 as iio

    from jaxheading.runtime.ros import _encoded_size

    frame = _frame(30, 40)
    assert _encoded_size(iio.imwrite("<bytes>", frame, extension=".png")) == (30, 40)
    assert _encoded_size(iio.imwrite("<bytes>", frame, extension=".jpg")) == (30, 40)
    assert _encoded_size(b"GIF89a...") is None


# ------------------------------------------------------------------ property-based


def _trusted(lo, hi, bundle_lo=0.15, bundle_hi=12.0):
    """The documented limits rule, written out again in plain Python (float32 values)."""
    def f32(v):  # float32, and subnormals count as 0
        with np.errstate(over="ignore"):
            v = float(np.float32(v))
        return 0.0 if abs(v) < FLT_MIN else v

    lo, hi = f32(lo), f32(hi)
    trusted = lambda v: math.isfinite(v) and 0 <= v <= MAX_RANGE
    lo = lo if trusted(lo) else f32(bundle_lo)
    hi = hi if trusted(hi) else f32(bundle_hi)
    return (lo, hi) if lo < hi else (f32(bundle_lo), f32(bundle_hi))


SPECIAL = [0.0, -0.0, math.inf, -math.inf, math.nan, 1e-40, -1.0, 0.1, 0.15, 12.0, 30.0,
           1e39, -1e39]
range_values = st.one_of(st.floats(-2.0, 20.0, width=32),  # float32 arrays: no 1e39 here
                         # as float32 (hypothesis refuses elements a float32 array rounds)
                         st.sampled_from([float(np.float32(v)) for v in SPECIAL
                                          if abs(v) != 1e39]),
                         st.floats(width=32))
limit_values = st.one_of(st.floats(-2.0, 30.0), st.sampled_from(SPECIAL), st.floats())
angle_min_values = st.one_of(st.floats(-10.0, 10.0), st.sampled_from([-math.pi, 0.0]),
                             st.floats())
increment_values = st.one_of(st.floats(-0.1, 0.1), st.sampled_from([INCREMENT, -INCREMENT]),
                             st.floats())


def beams(n):
    """(n,) float32 ranges: any values, or a sparse scan (a few beams in NaN or inf)."""
    return st.one_of(hnp.arrays(np.float32, n, elements=range_values),
                     hnp.arrays(np.float32, n, elements=range_values,
                                fill=st.sampled_from([math.nan, math.inf, 0.0])))


@st.composite
def laserscans(draw):
    n = draw(st.integers(1, 400))
    ranges = draw(beams(n))
    msg = {"ranges": ranges if draw(st.booleans()) else ranges.tolist(),
           "angle_min": draw(angle_min_values), "angle_increment": draw(increment_values),
           "range_min": draw(limit_values), "range_max": draw(limit_values)}
    if draw(st.booleans()):
        msg["intensities"] = draw(st.sampled_from([[], np.ones(n), np.ones(n + 1)]))
    return msg, draw(st.booleans()), draw(st.sampled_from([1, 5]))


@FUZZ_SETTINGS
@given(laserscans())
def test_fuzz_laserscan(case):
    msg, clockwise, window = case
    runtime = RUNTIMES["lidar"] if window == 1 else LIDAR5
    out = _attempt(runtime.step_laserscan, msg, clockwise=clockwise)
    if out is None:
        return
    max_rate = runtime.estimator["max_yaw_rate"]
    assert isinstance(out.valid, bool) and math.isfinite(out.yaw_rate)
    assert abs(out.yaw_rate) <= max_rate
    if not out.valid:
        assert out.yaw_rate == 0.0
    # the scan is judged by exactly the documented limits, whatever the message says
    lo, hi = _trusted(msg["range_min"], msg["range_max"])
    scan = laserscan_arrays(msg, clockwise=clockwise)
    want = rt.lidar_step((scan["ranges"], scan["angles"]),
                         {**runtime.estimator, "range_min": lo, "range_max": hi})
    assert (out.valid, out.yaw_rate) == (want["valid"], want["yaw_rate"])
    # no valid command from an input with no usable beam
    r, a = scan["ranges"], scan["angles"]
    r = np.where(np.abs(r) < FLT_MIN, np.float32(0), r)  # subnormal: 0, no return
    lo32, hi32 = np.float32(lo), np.float32(hi)
    usable = np.isfinite(a) & ((r == np.inf) | (r == 0) | (r > hi32) | ((r >= lo32) & (r <= hi32)))
    if not usable.any() or np.isnan(r).all():
        assert not out.valid


@FUZZ_SETTINGS
@given(ranges=beams(N), lo=limit_values,
       hi=limit_values, clockwise=st.booleans(), start=st.sampled_from([-math.pi, 0.0]))
def test_fuzz_laserscan_jax_agrees(ranges, lo, hi, clockwise, start):
    """The JAX `lidar_heading_laserscan` with the same message (traced limits) agrees."""
    msg = _msg(ranges, lo, hi, angle_min=start)
    out = LIDAR5.step_laserscan(msg, clockwise=clockwise)
    event("valid" if out.valid else "not valid")
    sign = -1.0 if clockwise else 1.0  # -(a + i d) = (-a) + i (-d): the same beams in CCW
    with np.errstate(over="ignore"):
        lo32, hi32 = np.float32(lo), np.float32(hi)
    got = _JAX_SCAN(ranges, sign * start, sign * INCREMENT, lo32, hi32)
    assert bool(got.valid) == out.valid
    assert int(got.n_beams) == out.diagnostics["n_beams"]
    assert abs(float(got.yaw_rate) - out.yaw_rate) <= 1e-5  # float32 vs float64 angles


_JAX_SCAN = jax.jit(lambda r, a0, da, lo, hi: jh.lidar_heading_laserscan(
    jh.LidarParams(median_window=5), r, a0, da, lo, hi))


POISON = st.sampled_from([math.nan, math.inf, -math.inf, 2.0, -1.0, 1e30])


def _mostly(common, rare):
    """`common` four times in five, else `rare` (valid inputs must not be the exception)."""
    return st.integers(0, 4).flatmap(lambda i: rare if i == 0 else common)


@st.composite
def images(draw):
    dtype = draw(_mostly(st.sampled_from([np.uint8, np.float32]),
                         st.sampled_from([np.float16, np.float64, np.int16, np.bool_])))
    side = _mostly(st.integers(8, 40), st.integers(0, 7))  # depth needs >= 8 px
    h, w = draw(side), draw(side)
    channels = draw(_mostly(st.sampled_from([None, 3]), st.sampled_from([1, 4, 2])))
    shape = (h, w) if channels is None else (h, w, channels)
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    if draw(st.integers(0, 4)) == 0:  # a constant image
        x = np.full(shape, draw(st.floats(0.0, 1.0)))
    else:
        x = rng.random(shape) ** draw(st.sampled_from([1.0, 3.0]))
    if np.issubdtype(dtype, np.floating):
        x = x.astype(dtype)
        for _ in range(draw(st.integers(0, 3)) if x.size else 0):
            with np.errstate(over="ignore"):  # 1e30 is inf in float16
                x.flat[draw(st.integers(0, x.size - 1))] = draw(POISON)
    else:
        x = (x * 255).astype(dtype)
    channels = 1 if x.ndim == 2 else x.shape[-1]
    right = {1: "mono8", 3: "bgr8", 4: "bgra8"}.get(channels, "rgb8")
    encoding = draw(_mostly(st.sampled_from([None, right]),
                            st.sampled_from(["rgb8", "mono8", "rgba8", "yuv422"])))
    return x, encoding


@FUZZ_SETTINGS
@given(case=images(), method=st.sampled_from(CAMERAS))
def test_fuzz_images(case, method):
    image, encoding = case
    runtime = RUNTIMES[method]
    out = _attempt(runtime.step_image, image, encoding=encoding)
    if out is None:
        return
    max_rate = runtime.estimator["max_yaw_rate"]
    assert isinstance(out.valid, bool) and math.isfinite(out.yaw_rate)
    assert abs(out.yaw_rate) <= max_rate
    width = image.shape[1]
    assert math.isfinite(out.sx) and 0 <= out.sx <= width
    if not out.valid:
        assert out.yaw_rate == 0.0 and out.sx == width / 2
    pixels = image[..., :3] if image.ndim == 3 else image  # alpha is dropped unread
    if not np.isfinite(pixels.astype(np.float64)).all():
        assert not out.valid, "a NaN / inf pixel gave a valid command"
    if np.all(pixels == pixels.flat[0]):
        assert not out.valid, "a constant image gave a valid command"


@st.composite
def image_messages(draw):
    encoding = draw(_mostly(st.sampled_from(["rgb8", "bgr8", "mono8", "rgba8", "bgra8",
                                             "8UC1"]), st.sampled_from(["16UC1", "rgb16"])))
    channels = {"mono8": 1, "8UC1": 1, "rgba8": 4, "bgra8": 4}.get(encoding, 3)
    side = _mostly(st.integers(8, 30), st.sampled_from([-2, 0, 1, 10**5, 10**9]))
    h, w = draw(side), draw(side)
    row = max(w, 0) * channels
    step = draw(_mostly(st.sampled_from([row, row + 3]), st.integers(-1, 130)))
    size = h * step if 0 < h * step <= 20_000 else draw(st.integers(0, 100))
    size = max(size + draw(_mostly(st.just(0), st.sampled_from([-1, 1, 7]))), 0)
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    data = rng.integers(0, 256, size, dtype=np.uint8)
    if draw(st.booleans()):  # a one-level image
        data[:] = data[0] if size else 0
    kind = draw(st.sampled_from(["bytes", "ndarray", "list"]))
    data = {"bytes": data.tobytes(), "ndarray": data, "list": data.tolist()}[kind]
    return {"height": h, "width": w, "step": step, "encoding": encoding, "data": data}


@FUZZ_SETTINGS
@given(msg=image_messages(), method=st.sampled_from(CAMERAS))
def test_fuzz_image_messages(msg, method):
    runtime = RUNTIMES[method]
    try:
        image = image_array(msg)
    except REFUSED as err:
        event(f"adapter refused: {type(err).__name__}: {' '.join(str(err).split()[:2])}")
        return
    assert image.dtype == np.uint8 and image.shape[:2] == (msg["height"], msg["width"])
    out = _attempt(runtime.step_image_msg, msg)
    if out is None:
        return
    assert math.isfinite(out.yaw_rate) and abs(out.yaw_rate) <= runtime.estimator[
        "max_yaw_rate"]
    if not out.valid:
        assert out.yaw_rate == 0.0
    if np.all(image == image.flat[0]):
        assert not out.valid


@pytest.mark.parametrize("limits", [(0.15, 10**400), (10**400, 12.0), (-10**400, 10**400),
                                    (0.15, -10**400)])
def test_limits_beyond_float64_fall_back_like_any_untrusted_limit(limits):
    """Before: step_scan(r, a, 10**400) and a LaserScan's range_max=10**400 raised
    OverflowError; lidar_heading_laserscan too. A Python int beyond float64 is inf."""
    ranges, angles = _scan()
    lidar = RUNTIMES["lidar"]
    want = lidar.step_scan(ranges, angles)
    assert lidar.step_scan(ranges, angles, *limits) == want
    got = lidar.step_laserscan(_msg(ranges, *limits))
    assert (got.valid, got.yaw_rate) == (want.valid, want.yaw_rate)
    with np.errstate(over="ignore"):
        eager = jh.lidar_heading_laserscan(jh.LidarParams(median_window=5), ranges,
                                           -math.pi, INCREMENT, *limits)
    assert abs(float(eager.yaw_rate) - want.yaw_rate) <= 1e-5


def test_huge_angles_are_no_sweep_not_an_overflow():
    ranges, _ = _scan()
    for field in ("angle_min", "angle_increment"):
        with pytest.raises(ValueError, match="must be finite"):
            RUNTIMES["lidar"].step_laserscan({**_msg(ranges), field: 10**400})


def test_long_sequences_are_refused_before_they_are_converted():
    """Before: the 65,536-beam check came after np.asarray: range(10**12) raised
    MemoryError, and a 10**8-item sequence took 800 MB before it was refused."""
    import tracemalloc

    lidar, ranges = RUNTIMES["lidar"], _scan()[0]
    huge = {"ranges": range(10**12), "intensities": range(10**20),
            "nested": [range(10**8)], "angles": range(MAX_BEAMS + 1)}
    tracemalloc.start()
    try:
        for what, value in huge.items():
            scan = {"ranges": value} if what in ("ranges", "nested") else \
                {what: value, "ranges": ranges}
            with pytest.raises(ValueError, match=r"ranges|intensities|angles"):
                if what == "angles":
                    lidar.step_scan(ranges, value)
                else:
                    lidar.step_laserscan({**_msg(ranges), **scan})
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 1 << 20
    assert lidar.step_laserscan({**_msg(list(ranges)), "intensities": []}).valid  # still fine
    assert lidar.step_scan(tuple(ranges), range(len(ranges))) is not None


# ------------------------------------------------------------------ the fourth probe round


@pytest.mark.parametrize("mode", ["CMYK", "LA", "1", "P"])
def test_compressed_images_decode_alike_with_or_without_opencv(mode, monkeypatch):
    """Without OpenCV, a CMYK JPEG was read from its C, M, Y planes (a valid turn the wrong
    way), grey + alpha came back with 2 channels and 1-bit as bools, both refused."""
    import io
    import sys

    from PIL import Image

    frame = _frame()
    image = Image.fromarray(frame).convert(mode)
    data = io.BytesIO()
    image.save(data, "JPEG" if mode == "CMYK" else "PNG", **({"quality": 100}
                                                             if mode == "CMYK" else {}))
    msg = {"format": "jpeg" if mode == "CMYK" else "png", "data": data.getvalue()}
    want = np.asarray(image.convert("RGB" if mode in ("CMYK", "P") else "L"))
    monkeypatch.setitem(sys.modules, "cv2", None)
    got = compressed_image_array(msg)
    tolerance = 3 if mode == "CMYK" else 0  # Pillow's and the JPEG's own CMYK rounding
    assert got.shape == want.shape and np.abs(got.astype(int) - want).max() <= tolerance
    assert RUNTIMES["contour"].step_image_msg(msg).valid


def test_an_image_message_that_could_be_either_kind_is_refused():
    # before: a dict with both went as a CompressedImage, an object with both as an Image
    msg = {**_image_msg(), "format": "png"}
    obj = type("Msg", (), msg)()
    for either in (msg, obj):
        with pytest.raises(ValueError, match="ambiguous"):
            RUNTIMES["contour"].step_image_msg(either)
    assert RUNTIMES["contour"].step_image_msg(type("Msg", (), _image_msg())()).valid


def test_a_strided_memoryview_is_a_type_error():
    strided = np.zeros((24, 64), np.uint8)[:, ::2]
    with pytest.raises(TypeError, match="one contiguous buffer"):
        RUNTIMES["contour"].step_image_msg({"encoding": "mono8", "height": 24, "width": 32,
                                            "step": 32, "data": memoryview(strided)})


@pytest.mark.parametrize("increment", [1e-45, 1e-300, -1e-300, 1e-39])
def test_an_increment_that_is_zero_in_float32_is_refused(increment):
    """Before: every beam at one angle, and a valid 0.955 rad/s command."""
    msg = dict(angle_min=1.0, angle_increment=increment, ranges=np.full(360, 3.0, np.float32),
               range_min=0.1, range_max=12.0)
    with pytest.raises(ValueError, match="the increment non-zero"):
        RUNTIMES["lidar"].step_laserscan(msg)
    with pytest.raises(ValueError, match="the increment non-zero"):
        jh.lidar_heading_laserscan(jh.LidarParams(), msg["ranges"], 1.0, increment)


def test_clockwise_must_be_a_bool():
    angles = np.linspace(-math.pi, math.pi, 360, endpoint=False)
    msg = dict(angle_min=-math.pi, angle_increment=float(angles[1] - angles[0]),
               ranges=np.full(360, 3.0, np.float32), range_min=0.1, range_max=12.0)
    with pytest.raises(TypeError, match="clockwise must be True or False"):
        RUNTIMES["lidar"].step_laserscan(msg, clockwise="false")


@pytest.mark.parametrize("limits", [{"range_max": 3.4e38}, {"range_max": 1e30},
                                    {"range_min": 2e4}])
def test_range_limits_past_a_lidars_reach_are_refused(limits, tmp_path):
    """Before: a bundle with range_max 3.4e38 loaded, and every scan overflowed to invalid
    (1e30: valid). The limits are held to MAX_RANGE, as a message's are."""
    assert all(v > MAX_RANGE for v in limits.values())
    with pytest.raises(ValueError, match="10000"):
        jh.LidarParams(**limits)
    with pytest.raises(BundleError, match="10000"):
        write_bundle(tmp_path / "b", "lidar", {**default_estimator("lidar"), **limits})


@pytest.mark.parametrize("encoding", ["rgba8", "bgr8", "rgb8"])
def test_a_grey_frame_under_a_colour_encoding_is_refused(encoding):
    """Before: refused one way (rgb8 on a colour frame of 4 channels), ignored the other."""
    grey = _frame()[..., 0]
    with pytest.raises(ValueError, match=f"a {encoding} image has"):
        RUNTIMES["contour"].step_image(grey, encoding=encoding)
    with pytest.raises(ValueError, match=f"a {encoding} image has"):
        RUNTIMES["contour"].step_image(grey[..., None], encoding=encoding)
    assert RUNTIMES["contour"].step_image(grey, encoding="mono8").valid
