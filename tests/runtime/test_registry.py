"""Every registered method, through both registries: the JAX estimator (`jaxheading.methods`)
and the NumPy twin the runtime dispatches to (`schema.Method.numpy` via HeadingRuntime).

One table drives it: a method is covered as soon as it is registered. The detailed,
input-by-input parity (masks, thresholds, boxes) is tests/runtime/test_runtime_parity.py.
"""

import jax
import numpy as np
import pytest
from flax import nnx

from jaxheading import methods
from jaxheading.cnn import Architecture, HeadingCNN, weights_dict
from jaxheading.export import estimator_from_params
from jaxheading.runtime import HeadingRuntime, schema
from jaxheading.synthetic import tunnel_frame, tunnel_scan

RATE = 1e-6  # rad/s: float32 on both sides, sums in another order
SX = 1e-3  # px
SMALL = Architecture(widths=(4, 8), dense=16, size=32)

# per method: settings off the defaults that change its output (a second row each)
VARIANTS = {"lidar": {"theta_geom": 0.8, "median_window": 3},
            "depth": {"beta": 0.9, "patch": 7, "k": 4},
            "contour": {"beta": 1.7, "mode": "paper"},
            "cnn": {"beta": 1.1}}


def _readings(sensor: str):
    if sensor == "lidar":
        return [tunnel_scan(yaw=y, offset=o, noise=0.02, seed=i)
                for i, (y, o) in enumerate([(0.3, 0.2), (-0.4, -0.5), (0.0, 0.0)])]
    return [tunnel_frame(160, 120, yaw=y, offset=o, seed=i)
            for i, (y, o) in enumerate([(0.3, 0.2), (-0.4, -0.5), (0.0, 0.0)])]


def test_every_method_has_a_variant_row():
    assert set(VARIANTS) == set(schema.METHODS)


@pytest.mark.parametrize("name", schema.method_names())
@pytest.mark.parametrize("variant", ["default", "variant"])
def test_numpy_twin_steps_like_the_jax_estimator(name, variant):
    est = methods.get(name)
    params = est.params(**(VARIANTS[name] if variant == "variant" else {}))
    model = None
    if est.spec.weights:
        model = HeadingCNN(SMALL, rngs=nnx.Rngs(3))
        params = params.replace(size=SMALL.size)
    weights = {"cnn": weights_dict(model)} if model is not None else None
    runtime = HeadingRuntime(name, estimator_from_params(params, model), weights)
    run = jax.jit(lambda p, r: est.run(p, r, model))
    for reading in _readings(est.sensor):
        want = run(params, reading)
        got = (runtime.step_scan(*reading) if est.sensor == "lidar"
               else runtime.step_image(reading))
        assert got.valid == bool(want.valid), name
        assert got.yaw_rate == pytest.approx(float(want.yaw_rate), abs=RATE), name
        if est.sensor == "camera":
            assert got.sx == pytest.approx(float(want.sx), abs=SX), name
        else:
            assert got.heading == pytest.approx(float(want.heading), abs=1e-5), name
    assert np.isfinite(got.yaw_rate)
