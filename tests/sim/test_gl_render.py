"""The second renderer (MuJoCo's OpenGL) against the project's ray caster, and the
held-out frame sets and their score."""

import math

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from jaxheading.sim import gl_render
from jaxheading.sim.camera import CameraParams, render_scene_linear
from jaxheading.sim.families import FAMILIES, Draw, draw
from jaxheading.sim.heldout import frame_set, score
from jaxheading.sim.lidar import sensor_pose
from jaxheading.sim.rays import scene_of, trace_scene
from jaxheading.sim.tunnel import PRESETS
from jaxheading.sim.world import CAMERA_OFFSET, make_world

OK, WHY = gl_render.available()
needs_gl = pytest.mark.skipif(not OK, reason=f"no OpenGL for MuJoCo's renderer: {WHY}")

CAM = CameraParams(width=64, height=48)
# MuJoCo linearises the float depth buffer (24-bit, near 0.02 m, far 200 m): at <= 20 m the
# rasterised depth is within ~1e-5 relative of the exact ray cast; 1 mm allows edge pixels
DEPTH_TOL = 1e-3


def _yaw_q(pos, yaw, pitch=0.0):
    r = jnp.array([math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)])
    p = jnp.array([math.cos(pitch / 2), 0.0, math.sin(pitch / 2), 0.0])
    w1, v1, w2, v2 = r[0], r[1:], p[0], p[1:]
    quat = jnp.concatenate([jnp.array([w1 * w2 - v1 @ v2]), w1 * v2 + w2 * v1 + jnp.cross(v1, v2)])
    return np.concatenate([np.asarray(pos, np.float32), np.asarray(quat, np.float32)])


POSES = {  # (preset, qpos): down the tunnel, into a bend, at the back wall, pitched up
    "straight ahead": ("straight", _yaw_q([2.0, 0.0, 1.0], 0.0)),
    "bend": ("mjolkudd", _yaw_q([6.0, 1.0, 1.0], 0.4)),
    "back wall": ("straight", _yaw_q([1.6, 0.3, 1.0], math.pi)),
    "pitched": ("mjolkudd", _yaw_q([10.0, 0.5, 1.2], -0.2, pitch=-0.3)),
}


def _sim_view(world, qpos):
    """(range (H, W), C-model geom id (H, W), -1: none) of the project's caster."""
    scene = scene_of(world)
    origin, rot = sensor_pose(jnp.asarray(qpos), CAMERA_OFFSET)
    from jaxheading.sim.camera import pixel_rays

    dirs = pixel_rays(CAM).reshape(-1, 3) @ rot.T
    t, col, hit = jax.jit(trace_scene)(scene, origin, dirs)
    geom = np.where(np.asarray(hit), world.wall_geoms[np.asarray(col)], -1)
    shape = (CAM.height, CAM.width)
    return np.where(np.asarray(hit), np.asarray(t), np.inf).reshape(shape), geom.reshape(shape)


@needs_gl
@pytest.mark.parametrize("pose", list(POSES))
def test_gl_sees_the_walls_where_the_ray_caster_does(pose):
    preset, qpos = POSES[pose]
    world = make_world(PRESETS[preset])
    depth_sim, geom_sim = _sim_view(world, qpos)
    with gl_render.GLRenderer(PRESETS[preset], CAM) as gl:
        depth_gl, geom_gl = gl.depth(qpos), gl.geoms(qpos)
    both = np.isfinite(depth_sim) & np.isfinite(depth_gl)
    assert (np.isfinite(depth_sim) == np.isfinite(depth_gl)).mean() >= 0.99  # the open end
    close = np.abs(depth_gl[both] - depth_sim[both]) <= DEPTH_TOL * np.maximum(depth_sim[both], 1)
    assert close.mean() >= 0.97
    # what each pixel sees, by kind (neighbouring segments' boxes overlap, and where two
    # coplanar faces meet either may win), and the floor's intersection over union
    kinds = np.array([(mujoco.mj_id2name(world.model, mujoco.mjtObj.mjOBJ_GEOM, int(g)) or "")
                      .rstrip("0123456789") for g in range(world.model.ngeom)] + ["none"])
    kind_sim, kind_gl = kinds[geom_sim], kinds[geom_gl]
    assert (kind_sim == kind_gl).mean() >= 0.98
    floor_sim, floor_gl = kind_sim == "floor", kind_gl == "floor"
    if floor_sim.any():
        assert (floor_sim & floor_gl).sum() / (floor_sim | floor_gl).sum() >= 0.95


@needs_gl
def test_gl_brightness_matches_the_shading_model_on_a_near_wall():
    """Facing the back wall 1.5 m away, no dust: eq. 1's radiance (the ray caster's, its
    texture aside) and OpenGL's spot lighting agree on the scale to within 25%; the GL
    frame is darker towards its edges, as the LED cone is."""
    spec, cam = PRESETS["straight"], CAM.replace(dust=0.0, texture=0.0)
    qpos = _yaw_q([1.62, 0.0, 1.0], math.pi)
    lin_sim, _ = jax.jit(render_scene_linear)(scene_of(make_world(spec)), cam, jnp.asarray(qpos))
    with gl_render.GLRenderer(spec, cam) as gl:
        lin_gl = gl.linear(qpos).astype(np.float64) / 255
    centre = (slice(20, 28), slice(28, 36))
    ratio = lin_gl[centre].mean() / float(np.asarray(lin_sim)[centre].mean())
    assert 0.75 <= ratio <= 1.25
    assert lin_gl[:, :4].mean() < lin_gl[centre].mean()


@needs_gl
def test_gl_frames_are_the_sensor_of_the_same_camera():
    spec = PRESETS["mjolkudd"]
    qpos = POSES["bend"][1]
    with gl_render.GLRenderer(spec, CAM) as gl:
        a = gl.render(qpos, jax.random.key(1))
        b = gl.render(qpos, jax.random.key(1))
        c = gl.render(qpos, jax.random.key(2))
    assert a.shape == (CAM.height, CAM.width, 3) and a.dtype == np.uint8
    np.testing.assert_array_equal(a, b)  # the noise is the key's
    assert np.any(a != c)


def test_score_against_a_hand_count():
    width = 100.0
    truth = np.array([10.0, 60.0, 90.0, 50.0, 30.0])
    ok = np.array([True, True, True, False, True])
    sx = np.array([20.0, 40.0, 80.0, 0.0, np.nan])
    s = score(sx, truth, ok, width)
    assert s["frames"] == 4
    # errors 0.1, 0.2, 0.1 and 0.5 for the NaN
    assert s["error"] == pytest.approx((0.1 + 0.2 + 0.1 + 0.5) / 4)
    assert s["side"] == pytest.approx(2 / 4)  # 10 vs 20 left-left, 90 vs 80; 60 vs 40 wrong
    assert s["thirds"] == pytest.approx(3 / 4)  # 0.1/0.2 left, 0.6/0.4 centre, 0.9/0.8 right
    assert s["corr"] == pytest.approx(np.corrcoef([20, 40, 80], [10, 60, 90])[0, 1])


@needs_gl
def test_frame_sets_share_poses_and_truth_across_renderers():
    draws = [Draw(PRESETS["mjolkudd"], {}), draw(FAMILIES["mixed"], 1_000_050)]
    sim = frame_set(draws, CAM, 6, seed=3, renderer="sim")
    gl = frame_set(draws, CAM, 6, seed=3, renderer="gl")
    for k in ("qpos", "truth", "truth_ok", "tunnel"):
        np.testing.assert_array_equal(sim[k], gl[k])
    assert sorted(np.bincount(sim["tunnel"])) == [3, 3]  # round robin
    assert sim["image"].shape == gl["image"].shape == (6, CAM.height, CAM.width, 3)
    # the two renderers see similar scenes: mean brightness within a factor of two
    ratio = gl["image"].mean() / sim["image"].mean()
    assert 0.5 <= ratio <= 2.0
    raw = frame_set(draws, CAM, 6, seed=3, renderer="gl-raw")
    np.testing.assert_array_equal(raw["truth"], gl["truth"])
    with gl_render.GLRenderer(draws[0].spec, CAM) as renderer:  # tunnel 0: frames 0, 2, 4
        np.testing.assert_array_equal(raw["image"][0], renderer.linear(raw["qpos"][0]))
    assert raw["image"].mean() < gl["image"].mean()  # no gamma: darker


def test_frame_set_refuses_an_unknown_renderer():
    with pytest.raises(ValueError, match="renderer must be one of"):
        frame_set([Draw(PRESETS["straight"], {})], CAM, 2, 0, renderer="vulkan")
