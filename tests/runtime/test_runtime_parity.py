"""The NumPy runtime (`jaxheading.runtime.estimators`) against the JAX estimators, input by input.

Inputs: random images (uniform noise, blocky noise with equal-area regions, spirals), the
analytic tunnel (`jaxheading.synthetic`), MJX simulator frames and scans (`sim/`), at
120x160, 37x53 grey, a few at 480x640, uint8 and float; random, analytic and simulated
scans. The JAX side runs batched under jit + vmap, as the sim and the tuners run it.

Tolerances, the runtime's acceptance criteria:
  - grey levels, Otsu thresholds, dark / region masks, component boxes and areas,
    airlight, the far cluster's pixels, lidar beam counts: identical;
  - centroids within 1e-3 px (JAX sums pixel positions in float32, we in float64);
  - CNN sx within 1e-5 (the same float32 layers, matmuls summed in another order);
  - yaw rates within 1e-6 rad/s.
"""

from __future__ import annotations

import dataclasses
import json
import math
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

import jaxheading as jh
from jaxheading import rate as jrate
from jaxheading._image import grey_levels as jax_grey_levels
from jaxheading.cnn import Architecture, CnnParams, HeadingCNN, load_weights, weights_dict
from jaxheading.contour import MODES
from jaxheading.lidar import beam_angles
from jaxheading.runtime import estimators as rt
from jaxheading.synthetic import tunnel_frame, tunnel_scan

CENTROID_PX = 1e-3
CNN_SX = 1e-5
RATE = 1e-6


def settings(params) -> dict:
    """A params dataclass as a bundle stores it: through JSON (tuples come back as lists)."""
    return json.loads(json.dumps(dataclasses.asdict(params)))


def run_jax(fn, images: np.ndarray, *args):
    """`fn(image, *args)` over a batch under jit + vmap; the result as NumPy arrays.

    `args` (params, a model) go in as arguments, not closed-over constants, as in the
    tuners: XLA would fold constants into the program and compile much longer.
    """
    batched = jax.vmap(fn, in_axes=(0,) + (None,) * len(args))
    return jax.tree.map(np.asarray, jax.jit(batched)(jnp.asarray(images), *args))


# --------------------------------------------------------------------------- inputs


def _blocky(rng, h, w, block):
    """RGB noise in block x block squares: dark regions made of equal squares (area ties)."""
    small = rng.integers(0, 256, (h // block + 1, w // block + 1, 3), dtype=np.uint8)
    return np.repeat(np.repeat(small, block, 0), block, 1)[:h, :w]


def _spiral(h, w):
    """A dark one-pixel square spiral on a bright ground: one long 8-connected region."""
    n = min(h, w) - 2
    mask = np.zeros((n, n), bool)
    y = x = 0
    dirs = [(0, 1), (1, 0), (0, -1), (-1, 0)]
    lengths = [n - 1] * 3 + [k for k in range(n - 3, 0, -2) for _ in (0, 1)]
    mask[0, 0] = True
    for i, length in enumerate(lengths):
        dy, dx = dirs[i % 4]
        for _ in range(length):
            y, x = y + dy, x + dx
            mask[y, x] = True
    grey = np.full((h, w), 230, np.uint8)
    grey[1:n + 1, 1:n + 1][mask] = 20
    return np.repeat(grey[..., None], 3, -1)


def _handmade(h, w):
    """Edge cases: ties (the first in raster order wins), a spiral, flat, one-level images."""
    tie = np.full((h, w, 3), 200, np.uint8)
    tie[70:80, 10:20] = 10  # 100 px, later in raster order
    tie[5:15, 120:130] = 10  # 100 px, first
    tie[40:45, 60:80] = 10  # 100 px, in between
    diag = np.full((h, w, 3), 210, np.uint8)
    idx = np.arange(min(h, w))
    diag[idx, idx] = 5  # a diagonal line: 8-connected only
    diag[idx[:-10], idx[:-10] + 10] = 5  # a parallel one, shorter
    one_level = np.full((h, w, 3), 128, np.uint8)
    one_level[50:60, 100:130] = 129
    return [tie, diag, _spiral(h, w), np.full((h, w, 3), 77, np.uint8), one_level]


def _tunnel(rng, w, h, seed):
    return tunnel_frame(w, h, yaw=float(rng.uniform(-0.4, 0.4)),
                        offset=float(rng.uniform(-1.2, 1.2)), dust=float(rng.uniform(0, 0.15)),
                        noise=float(rng.uniform(0.005, 0.05)), seed=seed)


def _sim_inputs(n: int = 8):
    """`n` MJX frames (120x160) and lidar scans along the S-shaped mjolkudd tunnel."""
    import mujoco
    from mujoco import mjx

    from jaxheading.sim.camera import CameraParams, render
    from jaxheading.sim.lidar import LidarSensor, lidar_scan
    from jaxheading.sim.tunnel import PRESETS
    from jaxheading.sim.world import make_world

    world = make_world(PRESETS["mjolkudd"])
    meta = world.meta
    rng = np.random.default_rng(7)
    data = mujoco.MjData(world.model)
    mujoco.mj_forward(world.model, data)  # places the tunnel's geoms; C, so nothing compiles
    d = mjx.put_data(world.model, data)
    qpos = []
    for i in np.linspace(20, len(meta.s) - 40, n).astype(int):
        pos = meta.centre[i] + meta.normal[i] * rng.uniform(-0.6, 0.6) + [0.0, 0.0, 1.0]
        yaw = math.atan2(meta.tangent[i, 1], meta.tangent[i, 0]) + rng.uniform(-0.3, 0.3)
        q = data.qpos.copy()
        q[:3], q[3:7] = pos, [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]
        qpos.append(q)
    qpos = jnp.asarray(np.stack(qpos), jnp.float32)
    keys = jax.random.split(jax.random.key(3), n)
    camera = CameraParams(width=160, height=120)
    frames, _ = jax.jit(jax.vmap(lambda q, k: render(world, camera, d, q, k)))(qpos, keys)
    scans, _ = jax.jit(jax.vmap(lambda q, k: lidar_scan(world, LidarSensor(), d, q, k)))(
        qpos, keys)
    return np.asarray(frames), np.asarray(scans)


@pytest.fixture(scope="module")
def sim_inputs():
    return _sim_inputs()


@pytest.fixture(scope="module")
def images(sim_inputs):
    """Batches of one shape and dtype each: {name: (B, H, W[, 3]) array}."""
    rng = np.random.default_rng(0)
    h, w = 120, 160
    small = [_tunnel(rng, w, h, seed) for seed in range(24)]
    small += [rng.integers(0, 256, (h, w, 3), dtype=np.uint8) for _ in range(4)]
    small += [_blocky(rng, h, w, block) for block in (4, 8, 10, 16, 20, 40)]
    small += _handmade(h, w)
    small += list(sim_inputs[0])
    odd = [rng.integers(0, 256, (37, 53), dtype=np.uint8) for _ in range(3)]
    odd += [_tunnel(rng, 53, 37, seed)[..., 1] for seed in range(3)]  # grey (H, W)
    big = [_tunnel(rng, 640, 480, 100), _tunnel(rng, 640, 480, 101),
           rng.integers(0, 256, (480, 640, 3), dtype=np.uint8)]
    floats = [_tunnel(rng, w, h, 200 + s).astype(np.float32) / 255 for s in range(4)]
    floats += [rng.random((h, w, 3), dtype=np.float32) * 1.2 - 0.1 for _ in range(2)]
    return {"120x160": np.stack(small), "37x53 grey": np.stack(odd),
            "480x640": np.stack(big), "120x160 float": np.stack(floats)}


# --------------------------------------------------------------------------- grey, rate


def test_grey_levels_bit_identical():
    v = np.arange(1 << 24, dtype=np.uint32)  # every RGB triple once
    rgb = np.stack([(v >> 16) & 255, (v >> 8) & 255, v & 255], -1).astype(np.uint8)
    rgb = rgb.reshape(4096, 4096, 3)
    np.testing.assert_array_equal(rt.grey_levels(rgb), np.asarray(jax.jit(jax_grey_levels)(rgb)))
    rng = np.random.default_rng(1)
    for x in (rng.random((30, 40, 3)) * 1.4 - 0.2,  # float64, out of range both ways
              (rng.integers(0, 256, (30, 40, 3)) / 255).astype(np.float32),  # round-trips
              rng.random((30, 40, 1), dtype=np.float32),
              rng.integers(0, 256, (30, 40), dtype=np.uint8)):
        want = np.asarray(jax_grey_levels(jnp.asarray(x)))
        got = rt.grey_levels(x)
        assert got.dtype == np.int32 and got.shape == (30, 40)
        np.testing.assert_array_equal(got, want)


def test_centroid_to_yaw_rate():
    rng = np.random.default_rng(2)
    sx = rng.uniform(-100, 800, 2000).astype(np.float32)
    for alpha, beta, limit in ((640, 2.5, 1.0), (160, 1.25, 0.3), (1.0, 2.5, 1.0)):
        s = sx / 640 if alpha == 1.0 else sx
        want = np.asarray(jrate.centroid_to_yaw_rate(s, alpha, beta, limit))
        got = rt.centroid_to_yaw_rate(s, alpha, beta, limit)
        assert got.dtype == np.float32 and got.shape == s.shape
        assert np.abs(got - want).max() <= RATE


# --------------------------------------------------------------------------- method b


@pytest.mark.parametrize("mode", MODES)
def test_contour_parity(images, mode):
    params = jh.ContourParams(mode=mode)
    names = {"paper": list(images), "moments": ["120x160", "480x640"]}.get(mode, ["120x160"])
    worst, n = 0.0, 0
    for name in names:
        batch = images[name]
        want = run_jax(lambda x, p: jh.contour_heading(p, x), batch, params)
        for i, image in enumerate(batch):
            sx, diag = rt.contour_centroid(image, settings(params))
            where = f"{name} #{i}"
            assert diag["valid"] == bool(want.valid[i]), where
            assert diag["threshold"] == int(want.threshold[i]), where  # identical
            assert diag["box"] == tuple(int(v) for v in want.box[i]), where
            assert diag["area"] == int(want.area[i]), where
            np.testing.assert_array_equal(diag["mask"], want.mask[i], err_msg=where)
            err = max(abs(sx - float(want.sx[i])), abs(diag["sy"] - float(want.sy[i])))
            if mode != "moments":
                assert err == 0.0, where  # box centres are exact halves in both
            worst, n = max(worst, err), n + 1
    assert worst <= CENTROID_PX
    print(f"contour {mode}: {n} images, max |d sx|, |d sy| = {worst:.2e} px")


def test_contour_tie_picks_first_in_raster_order():
    tie = _handmade(120, 160)[0]
    _, diag = rt.contour_centroid(tie, settings(jh.ContourParams(mode="paper")))
    assert diag["box"] == (120, 5, 129, 14) and diag["area"] == 100


# --------------------------------------------------------------------------- method a


def test_depth_parity(images):
    params = jh.DepthParams()
    worst, worst_centre, worst_log, n = 0.0, 0.0, 0.0, 0
    for name, batch in images.items():
        want = run_jax(lambda x, p: jh.depth_heading(p, x), batch, params)
        for i, image in enumerate(batch):
            sx, diag = rt.depth_centroid(image, settings(params))
            where = f"{name} #{i}"
            assert diag["valid"] == bool(want.valid[i]), where
            np.testing.assert_array_equal(diag["airlight"], want.airlight[i], err_msg=where)
            # XLA's float32 log is a few ulp off in places, ours is correctly rounded
            np.testing.assert_allclose(diag["closed"], want.closed[i], rtol=1e-6, atol=2e-7,
                                       err_msg=where)
            worst_log = max(worst_log, float(np.abs(diag["closed"] - want.closed[i]).max()))
            np.testing.assert_array_equal(diag["mask"], want.mask[i], err_msg=where)
            err = max(abs(sx - float(want.sx[i])), abs(diag["sy"] - float(want.sy[i])))
            worst, n = max(worst, err), n + 1
            # centres: JAX sums up to 3e5 cluster members in float32, in an order that
            # changes with the batch size (unbatched and vmapped JAX differ as much)
            centre_err = np.abs(diag["centres"] - want.centres[i]).max()
            worst_centre = max(worst_centre, float(centre_err))
    assert worst <= CENTROID_PX
    assert worst_centre <= 1e-3  # depth units (the map spans 0..2.3)
    print(f"depth: {n} images, max |d sx|, |d sy| = {worst:.2e} px, "
          f"max |d centre| = {worst_centre:.1e}, max |d closed| = {worst_log:.1e}")


# --------------------------------------------------------------------------- method c


CNN_CASES = {  # architecture, the image groups it sees
    "paper": (Architecture(), ["120x160", "480x640"]),
    "small": (Architecture(widths=(8, 16, 16), dense=32, size=64), ["37x53 grey",
                                                                     "120x160 float"]),
}


@pytest.mark.parametrize("case", CNN_CASES)
def test_cnn_parity(images, case):
    arch, names = CNN_CASES[case]
    model = HeadingCNN(arch, rngs=nnx.Rngs(4))
    weights = weights_dict(model)
    # A freshly initialised head says ~0.5 for everything: scale it so sx spans (0, 1).
    weights["head.kernel"] = weights["head.kernel"] * 40.0
    model = load_weights(model, weights)
    params = CnnParams(size=arch.size)
    worst, spread = 0.0, []
    for name in names:
        batch = images[name]
        want = run_jax(lambda x, m: jh.cnn_heading(params, m, x), batch, model)
        for i, image in enumerate(batch):
            unit, diag = rt.cnn_centroid(image, weights, arch.to_dict())
            assert diag["valid"] == bool(want.valid[i])  # False for the constant image
            worst = max(worst, abs(unit - float(want.sx_unit[i])))
            spread.append(unit)
    assert worst <= CNN_SX
    assert np.ptp(spread) > 0.2  # the outputs are not all ~0.5
    print(f"cnn {arch.widths}: {len(spread)} images, max |d sx| = {worst:.1e}")


# --------------------------------------------------------------------------- method d


def _scans(sim_scans):
    rng = np.random.default_rng(5)
    out = []
    for _ in range(40):
        r = rng.uniform(0.05, 14.0, 360).astype(np.float32)
        u = rng.random(360)  # sprinkle every kind of invalid return
        r[u < 0.05] = np.nan
        r[(u >= 0.05) & (u < 0.1)] = np.inf
        r[(u >= 0.1) & (u < 0.15)] = 0.0
        r[(u >= 0.15) & (u < 0.17)] = -np.inf
        out.append(r)
    for i in range(30):
        out.append(tunnel_scan(yaw=rng.uniform(-0.6, 0.6), offset=rng.uniform(-1.2, 1.2),
                               noise=0.02, seed=i)[0])
    out += [np.full(360, np.nan, np.float32), np.zeros(360, np.float32)]  # invalid, all open
    return np.concatenate([np.stack(out), sim_scans])


LIDAR_CASES = {
    "paper": jh.LidarParams(),
    "median5": jh.LidarParams(median_window=5),
    "tuned": jh.LidarParams(theta_geom=0.8, max_yaw_rate=3.0, median_window=3,
                            centre_sector=(-0.6, 0.6), left_sector=(0.6, 1.7),
                            right_sector=(-1.7, -0.6), range_min=0.3, range_max=8.0),
}


@pytest.mark.parametrize("case", LIDAR_CASES)
@pytest.mark.parametrize("angles", ["-pi..pi", "0..2pi"])
def test_lidar_parity(sim_inputs, case, angles):
    params = LIDAR_CASES[case]
    a = beam_angles(360) if angles == "-pi..pi" else beam_angles(360, start=0.0)
    scans = _scans(sim_inputs[1])
    want = run_jax(lambda r, p: jh.lidar_heading(p, r, a), scans, params)
    worst, worst_d = 0.0, 0.0
    for i, r in enumerate(scans):
        rate, diag = rt.lidar_yaw_rate(r, a, settings(params))
        assert diag["valid"] == bool(want.valid[i]) and diag["n_beams"] == int(want.n_beams[i])
        worst = max(worst, abs(rate - float(want.yaw_rate[i])))
        for key in ("d_centre", "d_left", "d_right"):  # float32 sums of up to 90 beams
            np.testing.assert_allclose(diag[key], getattr(want, key)[i], rtol=1e-5, atol=1e-4)
        worst_d = max(worst_d, float(np.abs(diag["d_sum"] - [want.sx[i], want.sy[i]]).max()))
    assert worst <= RATE
    print(f"lidar {case} {angles}: {len(scans)} scans, max |d rate| = {worst:.1e} rad/s, "
          f"max |d d_sum| = {worst_d:.1e} m")


# --------------------------------------------------------------------------- no JAX


def test_runtime_runs_without_jax():
    code = textwrap.dedent("""
        import json, sys
        for name in ("jax", "jaxlib", "flax", "mujoco", "optax", "scipy", "cv2"):
            sys.modules[name] = None  # any import of these now fails
        import numpy as np
        from jaxheading.runtime import estimators as rt

        rng = np.random.default_rng(0)
        frame = rng.integers(0, 256, (48, 64, 3), dtype=np.uint8)
        frame[10:30, 40:60] //= 8  # a dark far region on the right
        depth = dict(omega=0.95, t_min=0.1, scattering=1.0, patch=15, closing_size=15, k=3,
                     iterations=10, airlight_fraction=0.001)
        arch = dict(widths=[4, 8], dense=8, kernel=3, dropout=0.5, size=32)
        shapes = {"convs.0.kernel": (3, 3, 1, 4), "convs.0.bias": (4,),
                  "convs.1.kernel": (3, 3, 4, 8), "convs.1.bias": (8,),
                  "dense.kernel": (6 * 6 * 8, 8), "dense.bias": (8,),
                  "head.kernel": (8, 1), "head.bias": (1,)}
        weights = {k: rng.normal(0, 0.3, s).astype(np.float32) for k, s in shapes.items()}
        angles = (-np.pi + 2 * np.pi * np.arange(360) / 360).astype(np.float32)
        lidar = dict(theta_geom=1.047, centre_sector=[-0.785, 0.785],
                     left_sector=[0.785, 1.571], right_sector=[-1.571, -0.785],
                     range_min=0.15, range_max=12.0, max_yaw_rate=1.0, median_window=1)
        out = {
            "a": rt.depth_centroid(frame, depth)[0],
            "b": rt.contour_centroid(frame, {"mode": "paper", "band": 1 / 3})[0],
            "c": rt.cnn_centroid(frame, weights, arch)[0],
            "d": rt.lidar_yaw_rate(np.full(360, 5.0, np.float32), angles, lidar)[0],
        }
        heavy = [m for m in ("jax", "jaxlib", "flax", "mujoco") if sys.modules.get(m)]
        print(json.dumps({"out": out, "heavy": heavy}))
    """)
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=120)
    assert run.returncode == 0, run.stderr
    result = json.loads(run.stdout)
    assert result["heavy"] == []
    out = result["out"]
    assert out["a"] > 32 and out["b"] > 32  # the dark region is right of the centre
    assert 0 < out["c"] < 1
    assert abs(out["d"]) < 1e-6  # a round room: straight on
