"""Mirrored tunnels: families bend either way first, a mirrored tunnel is the mirror image
(MuJoCo C's mj_ray and the project's camera agree), and the CNN's mirror augmentation
flips a frame's target exactly as the geometry does."""

import math

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from jaxheading.sim import families as fam
from jaxheading.sim.camera import CameraParams, render_scene
from jaxheading.sim.rays import scene_of
from jaxheading.sim.truth import centreline_of, farthest_visible_x_in, pursuit_x_in
from jaxheading.sim.tunnel import TunnelSpec, mirrored, random_tunnel
from jaxheading.sim.world import make_world
from jaxheading.train.cnn_train import mirror_half

# no clutter and one albedo: the generator's seeded clutter sides and per-wall albedos
# are not mirrored with the centreline, everything else is
BENDY = TunnelSpec(length=14.0, width=3.0, height=2.8, s_amplitude=1.2, s_wavelength=14.0,
                   clutter=0, albedo_variation=0.0, segment_length=1.0, seed=3)


def _pose(x, y, yaw):
    return np.array([x, y, 1.0, math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)], np.float32)


def _flip_pose(q):
    return _pose(q[0], -q[1], -2 * math.atan2(q[6], q[3]))


def test_families_draw_both_bend_directions_and_keep_the_other_values():
    mixed = fam.FAMILIES["mixed"]
    draws = [fam.draw(mixed, s).spec for s in fam.seeds(mixed, "heldout", 400)]
    left = np.mean([d.s_amplitude < 0 for d in draws])
    assert 0.42 < left < 0.58  # 400 coins: 3 sigma is +-0.075
    never = fam.Family("m0", mixed.ranges, mirror=0.0)
    always = fam.Family("m0", mixed.ranges, mirror=1.0)
    for seed in range(20):  # the coin is drawn last: the other values do not move
        a, b = fam.draw(never, seed), fam.draw(always, seed)
        assert a.spec.s_amplitude >= 0 and b.spec == mirrored(a.spec) and a.sensors == b.sensors
    assert {random_tunnel(s).s_amplitude < 0 for s in range(16)} == {True, False}


def test_family_mirror_is_checked_saved_and_fixed_families_keep_their_side():
    for bad in (-0.1, 1.5, math.nan, "half", True):
        with pytest.raises(ValueError, match="mirror must be a probability"):
            fam.Family("bad", {}, mirror=bad)
    with pytest.raises(ValueError, match="s_amplitude range .* must lie >= 0"):
        fam.Family("bad", {"s_amplitude": (-1.0, 1.0)})
    family = fam.Family("quarter", {"width": (3.0, 4.0)}, mirror=0.25)
    assert fam.Family(**fam.family_to_dict(family)) == family
    left = mirrored(BENDY)
    assert {fam.draw(fam.fixed_family(left), s).spec.s_amplitude for s in range(8)} == \
        {left.s_amplitude}
    assert fam.curvature_of(left) == fam.curvature_of(BENDY) > 0


def test_a_mirrored_tunnel_is_the_mirror_image_for_mujoco_rays():
    """MuJoCo C's mj_ray from mirrored poses along mirrored directions: the same ranges."""
    worlds = [make_world(spec) for spec in (BENDY, mirrored(BENDY))]
    rng = np.random.default_rng(0)
    for _ in range(6):
        origin = np.array([rng.uniform(2, 12), rng.uniform(-0.5, 0.5), rng.uniform(0.5, 2)])
        for angle in np.linspace(0, 2 * np.pi, 72, endpoint=False):
            d = np.array([math.cos(angle), math.sin(angle), rng.uniform(-0.2, 0.2)])
            hits = []
            for world, flip in zip(worlds, (1.0, -1.0), strict=True):
                data = mujoco.MjData(world.model)
                mujoco.mj_forward(world.model, data)
                geom = np.zeros(1, np.int32)
                flipped = np.array([1.0, flip, 1.0])
                hits.append(mujoco.mj_ray(world.model, data, origin * flipped, d * flipped,
                                          None, 1, -1, geom))
            assert hits[0] == pytest.approx(hits[1], abs=1e-6)


def test_a_mirrored_pose_sees_the_flipped_frame_and_the_flipped_targets():
    """The project's camera at the mirrored pose in the mirrored tunnel renders the frame
    flipped left-right, and the truth and pursuit targets move to W - x: what
    `mirror_half` assumes when it flips a frame and sets its target to 1 - y."""
    # no sensor noise and no albedo texture (a world-fixed pattern, not mirror symmetric)
    camera = CameraParams(width=64, height=48, read_noise=0.0, shot_noise=0.0, texture=0.0)
    worlds = [make_world(spec) for spec in (BENDY, mirrored(BENDY))]
    scenes, lines = [scene_of(w) for w in worlds], [centreline_of(w) for w in worlds]
    key = jax.random.PRNGKey(0)
    for q in (_pose(5.0, 0.3, 0.2), _pose(8.0, -0.4, -0.35)):
        (a, _), (b, _) = (render_scene(scenes[i], camera, p, key)
                          for i, p in enumerate((q, _flip_pose(q))))
        a, b = np.asarray(a, np.int16), np.asarray(b, np.int16)
        assert a.std() > 5  # a frame with something in it
        assert np.abs(a[:, ::-1] - b).max() <= 1  # uint8 rounding at most
        for target in (farthest_visible_x_in, pursuit_x_in):
            args = [(lines[i], scenes[i]) if target is farthest_visible_x_in else (lines[i],)
                    for i in range(2)]
            (xa, oka), (xb, okb) = (target(*args[i], camera, p)
                                    for i, p in enumerate((q, _flip_pose(q))))
            assert bool(oka) and bool(okb)
            assert float(xb) == pytest.approx(camera.width - float(xa), abs=0.05)


def test_mirror_half_flips_about_half_the_frames_with_their_targets():
    x = jax.random.uniform(jax.random.PRNGKey(1), (256, 8, 6, 1))
    y = jax.random.uniform(jax.random.PRNGKey(2), (256,))
    fx, fy, key = mirror_half(x, y, jax.random.PRNGKey(3))
    flipped = np.asarray(jnp.all(fx == x[:, :, ::-1], axis=(1, 2, 3)))
    kept = np.asarray(jnp.all(fx == x, axis=(1, 2, 3)))
    assert np.all(flipped ^ kept) and 0.4 < flipped.mean() < 0.6
    np.testing.assert_array_equal(np.asarray(fy), np.where(flipped, 1 - np.asarray(y), y))
    assert not np.array_equal(np.asarray(key), np.asarray(jax.random.PRNGKey(3)))


@pytest.mark.parametrize("argv, mirror", [
    ([], True), (["--gpu"], True), (["--paper"], False), (["--no-mirror"], False),
    (["--paper", "--mirror"], True)])
def test_the_recipes_mirror_as_documented(argv, mirror):
    from jaxheading.app.cli import build_parser
    from jaxheading.app.experiments import _train_cnn_settings

    args = build_parser().parse_args(["train-cnn", *argv])
    assert _train_cnn_settings(args).mirror is mirror
