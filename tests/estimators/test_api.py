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
    for bad in ({divisor: np.array(np.nan)}, {"max_yaw_rate": np.array(-1.0)},
                {"max_yaw_rate": np.array(np.nan)}, {"max_yaw_rate": np.array(0.0)}):
        out = _estimate(method, params.replace(**bad), reading)
        assert not bool(out.valid) and float(out.yaw_rate) == 0.0, (bad, out.yaw_rate)
