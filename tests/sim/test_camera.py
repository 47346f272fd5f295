"""The simulated forward camera against MuJoCo's C ray caster and a NumPy shading reference."""

import math

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from jaxheading.sim.camera import CameraParams, expose, pixel_rays, render, render_linear
from jaxheading.sim.lidar import sensor_pose
from jaxheading.sim.rays import cast_rays
from jaxheading.sim.tunnel import PRESETS, WALL_GROUP
from jaxheading.sim.world import CAMERA_OFFSET, initial_data, make_world
from jaxheading.synthetic import _camera_rays, vanishing_point_x

SMALL = CameraParams(width=64, height=48)
QUIET = SMALL.replace(shot_noise=0.0, read_noise=0.0)
# float32 ray casting in MJX against float64 mj_ray, ranges up to ~25 m: a few ulps of 25 m
DEPTH_TOL = 1e-4
# float32 shading chain (a dozen products, exp, one sqrt) against float64
SHADE_RTOL = 1e-3

lin_jit = jax.jit(render_linear)
render_jit = jax.jit(render)


@pytest.fixture(scope="module")
def worlds():
    out = {}
    for name in ("straight", "mjolkudd"):
        w = make_world(PRESETS[name])
        out[name] = (w, mjx.forward(w.mx, initial_data(w, jnp.zeros(3), 0.0)))
    return out


def _qpos(d, pos, yaw=0.0, pitch=0.0, roll=0.0):
    """Free-joint qpos, attitude yaw (about z), then pitch (about body y), then roll."""
    quat = np.array([1.0, 0.0, 0.0, 0.0])
    for angle, axis in ((yaw, 2), (pitch, 1), (roll, 0)):
        turn = np.zeros(4)
        turn[0], turn[1 + axis] = math.cos(angle / 2), math.sin(angle / 2)
        mujoco.mju_mulQuat(quat, quat.copy(), turn)
    return d.qpos.at[:3].set(jnp.asarray(pos)).at[3:7].set(jnp.asarray(quat, jnp.float32))


def _mj_reference(world, qpos, params):
    """mj_ray per pixel on the C model: range (-1 -> inf), geom id, normal; LED sites."""
    data = mujoco.MjData(world.model)
    data.qpos[:] = np.asarray(qpos, np.float64)
    mujoco.mj_forward(world.model, data)
    origin = data.site_xpos[world.camera_site].copy()
    rot = data.site_xmat[world.camera_site].reshape(3, 3)
    w, h = params.width, params.height
    f = (w / 2) / math.tan(params.fov / 2)  # the documented convention, written out again
    group = np.array([i == WALL_GROUP for i in range(6)], np.uint8)
    dist = np.empty((h, w))
    geom = np.empty((h, w), np.int64)
    normal = np.zeros((h, w, 3))
    dirs = np.empty((h, w, 3))
    gid, nrm = np.zeros((1, 1), np.int32), np.zeros(3)
    for i in range(h):
        for j in range(w):
            v = np.array([f, -(j + 0.5 - w / 2), -(i + 0.5 - h / 2)])
            v = rot @ (v / np.linalg.norm(v))
            dist[i, j] = mujoco.mj_ray(world.model, data, origin, v, group, True,
                                       world.mav_body, gid, nrm)
            geom[i, j], normal[i, j], dirs[i, j] = gid[0, 0], nrm, v
    dist = np.where(dist < 0, np.inf, dist)
    leds = np.array([data.site_xpos[s] for s in world.led_sites])
    axes = np.array([data.site_xmat[s].reshape(3, 3)[:, 0] for s in world.led_sites])
    return dict(origin=origin, dirs=dirs, dist=dist, geom=geom, normal=normal, leds=leds,
                axes=axes)


def _shade_reference(world, params, ref):
    """The module docstring's formula in float64, with texture = 1 (params.texture = 0)."""
    hit = np.isfinite(ref["dist"])
    p = ref["origin"] + np.where(hit, ref["dist"], 0.0)[..., None] * ref["dirs"]
    n = ref["normal"]
    n = np.where((np.sum(n * ref["dirs"], -1) > 0)[..., None], -n, n)
    e = np.zeros(hit.shape)
    for led, axis in zip(ref["leds"], ref["axes"], strict=True):
        wv = led - p
        r = np.linalg.norm(wv, axis=-1)
        to_led = wv / r[..., None]
        cos_inc = np.maximum(np.sum(n * to_led, -1), 0)
        x = np.clip((-to_led @ axis - math.cos(params.led_cone))
                    / (1 - math.cos(params.led_cone)), 0, 1)
        e += params.led_power * x * x * (3 - 2 * x) * cos_inc / r**2
    g = np.where(hit, ref["geom"], 0)
    albedo = (world.model.geom_rgba[g, :3]
              * world.model.mat_rgba[world.model.geom_matid[g], :3])
    tint = np.array(params.tint)
    t = np.where(hit, np.exp(-params.dust * np.where(hit, ref["dist"], 0.0)), 0.0)[..., None]
    return params.exposure * albedo / np.pi * e[..., None] * tint * t \
        + params.airlight * tint * (1 - t)


POSES = [
    ("straight", dict(pos=[2.0, 0.0, 1.0])),  # looking down the open end
    ("straight", dict(pos=[6.0, -0.8, 1.4], yaw=0.5, pitch=0.1, roll=-0.15)),
    ("mjolkudd", dict(pos=[1.0, 0.0, 1.0])),
    ("mjolkudd", dict(pos=[9.0, 1.2, 0.8], yaw=-0.3, pitch=-0.08, roll=0.2)),
]


@pytest.mark.parametrize("name,pose", POSES)
def test_depth_and_shading_match_mujoco_c(worlds, name, pose):
    world, d = worlds[name]
    qpos = _qpos(d, **pose)
    params = QUIET.replace(texture=0.0)
    linear, depth = lin_jit(world, params, d, qpos)
    ref = _mj_reference(world, qpos, params)
    depth = np.asarray(depth)
    # no-hit pixels agree exactly; hit ranges within DEPTH_TOL (every pixel, not a sample)
    np.testing.assert_array_equal(np.isinf(depth), np.isinf(ref["dist"]))
    hit = np.isfinite(ref["dist"])
    assert hit.sum() > 0.9 * hit.size
    np.testing.assert_allclose(depth[hit], ref["dist"][hit], atol=DEPTH_TOL, rtol=0)
    # shading: where MJX picked the same geom as C (coplanar overlapping boxes at segment
    # seams may pick either one, with a different per-geom albedo)
    origin, rot = sensor_pose(qpos, CAMERA_OFFSET)
    _, geom = cast_rays(world, d, origin, pixel_rays(params).reshape(-1, 3) @ rot.T)
    same = np.asarray(geom).reshape(depth.shape) == ref["geom"]
    assert same.mean() > 0.9
    expected = _shade_reference(world, params, ref)
    np.testing.assert_allclose(np.asarray(linear)[same], expected[same], rtol=SHADE_RTOL,
                               atol=1e-7)


def test_pixel_rays_follow_the_synthetic_convention():
    params = CameraParams(width=40, height=30)
    rays = np.asarray(pixel_rays(params))
    np.testing.assert_allclose(rays, _camera_rays(40, 30, params.fov), atol=1e-6)
    assert rays[0, 0, 1] > 0 and rays[0, 0, 2] > 0  # top-left pixel looks left and up


def _binned(image, depth):
    grey = np.asarray(image, np.float64).mean(-1)
    depth = np.asarray(depth)
    bins = ((0, 3), (3, 6), (6, 12), (12, np.inf))
    means = [grey[(depth >= lo) & (depth < hi)].mean() for lo, hi in bins]
    return means, grey[np.isinf(depth)].mean()


@pytest.mark.parametrize("name,pos", [("straight", [2.0, 0.0, 1.0]),
                                      ("mjolkudd", [1.0, 0.0, 1.0])])
def test_darker_with_distance(worlds, name, pos):
    world, d = worlds[name]
    params = CameraParams(width=80, height=60)
    image, depth = render_jit(world, params, d, _qpos(d, pos), jax.random.key(0))
    (near, mid, far, farthest), none = _binned(image, depth)
    assert near > mid > far > farthest
    assert near > 3 * far
    # the open end (18 m ahead in 'straight', 29 m round the S in 'mjolkudd') is in view
    # and black: airlight + read noise only, no brighter than the farthest walls (the 2 DN
    # allow for eq. 1's l (1 - T) being a hair below l, under the read noise)
    assert np.isinf(np.asarray(depth)).sum() >= 10
    assert none < farthest + 2 and none < 15


def test_exposure_default_wall_at_1p5_m_reads_0p75(worlds):
    # the module docstring's calibration: a rock wall 1.5 m straight ahead, no dust, flat
    # texture, reads 0.75 in the red channel once the wall's albedo factor is divided out
    world, d = worlds["straight"]
    qpos = _qpos(d, [1.5 + CAMERA_OFFSET[0], 0.0, 1.5], yaw=math.pi)  # facing the back wall
    linear, depth = lin_jit(world, SMALL.replace(dust=0.0, texture=0.0), d, qpos)
    back = mujoco.mj_name2id(world.model, mujoco.mjtObj.mjOBJ_GEOM, "back_wall")
    centre = np.asarray(linear)[23:25, 31:33, 0] / world.model.geom_rgba[back, 0]
    np.testing.assert_allclose(np.asarray(depth)[23:25, 31:33], 1.5, atol=1e-3)
    np.testing.assert_allclose(centre, 0.75, atol=0.01)


def test_led_power_is_linear(worlds):
    world, d = worlds["mjolkudd"]
    qpos = _qpos(d, [3.0, 0.5, 1.0], yaw=0.1)
    params = QUIET.replace(dust=0.0, airlight=0.0)
    one, _ = lin_jit(world, params, d, qpos)
    two, _ = lin_jit(world, params.replace(led_power=2 * params.led_power), d, qpos)
    np.testing.assert_allclose(np.asarray(two), 2 * np.asarray(one), rtol=1e-5, atol=1e-9)
    # and through the sensor: undo gamma; quantisation is +-0.5 DN
    key = jax.random.key(0)
    img1 = np.asarray(expose(params, one, key), np.float64) / 255
    img2 = np.asarray(expose(params, two, key), np.float64) / 255
    ok = (img1 > 0.25) & (img2 < 0.95)
    assert ok.mean() > 0.3
    ratio = img2[ok] ** params.gamma / img1[ok] ** params.gamma
    np.testing.assert_allclose(ratio, 2.0, rtol=0.05)


def test_keys_batches_shapes_and_no_recompile(worlds):
    world, d = worlds["straight"]
    params = SMALL
    qposes = jnp.stack([_qpos(d, [2.0 + i, 0.3 * i - 0.3, 1.0], yaw=0.2 * i - 0.2)
                        for i in range(3)])
    keys = jax.random.split(jax.random.key(42), 3)
    f = jax.jit(lambda p, q, k: render(world, p, d, q, k))
    a, depth = f(params, qposes[0], keys[0])
    assert a.dtype == jnp.uint8 and a.shape == (48, 64, 3)
    assert depth.dtype == jnp.float32 and depth.shape == (48, 64)
    b, _ = f(params, qposes[0], keys[0])
    c, _ = f(params, qposes[0], keys[1])
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert np.any(np.asarray(a) != np.asarray(c))
    # new traced values (pose, key, gains): the same compiled function
    f(params.replace(led_power=7.0, dust=0.1), qposes[1], keys[2])
    assert f._cache_size() == 1
    batch = jax.jit(jax.vmap(lambda q, k: render(world, params, d, q, k)))
    images, depths = batch(qposes, keys)
    assert images.shape == (3, 48, 64, 3)
    linears, _ = jax.jit(jax.vmap(lambda q: render_linear(world, params, d, q)))(qposes)
    for i in range(3):
        img, dep = f(params, qposes[i], keys[i])
        # vmapped and single programs are compiled apart: float32 rounding may differ by
        # an ulp (ranges and linear values alike; seen on some CPUs), which can move a
        # pixel across a rounding boundary by 1 DN
        np.testing.assert_allclose(np.asarray(depths[i]), np.asarray(dep), rtol=1e-6)
        lin, _ = lin_jit(world, params, d, qposes[i])
        np.testing.assert_allclose(np.asarray(linears[i]), np.asarray(lin), rtol=1e-5,
                                   atol=1e-8)
        diff = np.abs(np.asarray(images[i], int) - np.asarray(img, int))
        assert diff.max() <= 1 and (diff == 0).mean() > 0.999


def test_gradients_are_finite_where_rays_escape(worlds):
    world, d = worlds["straight"]
    params = SMALL

    def brightness(q, power):
        linear, _ = render_linear(world, params.replace(led_power=power), d, q)
        return linear.mean()

    grad = jax.jit(jax.grad(brightness, argnums=(0, 1)))
    poses = [_qpos(d, [2.0, 0.0, 1.0]),  # the open end in view
             _qpos(d, [0.15, 0.0, 1.0], yaw=math.pi),  # LEDs 5 cm from the back wall
             _qpos(d, [3.0, 1.4, 0.35], yaw=0.7, pitch=0.3)]  # by a wall, near the floor
    for i, qpos in enumerate(poses):
        g_q, g_p = grad(qpos, 10.0)
        assert np.all(np.isfinite(np.asarray(g_q))) and np.isfinite(float(g_p))
        if i != 1:  # at 5 cm the wall in view is outside both LED cones: only airlight
            assert float(g_p) > 0 and np.abs(np.asarray(g_q[:3])).max() > 0
    _, depth = render_linear(world, params, d, poses[0])
    assert np.isinf(np.asarray(depth)).any()


def test_depth_gradient_matches_finite_differences(worlds):
    # the implicit-function gradient of a pixel's range against central differences
    world, d = worlds["straight"]
    qpos = _qpos(d, [4.0, 0.2, 1.1], yaw=0.3)
    pixel = (20, 5)  # upper left: the left wall
    depth_at = jax.jit(lambda q: render_linear(world, SMALL, d, q)[1][pixel])
    g = np.asarray(jax.grad(depth_at)(qpos))
    h = 1e-3
    for i in (0, 1, 2, 6):  # x, y, z, and the yaw part of the quaternion
        step = jnp.zeros_like(qpos).at[i].set(h)
        fd = (float(depth_at(qpos + step)) - float(depth_at(qpos - step))) / (2 * h)
        assert g[i] == pytest.approx(fd, rel=2e-2, abs=2e-3), i


@pytest.mark.parametrize("yaw", [0.25, -0.25])
def test_yawed_mav_sees_the_open_end_on_the_turned_away_side(worlds, yaw):
    # yawed left (+), the tunnel axis, and its black open end, lies right of the image centre
    world, d = worlds["straight"]
    image, _ = render_jit(world, SMALL, d, _qpos(d, [2.0, 0.0, 1.0], yaw=yaw),
                          jax.random.key(3))
    grey = np.asarray(image, np.float64).mean(-1)
    darkest = int(np.argmin(grey.mean(0))) + 0.5
    assert (darkest > SMALL.width / 2) == (yaw > 0)
    # the dark blob of the horizon band (open end and the far walls around it) is centred
    # on the vanishing point, as the depth and contour methods need
    band = grey[18:30].mean(0)
    dark = np.nonzero(band < band.min() + 0.1 * (band.max() - band.min()))[0] + 0.5
    assert dark.mean() == pytest.approx(vanishing_point_x(SMALL.width, yaw=yaw), abs=4)


def test_frames_are_cast_in_tiles_and_come_back_in_rows(worlds):
    """The cast's ray order: each kernel block of consecutive rays is a patch of the frame
    (FRAME_BLOCK rays = two 8 x 4 tiles side by side), `from_tiles` undoes `to_tiles`, and
    the image equals the one cast in rows (1 x 1 tiles) to the bit."""
    import functools

    from jaxheading.sim import camera
    from jaxheading.sim.ray_kernel import FRAME_BLOCK

    h, w = SMALL.height, SMALL.width
    index = np.arange(h * w).reshape(h, w)
    order = np.asarray(camera.to_tiles(jnp.asarray(index)))
    assert sorted(order) == list(range(h * w))
    block = order[:FRAME_BLOCK]
    rows, cols = block // w, block % w
    assert np.ptp(rows) + 1 == camera.TILE[1] and np.ptp(cols) + 1 == 2 * camera.TILE[0]
    assert np.array_equal(camera.from_tiles(jnp.asarray(order), (h, w)), index)
    assert camera.to_tiles(jnp.zeros((h + 1, w, 2))).shape == ((h + 1) * w, 2)  # rows
    world, d = worlds["mjolkudd"]
    q = _qpos(d, [6.0, 0.2, 1.1], yaw=0.3)
    # a fresh lambda per cast: a new trace, which reads the module's order functions
    cast = lambda: [np.asarray(a) for a in jax.jit(lambda q: render_linear(world, QUIET, d, q))(q)]
    tiled = cast()
    by_rows = functools.partial(camera.to_tiles, tile=(1, 1))
    back = functools.partial(camera.from_tiles, tile=(1, 1))
    original = camera.to_tiles, camera.from_tiles
    camera.to_tiles, camera.from_tiles = by_rows, back
    try:
        flat = cast()
    finally:
        camera.to_tiles, camera.from_tiles = original
    for a, b in zip(tiled, flat, strict=True):
        np.testing.assert_array_equal(a, b)
    assert np.isfinite(tiled[1]).mean() > 0.5


@pytest.mark.parametrize("level", [0.15, 0.5])
def test_sensor_noise_has_the_shot_and_read_variance(level):
    """`expose` at gamma 1 on a flat frame: mean the level, variance shot^2 I + read^2 (+ the
    rounding's 1/12 DN^2), independent between channels. Either noise alone is off by
    far more than the tolerance: 0.019 (shot) or 0.020 (read) against 0.028 at I = 0.15."""
    params = CameraParams(gamma=1.0, shot_noise=0.05, read_noise=0.02)
    frame = expose(params, jnp.full((256, 256, 3), level), jax.random.key(7))
    values = np.asarray(frame, np.float64).reshape(-1, 3) / 255
    std = math.sqrt(0.05**2 * level + 0.02**2 + 1 / 12 / 255**2)
    assert (values == 0).mean() < 1e-4  # 0 is 5 sigma or more below: clipping cannot bias
    np.testing.assert_allclose(values.mean(0), level, atol=4 * std / math.sqrt(len(values)))
    np.testing.assert_allclose(values.std(0), std, rtol=0.02)
    correlation = np.corrcoef(values.T)[np.triu_indices(3, 1)]
    assert np.abs(correlation).max() < 0.02


def test_no_sensor_noise_gives_the_rounded_gamma_levels():
    linear = jnp.linspace(0.0, 1.0, 64 * 3).reshape(8, 8, 3)
    params = QUIET.replace(gamma=2.2)
    frame = expose(params, linear, jax.random.key(0))
    want = np.round(255 * np.maximum(np.asarray(linear, np.float64), 1e-8) ** (1 / 2.2))
    np.testing.assert_array_equal(np.asarray(frame), want)
    grad = jax.grad(lambda x: expose(params, x, jax.random.key(0)).astype(jnp.float32).sum())
    assert np.isfinite(np.asarray(grad(linear))).all()


@pytest.mark.parametrize("texture", [0.15, 0.0])
def test_plain_zero_strata_and_wet_skip_their_sines_with_the_same_bits(worlds, texture):
    """Strengths that are plain 0 skip the strata, wet (and texture) factors; traced (as
    domain randomisation passes them) they are computed, and are exactly 1. Without the
    texture XLA folds a constant 1 into the shading's products, which may round the
    last bit otherwise."""
    world, d = worlds["mjolkudd"]
    qpos = _qpos(d, [3.0, 0.3, 1.1], yaw=0.2)
    params = SMALL.replace(texture=texture)
    plain = jax.jit(lambda q: render_linear(world, params, d, q)[0])(qpos)
    traced = lin_jit(world, params, d, qpos)[0]
    np.testing.assert_allclose(np.asarray(plain), np.asarray(traced), rtol=0 if texture
                               else 3e-7, atol=0)
    wet = lin_jit(world, SMALL.replace(wet=0.8, strata=0.3), d, qpos)[0]
    assert np.abs(np.asarray(wet) - np.asarray(plain)).max() > 1e-3  # and they do act


def test_the_textures_sine_in_turns_equals_float64_sin():
    """`_sin_turns` (range reduction and a polynomial) against NumPy's float64 sin, near 0
    and at the turns of points kilometres away, with its derivative 2 pi cos."""
    from jaxheading.sim.camera import _sin_turns

    rng = np.random.default_rng(3)
    u = np.concatenate([np.linspace(-2, 2, 40001), rng.uniform(-5e4, 5e4, 40000)])
    u = u.astype(np.float32)
    got = np.asarray(jax.jit(_sin_turns)(jnp.asarray(u)), np.float64)
    np.testing.assert_allclose(got, np.sin(2 * np.pi * u.astype(np.float64)), rtol=0, atol=2e-7)
    slope = np.asarray(jax.vmap(jax.grad(_sin_turns))(jnp.asarray(u[:40001])), np.float64)
    want = 2 * np.pi * np.cos(2 * np.pi * u[:40001].astype(np.float64))
    np.testing.assert_allclose(slope, want, rtol=0, atol=1e-5)
