"""Domain randomisation (`sim.randomise`) against NumPy, SciPy and OpenCV references."""

import dataclasses
import math

import cv2
import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from scipy.ndimage import uniform_filter1d
from scipy.spatial.transform import Rotation

from jaxheading.sim import truth
from jaxheading.sim.camera import (
    CameraParams,
    _irradiance,
    pixel_rays,
    render_scene,
    render_scene_linear,
)
from jaxheading.sim.randomise import (
    Randomisation,
    draw,
    motion_blur,
    reduce_resolution,
    render_randomised,
    tilt,
)
from jaxheading.sim.rays import scene_of
from jaxheading.sim.tunnel import PRESETS
from jaxheading.sim.world import CAMERA_OFFSET, LED_OFFSETS, make_world

BASE = CameraParams(width=64, height=48)
QUIET = BASE.replace(shot_noise=0.0, read_noise=0.0, airlight=0.0, dust=0.0)
NONE = Randomisation.none()
DEFAULT = Randomisation()
# float32 resampling weights and sums against float64 references
IMAGE_TOL = 1e-5
# float32 shading chain (a dozen products, exp, log, one sqrt) against float64
SHADE_RTOL = 1e-3

render_jit = jax.jit(render_randomised)  # one compile per Randomisation (a static pytree)
linear_jit = jax.jit(jax.vmap(render_scene_linear, in_axes=(None, None, 0)))
draws_jit = jax.jit(jax.vmap(draw, in_axes=(None, 0, None)))  # ranges: static, no leaves


@pytest.fixture(scope="module")
def tunnel():
    world = make_world(PRESETS["straight"])
    return world, scene_of(world), truth.centreline_of(world)


@pytest.fixture(scope="module")
def drawn():
    """DEFAULT drawn for 4000 keys, vmapped under jit."""
    return draws_jit(DEFAULT, jax.random.split(jax.random.key(0), 4000), BASE)


def _qpos(pos, yaw=0.0):
    return jnp.array([*pos, math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)], jnp.float32)


def _rot(qpos):
    """World-from-body rotation of a (w, x, y, z) quaternion, by SciPy (scalar last)."""
    q = np.asarray(qpos[3:7], np.float64)
    return Rotation.from_quat([q[1], q[2], q[3], q[0]])


def _pinhole(width, height, fov):
    """Unit body-frame pixel rays (H, W, 3), float64: x forward, y left, z up, image x right."""
    f = (width / 2) / math.tan(fov / 2)
    u, v = np.meshgrid(np.arange(width) + 0.5 - width / 2, np.arange(height) + 0.5 - height / 2)
    rays = np.stack([np.full_like(u, f), -u, -v], -1)
    return rays / np.linalg.norm(rays, axis=-1, keepdims=True)


def _drawn(d, name):
    """A drawn field's values, by `Randomisation` name."""
    if name == "fov_scale":
        return d.fov / BASE.fov
    return getattr(d.camera if hasattr(d.camera, name) else d, name)


def test_every_range_is_honoured_and_spanned(drawn):
    for field in dataclasses.fields(Randomisation):
        lo, hi = getattr(DEFAULT, field.name)
        value = np.asarray(_drawn(drawn, field.name), np.float64)
        assert value.shape[0] == 4000, field.name
        # float32 rounding of lo + (hi - lo) u
        tol = 1e-6 * max(abs(lo), abs(hi), 1.0)
        assert value.min() >= lo - tol and value.max() <= hi + tol, field.name
        # 4000 uniform draws leave a gap > 1% at an end with probability 0.99^4000 ~ 4e-18
        assert value.min() - lo <= 0.01 * (hi - lo) + tol, field.name
        assert hi - value.max() <= 0.01 * (hi - lo) + tol, field.name
        if value.ndim == 2:  # per channel / per axis: drawn apart, not one value repeated
            assert np.abs(np.corrcoef(value.T) - np.eye(3)).max() < 0.1, field.name
    tint = np.asarray(drawn.camera.tint, np.float32)  # not randomised: the base's
    np.testing.assert_array_equal(tint, np.broadcast_to(np.float32(BASE.tint)[:, None], tint.shape))
    # a pinned range draws its value exactly; the other fields are the base's
    pinned = draw(dataclasses.replace(NONE, led_power=(7.0, 7.0)), jax.random.key(1), BASE)
    assert float(pinned.camera.led_power) == 7.0
    assert pinned.camera.replace(led_power=BASE.led_power) == BASE


def test_none_reproduces_render_scene_bit_for_bit(tunnel):
    _, scene, line = tunnel
    qpos = truth.random_pose_in(line, jax.random.key(1))
    key = jax.random.key(2)
    image, depth, qpos_used, fov_used = render_jit(scene, BASE, NONE, qpos, key)
    # render_randomised's key is split into (draw, sensor); the sensor half is the noise
    want_image, want_depth = jax.jit(render_scene)(scene, BASE, qpos,
                                                   jax.random.split(key)[1])
    np.testing.assert_array_equal(np.asarray(image), np.asarray(want_image))
    np.testing.assert_array_equal(np.asarray(depth), np.asarray(want_depth))
    np.testing.assert_array_equal(np.asarray(qpos_used), np.asarray(qpos))
    assert float(fov_used) == np.float32(BASE.fov)
    d = draw(NONE, key, BASE)
    assert d.camera == BASE and d.fov is d.pitch is d.roll is d.blur is None


def _back_wall_view():
    """A pose facing the straight tunnel's back wall (the plane x = 0) from 1.5 m."""
    return _qpos([1.5 + CAMERA_OFFSET[0], 0.0, 1.5], yaw=math.pi)


def _plane_hits(qpos, fov):
    """Camera origin, world pixel rays and ranges to the plane x = 0, float64."""
    rot = _rot(qpos)
    origin = np.asarray(qpos[:3], np.float64) + rot.apply(CAMERA_OFFSET)
    dirs = rot.apply(_pinhole(BASE.width, BASE.height, fov).reshape(-1, 3))
    return origin, dirs, (-origin[0] / dirs[:, 0]).reshape(BASE.height, BASE.width)


def test_falloff_exponent_shapes_the_cone_like_numpy(tunnel):
    world, scene, _ = tunnel
    qpos = _back_wall_view()
    # the independent model: the camera docstring's shading on the plane x = 0 (normal +x)
    origin, dirs, ranges = _plane_hits(qpos, BASE.fov)
    points = origin + ranges.reshape(-1, 1) * dirs
    rot = _rot(qpos)
    leds = np.asarray(qpos[:3], np.float64) + rot.apply(LED_OFFSETS)
    axis = rot.apply([1.0, 0.0, 0.0])
    back = mujoco.mj_name2id(world.model, mujoco.mjtObj.mjOBJ_GEOM, "back_wall")
    albedo = (world.model.geom_rgba[back, :3]
              * world.model.mat_rgba[world.model.geom_matid[back], :3])

    def reference(params):
        e = np.zeros(len(points))
        for led in leds:
            w = led - points
            r = np.linalg.norm(w, axis=-1)
            c = np.clip((-(w / r[:, None]) @ axis - math.cos(params.led_cone))
                        / (1 - math.cos(params.led_cone)), 0, 1)
            e += (params.led_power * (c * c * (3 - 2 * c)) ** params.led_falloff
                  * np.maximum(w[:, 0] / r, 0) / r**2)
        return (params.exposure * albedo / np.pi * e[:, None] * np.asarray(params.tint)
                ).reshape(BASE.height, BASE.width, 3)

    # a narrow cone so that the beam edge crosses the wall
    images = {}
    for falloff in (1.0, 0.6, 2.5):
        cam = QUIET.replace(texture=0.0, led_cone=0.5, led_falloff=falloff)
        linear, depth = linear_jit(scene, cam, qpos[None])
        np.testing.assert_allclose(np.asarray(depth[0]), ranges, rtol=1e-5)  # all back wall
        images[falloff] = np.asarray(linear[0])
        np.testing.assert_allclose(images[falloff], reference(cam), rtol=SHADE_RTOL,
                                   atol=1e-7)
    one, sharp = images[1.0], images[2.5]
    assert 0.2 < (one == 0).mean() < 0.8  # the edge of the beam is in view
    lit = one > 0
    assert np.all(sharp <= one) and (sharp[lit] < 0.9 * one[lit]).mean() > 0.5


def _todays_irradiance(params, leds, axis, points, normals):
    """`sim.camera._irradiance` as it was before the falloff exponent, copied verbatim."""
    w = leds[None, :, :] - points[:, None, :]  # (N, K, 3) point -> LED
    r2 = jnp.maximum(jnp.sum(w * w, -1), 1e-6)
    to_led = w / jnp.sqrt(r2)[..., None]
    cos_inc = jnp.maximum(jnp.sum(normals[:, None, :] * to_led, -1), 0.0)
    cos_edge = jnp.cos(params.led_cone)
    x = jnp.clip((-to_led @ axis - cos_edge) / jnp.maximum(1.0 - cos_edge, 1e-6), 0.0, 1.0)
    cone = x * x * (3.0 - 2.0 * x)  # the old _smoothstep
    return jnp.sum(params.led_power * cone * cos_inc / r2, axis=-1)


def test_falloff_exponent_one_is_todays_cone():
    # points ahead of the LEDs, in and out of the beam, facing them
    points = jax.random.uniform(jax.random.key(3), (2000, 3), minval=-3.0, maxval=3.0)
    points = points.at[:, 0].set(jnp.abs(points[:, 0]) + 0.2)
    normals = -points / jnp.linalg.norm(points, axis=-1, keepdims=True)
    leds, axis = jnp.array([[0.1, 0.15, -0.02], [0.1, -0.15, -0.02]]), jnp.array([1.0, 0, 0])
    params = QUIET.replace(led_cone=0.9)  # led_falloff 1, traced below
    new = jax.jit(_irradiance)(params, leds, axis, points, normals)
    old = jax.jit(_todays_irradiance)(params, leds, axis, points, normals)
    assert 0.2 < float((new > 0).mean()) < 0.8  # inside and outside the cone
    # to float32 rounding of the brightest point: the sums are written per component now
    np.testing.assert_allclose(np.asarray(new), np.asarray(old), rtol=0,
                               atol=4e-7 * float(old.max()))


def test_falloff_gradient_is_finite_outside_the_cone():
    # points behind the LED, on the beam's edge and on its axis: d/dfalloff, d/dcone finite
    leds = jnp.zeros((1, 3))
    points = jnp.array([[-1.0, 0.0, 0.0], [1.0, 1.0, 0.0], [1.0, 0.0, 0.0], [1.0, 1e-4, 0.0]])
    normals = jnp.array([[1.0, 0.0, 0.0], [-1.0, 0.0, 0.0], [-1.0, 0.0, 0.0], [-1.0, 0, 0]])
    for falloff in (0.5, 1.0, 3.0):
        params = QUIET.replace(led_cone=math.pi / 4, led_falloff=falloff)
        grad = jax.jit(jax.grad(lambda p: _irradiance(p, leds, jnp.array([1.0, 0, 0]),
                                                      points, normals).sum()))(params)
        leaves = np.asarray(jax.tree.leaves(grad), dtype=object)
        assert all(np.all(np.isfinite(np.asarray(g))) for g in leaves)


def test_tilt_matches_scipy_rotations():
    rng = np.random.default_rng(0)
    quats = Rotation.random(8, random_state=1).as_quat()  # scalar last
    tilt_jit = jax.jit(tilt)
    for xyzw in quats:
        qpos = jnp.asarray([*rng.uniform(-5, 5, 3), xyzw[3], *xyzw[:3]], jnp.float32)
        pitch, roll = rng.uniform(-0.2, 0.2, 2)
        got = np.asarray(tilt_jit(qpos, jnp.float32(pitch), jnp.float32(roll)))
        # intrinsic: pitch about body y, then roll about the new body x
        want = _rot(qpos) * Rotation.from_euler("y", pitch) * Rotation.from_euler("x", roll)
        np.testing.assert_allclose(_rot(got).as_matrix(), want.as_matrix(), atol=1e-6)
        np.testing.assert_allclose(np.linalg.norm(got[3:7]), 1.0, atol=1e-6)
        np.testing.assert_array_equal(got[:3], np.asarray(qpos[:3]))
    # REP-103: a positive pitch puts the nose down, a positive roll the left side up
    level = _qpos([0.0, 0.0, 1.0])
    nose = _rot(tilt(level, jnp.float32(0.1))).apply([1.0, 0.0, 0.0])
    left = _rot(tilt(level, None, jnp.float32(0.1))).apply([0.0, 1.0, 0.0])
    assert nose[2] < -0.09 and left[2] > 0.09


def test_drawn_fov_and_tilt_give_the_pinhole_rays_and_the_truth(tunnel, drawn):
    _, scene, line = tunnel
    key = jax.random.key(5)
    # pixel rays: the NumPy pinhole model at a drawn fov, not the base's
    for fov in np.asarray(drawn.fov[:3]):
        assert abs(fov - BASE.fov) > 1e-3
        np.testing.assert_allclose(np.asarray(pixel_rays(BASE, jnp.float32(fov))),
                                   _pinhole(BASE.width, BASE.height, fov), atol=1e-6)
    # a randomised frame of the back wall: its depth is the plane's along those rays, with
    # the tilted pose and drawn fov it returns, and both are the draw's
    qpos = _back_wall_view()
    _, depth, qpos_used, fov_used = render_jit(scene, BASE, DEFAULT, qpos, key)
    drawn = draw(DEFAULT, jax.random.split(key)[0], BASE)
    assert float(fov_used) == pytest.approx(float(drawn.fov), rel=1e-6)
    np.testing.assert_allclose(np.asarray(qpos_used),
                               np.asarray(tilt(qpos, drawn.pitch, drawn.roll)), atol=1e-6)
    _, _, ranges = _plane_hits(qpos_used, float(fov_used))
    np.testing.assert_allclose(np.asarray(depth), ranges, rtol=1e-4)
    _, _, untilted = _plane_hits(qpos, BASE.fov)
    assert np.abs(ranges - untilted).max() > 0.01  # the check could fail

    # truth: the farthest examined centreline sample, projected by hand with that fov.
    # From s = 2.0 m the samples examined are every 2 (STEP / spacing rounded) up to the
    # last before the open end (index 200): index 198, mid-height, on y = 0.
    qpos = _qpos([2.0, 0.8, 1.0], yaw=0.3)
    _, _, qpos_used, fov_used = render_jit(scene, BASE, DEFAULT, qpos, key)
    label = jax.jit(lambda q, fov: truth.farthest_visible_x_in(line, scene, BASE, q, fov=fov))
    x, valid = label(qpos_used, fov_used)
    rot = _rot(qpos_used)
    origin = np.asarray(qpos_used[:3], np.float64) + rot.apply(CAMERA_OFFSET)
    body = rot.inv().apply(np.array([19.8, 0.0, 1.5]) - origin)

    def by_hand(fov):
        return BASE.width / 2 - (BASE.width / 2) / math.tan(fov / 2) * body[1] / body[0]

    assert bool(valid)
    assert float(x) == pytest.approx(by_hand(float(fov_used)), abs=1e-3)
    # and at another traced fov, 10% narrower than the base: the fov is what moves x
    narrow = jnp.float32(0.9 * BASE.fov)
    x_narrow, _ = label(qpos_used, narrow)
    assert float(x_narrow) == pytest.approx(by_hand(float(narrow)), abs=1e-3)
    assert abs(float(x_narrow) - float(x)) > 0.3 or abs(float(fov_used) / narrow - 1) < 0.02


def test_motion_blur_conserves_flat_images_and_smears_edges_by_the_length(drawn):
    lengths = np.asarray(drawn.blur[:6])
    blur = jax.jit(motion_blur)
    flat = jnp.full((24, 32, 3), 0.37, jnp.float32)
    edge = np.zeros((2, 32, 1), np.float32)
    edge[:, 16:] = 1.0  # a step at x = 16 px
    centres = np.arange(32) + 0.5
    for length in np.float32([*lengths, 0.0, 0.7, 3.0]):
        out = np.asarray(blur(flat, length))
        np.testing.assert_allclose(out, 0.37, rtol=IMAGE_TOL)  # flat stays flat: the mean
        # a box of `length` px over a step is a ramp of that length sampled at the centres
        span = max(length, 1.0)
        ramp = np.clip((centres - 16) / span + 0.5, 0, 1)
        np.testing.assert_allclose(np.asarray(blur(edge, length))[0, :, 0], ramp,
                                   atol=IMAGE_TOL)
    image = np.random.default_rng(0).random((6, 32, 3)).astype(np.float32)
    np.testing.assert_array_equal(np.asarray(blur(image, np.float32(0.9))), image)  # none
    # an odd whole length is SciPy's running mean with the border continued (mode nearest)
    np.testing.assert_allclose(np.asarray(blur(image, np.float32(5.0))),
                               uniform_filter1d(image, 5, axis=1, mode="nearest"),
                               atol=IMAGE_TOL)
    grad = jax.jit(jax.grad(lambda n: motion_blur(jnp.asarray(image), n).sum()))
    assert all(np.isfinite(float(grad(jnp.float32(n)))) for n in (0.0, 1.0, 2.5))


def test_reduced_resolution_is_area_down_and_linear_up():
    image = np.random.default_rng(1).random((24, 32, 3)).astype(np.float32)
    down_up = jax.jit(reduce_resolution)
    np.testing.assert_array_equal(np.asarray(down_up(image, np.float32(1.0))), image)
    # factor 2: 2x2 block means, then OpenCV's bilinear upsampling (half-pixel centres,
    # border replicated)
    blocks = image.reshape(12, 2, 16, 2, 3).mean((1, 3))
    want = cv2.resize(blocks, (32, 24), interpolation=cv2.INTER_LINEAR)
    np.testing.assert_allclose(np.asarray(down_up(image, np.float32(2.0))), want,
                               atol=IMAGE_TOL)
    # any factor: a flat image stays flat, one-pixel detail is averaged away
    checker = np.broadcast_to((np.indices((24, 32)).sum(0) % 2)[..., None], (24, 32, 3))
    checker = checker.astype(np.float32)
    for factor in np.float32([1.3, 1.7, 2.0]):
        out = np.asarray(down_up(np.full_like(image, 0.6), factor))
        np.testing.assert_allclose(out, 0.6, rtol=IMAGE_TOL)
        assert np.asarray(down_up(checker, factor)).std() < 0.5 * checker.std()
    grad = jax.jit(jax.grad(lambda s: reduce_resolution(jnp.asarray(image), s).sum()))
    assert all(np.isfinite(float(grad(jnp.float32(s)))) for s in (1.0, 1.5, 2.0))


def test_strata_and_wet_patches_stick_to_the_world(tunnel):
    _, scene, _ = tunnel
    plain = QUIET.replace(texture=0.15)
    patterned = plain.replace(strata=0.3, strata_period=0.4, strata_phase=1.0, wet=0.5,
                              wet_size=1.5, wet_offset=(3.0, 7.0, 1.0), albedo_scale=0.8)

    def ratios(qposes):
        # with no airlight the image is linear in the albedo: on / off = the pattern
        on, depth = linear_jit(scene, patterned, qposes)
        off, _ = linear_jit(scene, plain, qposes)
        return np.asarray(on[..., 0]) / np.maximum(np.asarray(off[..., 0]), 1e-30), depth

    qpos_a = _qpos([6.0, 0.3, 1.2], yaw=0.2)
    ratio_a, depth_a = ratios(qpos_a[None])
    ratio_a, depth_a = ratio_a[0], np.asarray(depth_a[0])
    lit_a = np.asarray(linear_jit(scene, plain, qpos_a[None])[0][0, ..., 0]) > 1e-6
    assert ratio_a[lit_a & (depth_a < 6)].std() > 0.05  # a pattern worth tracking
    # five wall points seen by A at pixel p; each seen again by a pose B, yawed by ~8 px,
    # whose pixel q (p moved 8 px across) looks at the point from 60% of A's range
    rays = _pinhole(64, 48, BASE.fov)
    pixels = [(5, 12), (40, 10), (30, 50), (10, 45), (44, 36)]
    shift = [8, 8, -8, -8, 8]
    rays_a = _rot(qpos_a).apply(rays[tuple(np.array(pixels).T)])
    origin_a = np.asarray(qpos_a[:3], np.float64) + _rot(qpos_a).apply(CAMERA_OFFSET)
    points = origin_a + np.array([depth_a[p] for p in pixels])[:, None] * rays_a
    seen_at = [(i, j + s) for (i, j), s in zip(pixels, shift, strict=True)]
    qposes_b = []
    for point, p, q, s in zip(points, pixels, seen_at, shift, strict=True):
        rot = Rotation.from_euler("z", 0.2 + s * 2 * math.tan(BASE.fov / 2) / 64)
        camera = point - 0.6 * depth_a[p] * rot.apply(rays[q])
        pos = camera - rot.apply(CAMERA_OFFSET)
        assert abs(pos[1]) < 1.6 and 0.1 < pos[2] < 2.9  # inside the tunnel
        qposes_b.append(jnp.asarray([*pos, *np.roll(rot.as_quat(), 1)], jnp.float32))
    ratio_b, depth_b = ratios(jnp.stack(qposes_b))
    for k, (p, q) in enumerate(zip(pixels, seen_at, strict=True)):
        assert lit_a[p]
        assert float(depth_b[k][q]) == pytest.approx(0.6 * depth_a[p], rel=1e-3)
        assert ratio_b[k][q] == pytest.approx(ratio_a[p], rel=1e-3)
    # a pattern fixed to the image would have given B at q A's value at q
    assert max(abs(ratio_a[p] - ratio_a[q]) for p, q in zip(pixels, seen_at, strict=True)) > 0.05

    # strata alone: horizontal bands, 1 + a sin(2 pi z / period + phase) at the hit's z
    banded = plain.replace(strata=0.3, strata_period=0.4, strata_phase=1.0)
    on, _ = linear_jit(scene, banded, qpos_a[None])
    off, _ = linear_jit(scene, plain, qpos_a[None])
    hit = np.isfinite(depth_a) & (np.asarray(off[0, ..., 0]) > 1e-6)
    z = (origin_a + np.where(hit, depth_a, 0.0).reshape(-1, 1) * _rot(qpos_a).apply(
        _pinhole(64, 48, BASE.fov).reshape(-1, 3)))[:, 2].reshape(48, 64)
    np.testing.assert_allclose(np.asarray(on[0, ..., 0])[hit] / np.asarray(off[0, ..., 0])[hit],
                               (1 + 0.3 * np.sin(2 * np.pi * z / 0.4 + 1.0))[hit], rtol=1e-3)


def test_frames_differ_between_keys_and_repeat_for_a_key(tunnel):
    _, scene, line = tunnel
    k_poses, k_frames = jax.random.split(jax.random.key(11))
    keys = jax.random.split(k_frames, 3)
    qposes = jnp.stack([truth.random_pose_in(line, k) for k in jax.random.split(k_poses, 3)])
    a = render_jit(scene, BASE, DEFAULT, qposes[0], keys[0])
    b = render_jit(scene, BASE, DEFAULT, qposes[0], keys[0])
    c = render_jit(scene, BASE, DEFAULT, qposes[0], keys[1])
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    assert np.abs(np.asarray(a[0], int) - np.asarray(c[0], int)).mean() > 5
    assert np.any(np.asarray(a[2]) != np.asarray(c[2])) and float(a[3]) != float(c[3])
    compiled = render_jit._cache_size()
    render_jit(scene, BASE, DEFAULT, qposes[1], keys[2])  # new pose and key: no recompile
    assert render_jit._cache_size() == compiled
    batch = jax.jit(jax.vmap(render_randomised, in_axes=(None, None, None, 0, 0)))(
        scene, BASE, DEFAULT, qposes, keys)
    assert batch[0].shape == (3, 48, 64, 3) and batch[0].dtype == jnp.uint8
    for i in range(3):
        single = render_jit(scene, BASE, DEFAULT, qposes[i], keys[i])
        # vmapped and single programs round apart by an ulp: +-1 DN at a rounding boundary
        diff = np.abs(np.asarray(batch[0][i], int) - np.asarray(single[0], int))
        assert diff.max() <= 1 and (diff == 0).mean() > 0.99
        np.testing.assert_allclose(np.asarray(batch[1][i]), np.asarray(single[1]), rtol=1e-5)


@pytest.mark.parametrize("change,words", [
    (dict(dust=(0.2, 0.1)), "Randomisation.dust: lo 0.2 > hi 0.1"),
    (dict(dust=(-0.1, 0.1)), "Randomisation.dust: range (-0.1, 0.1) must be >= 0 1/m"),
    (dict(resolution=(0.5, 2.0)), "Randomisation.resolution: range (0.5, 2.0) must be >= 1"),
    (dict(strata=(0.0, 1.0)), "Randomisation.strata: range (0.0, 1.0) must be in [0, 1)"),
    (dict(led_cone=(0.0, 1.0)), "Randomisation.led_cone: range (0.0, 1.0) must be in (0,"),
    (dict(blur=3.0), "Randomisation.blur: expected None or (lo, hi) finite numbers, got 3.0"),
    (dict(gamma=(1.0, float("nan"))), "Randomisation.gamma: expected None or (lo, hi)"),
    (dict(pitch=(True, 1.0)), "Randomisation.pitch: expected None or (lo, hi)"),
])
def test_bad_ranges_are_refused_in_one_line(change, words):
    with pytest.raises(ValueError) as err:
        Randomisation(**change)
    assert str(err.value).startswith(words) and "\n" not in str(err.value)


def test_a_fov_range_reaching_pi_is_refused():
    with pytest.raises(ValueError, match=r"^Randomisation.fov_scale: 2.5 x fov"):
        draw(Randomisation(fov_scale=(1.0, 2.5)), jax.random.key(0), BASE)
