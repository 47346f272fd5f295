"""Package surface: cheap imports, the centroid -> rate map, and the presets."""

import math
import subprocess
import sys

import jax
import numpy as np
import pytest

import jaxheading as jh
from jaxheading import rate
from jaxheading.params import default_params


def _run(code: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=120)


def test_import_is_lazy_and_runtime_needs_no_jax():
    # `import jaxheading` loads no JAX; the NumPy runtime works with JAX made unimportable.
    code = (
        "import sys; sys.modules['jax'] = None\n"
        "import numpy as np, jaxheading, jaxheading.runtime as rt\n"
        "m = np.zeros((5, 5), bool); m[1:4, 1:4] = True\n"
        "print(len(rt.moore_boundary(m)), 'jaxlib' in sys.modules)\n"
    )
    out = _run(code)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["8", "False"]


def test_public_api_is_explicit():
    for name in ("lidar_heading", "contour_heading", "depth_heading", "otsu_threshold",
                 "centroid_to_yaw_rate", "LidarParams", "ContourParams", "DepthParams"):
        assert name in jh.__all__
        assert callable(getattr(jh, name))
    with pytest.raises(AttributeError):
        jh.no_such_name  # noqa: B018


def test_centroid_to_rate_sign_and_magnitude():
    f = jax.jit(jh.centroid_to_yaw_rate)
    assert float(f(320.0, 640, 2.5)) == 0.0
    # open space on the right of the image turns right: negative (clockwise) yaw rate
    assert float(f(640.0, 640, 2.5)) == pytest.approx(-0.2)
    assert float(f(0.0, 640, 2.5)) == pytest.approx(0.2)
    assert float(f(640.0, 640, 1.25)) == pytest.approx(-0.4)  # the paper's Fig. 8 limits
    # the clip, and the shape of a batch
    assert float(f(640.0, 640, 0.1, 1.0)) == pytest.approx(-1.0)
    assert f(np.linspace(0, 640, 9), 640, 2.5).shape == (9,)
    g = jax.grad(lambda b: jh.centroid_to_yaw_rate(500.0, 640.0, b))(2.5)
    assert math.isfinite(float(g)) and float(g) > 0  # larger beta, smaller right turn


def test_presets_follow_the_paper():
    assert jh.DepthParams().beta == rate.BETA_DEPTH == 1.25
    assert jh.ContourParams().beta == rate.BETA_CONTOUR == 2.5
    p = jh.LidarParams()
    assert p.theta_geom == pytest.approx(math.pi / 3)
    assert p.centre_sector == pytest.approx((-math.pi / 4, math.pi / 4))
    assert p.left_sector == pytest.approx((math.pi / 4, math.pi / 2))
    assert p.right_sector == pytest.approx((-math.pi / 2, -math.pi / 4))
    assert (p.range_min, p.range_max) == (0.15, 12.0)
    assert jh.DepthParams().patch == 15


def test_params_are_pytrees_with_static_sizes():
    leaves, tree = jax.tree.flatten(jh.DepthParams())
    assert 15 not in leaves  # patch is static: part of the jit key, never traced
    assert jh.DepthParams(patch=7) != jh.DepthParams()
    rebuilt = jax.tree.unflatten(tree, leaves)
    assert rebuilt == jh.DepthParams()


def _one_reading(method):
    """A reading each method turns into a clear, non-zero valid command."""
    if method == "lidar":
        angles = jh.lidar.beam_angles(360)
        ranges = np.full(360, 3.0, np.float32)
        ranges[200:240] = 9.0  # open on the left
        return ranges, angles
    img = np.full((48, 64, 3), 200, np.uint8)
    img[:, 44:56] = 5  # a dark opening right of the centre
    return (img,)


def _estimate(method, params, reading):
    if method == "cnn":
        from flax import nnx

        from jaxheading.cnn import Architecture, HeadingCNN
        model = HeadingCNN(Architecture(widths=(2,), dense=4), rngs=nnx.Rngs(0))
        return jh.cnn_heading(params, model, *reading)
    return getattr(jh, f"{method}_heading")(params, *reading)


@pytest.mark.parametrize("method", ["lidar", "depth", "contour", "cnn"])
def test_gains_given_as_arrays_that_make_no_command_give_an_invalid_one(method):
    # Arrays pass the schema unchecked (they may be traced); a NaN divisor or a clip that is
    # not > 0 must then say invalid with rate 0, not a valid NaN or a constant full turn.
    params = default_params(method)
    divisor = "theta_geom" if method == "lidar" else "beta"
    reading = _one_reading(method)
    good = _estimate(method, params.replace(**{divisor: np.array(getattr(params, divisor))}),
                     reading)
    assert bool(good.valid) and float(good.yaw_rate) != 0.0
    # and every traced setting out of the schema's range (a divisor <= 0 or inf made a
    # valid full turn, an inf clip a 559 rad/s command, a negative range_max a valid turn)
    extra = {"lidar": [{"range_max": np.array(-1.0)}, {"range_min": np.array(20.0)},
                       {"range_min": np.array(-0.5)},
                       {"centre_sector": (np.array(0.5), np.array(-0.5))}],
             "depth": [{"scattering": np.array(-1.0)}, {"alpha": np.array(np.inf)},
                       {"omega": np.array(1.5)}, {"t_min": np.array(1.0)}],
             "contour": [{"alpha": np.array(0.0)}, {"alpha": np.array(-64.0)}],
             "cnn": []}[method]
    for bad in ({divisor: np.array(np.nan)}, {"max_yaw_rate": np.array(-1.0)},
                {"max_yaw_rate": np.array(np.nan)}, {"max_yaw_rate": np.array(0.0)},
                {divisor: np.array(-1.0)}, {divisor: np.array(0.0)},
                {divisor: np.array(np.inf)}, {"max_yaw_rate": np.array(np.inf)},
                {"max_yaw_rate": np.array(13.0)}, *extra):
        out = _estimate(method, params.replace(**bad), reading)
        assert not bool(out.valid) and float(out.yaw_rate) == 0.0, (bad, out.yaw_rate)
    # the same rules under vmap, one drone's gains at a time
    gains = np.array([getattr(params, divisor), np.nan, -1.0, 0.0, np.inf], np.float32)
    if method != "cnn":  # (its model is no pytree argument here)
        valid = jax.vmap(lambda g: _estimate(method, params.replace(**{divisor: g}),
                                             reading).valid)(gains)
        np.testing.assert_array_equal(valid, [True, False, False, False, False])


def test_lidar_params_with_limits_out_of_order_are_refused_when_made():
    with pytest.raises(ValueError, match="range_min 20.0 must be below"):
        jh.LidarParams(range_min=20.0, range_max=12.0)
    jh.LidarParams(range_min=np.array(20.0))  # an array: judged by the estimator instead


def test_numpy_scalar_sweeps_are_checked_like_python_numbers():
    ranges, _ = _one_reading("lidar")
    params = jh.LidarParams()
    for start, step in ((np.float32(0.0), np.float32(0.0)), (np.float32(-3.14), np.float32(100)),
                        (0.0, np.int64(1)), (jax.numpy.float32(0.0), 0.0)):
        with pytest.raises(ValueError, match="scan angle_min"):
            jh.lidar_heading_laserscan(params, ranges, start, step)
    out = jh.lidar_heading_laserscan(params, ranges, np.float32(-math.pi),
                                     np.float32(2 * math.pi / 360))
    assert bool(out.valid)


def test_scans_of_any_float_are_estimated_in_float32_as_the_runtime_does():
    from jaxheading.runtime import HeadingRuntime, default_estimator

    ranges, angles = _one_reading("lidar")
    ranges = ranges + np.linspace(0, 0.37, 360, dtype=np.float32)  # not exact in float16
    half = ranges.astype(np.float16)
    runtime = HeadingRuntime("lidar", default_estimator("lidar"))
    want = runtime.step_scan(half, angles.astype(np.float16))
    got = jh.lidar_heading(jh.LidarParams(), half, angles.astype(np.float16))
    assert got.yaw_rate.dtype == np.float32
    assert abs(float(got.yaw_rate) - want.yaw_rate) <= 1e-6


def test_mismatched_scan_shapes_and_readings_are_refused_in_one_line():
    ranges, angles = _one_reading("lidar")
    params = jh.LidarParams()
    for r, a in ((np.stack([ranges] * 2), np.stack([angles] * 3)),
                 (ranges, np.stack([angles] * 2))):
        with pytest.raises(ValueError, match="angles must be"):
            jh.lidar_heading(params, r, a)
    with pytest.raises(TypeError, match=r"reads a \(ranges, angles\) pair"):
        jh.methods.get("lidar").run(params, np.zeros((48, 64, 3), np.uint8))


@pytest.mark.parametrize("method", ["depth", "contour", "lidar", "cnn"])
@pytest.mark.parametrize("wrong", ["another method's", None, {"beta": 2.5}])
def test_an_estimator_given_params_that_are_not_its_own_says_so(method, wrong):
    """A wrong params object failed deep inside with an AttributeError naming a setting."""
    from jaxheading import methods
    from jaxheading.synthetic import tunnel_frame, tunnel_scan

    if wrong == "another method's":
        wrong = default_params("lidar" if method != "lidar" else "contour")
    est = methods.get(method)
    reading = tunnel_scan() if method == "lidar" else tunnel_frame(64, 48, seed=1)
    args = (*reading,) if method == "lidar" else (reading,)
    model = (None,) if method == "cnn" else ()  # the params are judged first
    with pytest.raises(TypeError, match=f"method {method} takes {est.params.__name__}, got "
                                        f"{type(wrong).__name__}"):
        est.fn(wrong, *model, *args)


def test_the_cnn_estimator_given_no_model_says_so():
    from jaxheading.synthetic import tunnel_frame

    with pytest.raises(TypeError, match="method cnn takes a HeadingCNN model, got dict"):
        jh.cnn_heading(jh.CnnParams(), {"conv1.kernel": 0}, tunnel_frame(64, 48, seed=1))
