"""The MJX tunnel world: geometry, MAV, lidar against MuJoCo's C API, and the closed loop."""

import copy
import json
import math

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

import jaxheading as jh
from jaxheading.sim import tunnel as tn
from jaxheading.sim.lidar import LidarSensor, beam_angles, lidar_scan
from jaxheading.sim.rollout import FlightConfig, fly, fly_chunked, rollout
from jaxheading.sim.world import check_materials, export_xml, initial_data, make_world

_forward = jax.jit(mjx.forward)


@pytest.fixture(scope="module")
def mjolkudd():
    return make_world(tn.PRESETS["mjolkudd"])


@pytest.fixture(scope="module")
def straight():
    return make_world(tn.PRESETS["straight"])


# ---------------------------------------------------------------- tunnels


def test_presets_match_the_paper():
    m = tn.PRESETS["mjolkudd"]
    assert (m.width, m.height, m.length) == (3.5, 3.0, 30.0)
    big = tn.PRESETS["mine790"]
    assert (big.width, big.height, big.length) == (6.0, 4.0, 150.0)
    assert 0 < big.inclination < 0.1
    for spec in (m, big):  # S-shaped: one full sine period over the length
        meta = tn.tunnel_meta(spec)
        lateral = meta.centre[:, 1]
        assert lateral.max() > 0.5 and lateral.min() < -0.5
        assert abs(meta.length - spec.length) < 0.1


def test_meta_arrays_are_consistent():
    spec = tn.TunnelSpec(length=25.0, s_amplitude=2.0, s_wavelength=25.0, inclination=0.05)
    meta = tn.tunnel_meta(spec)
    steps = np.linalg.norm(np.diff(meta.centre, axis=0), axis=1)
    np.testing.assert_allclose(steps, 0.1, rtol=2e-3)  # arc-length samples every 0.1 m
    np.testing.assert_allclose(np.linalg.norm(meta.tangent, axis=1), 1.0, rtol=1e-5)
    # tangents are the centreline's direction (finite differences, 2nd order)
    fd = (meta.centre[2:] - meta.centre[:-2]) / np.linalg.norm(
        meta.centre[2:] - meta.centre[:-2], axis=1, keepdims=True)
    np.testing.assert_allclose(meta.tangent[1:-1], fd, atol=1e-3)
    assert np.allclose((meta.normal * meta.tangent).sum(1), 0, atol=1e-5)
    assert meta.floor_z[-1] == pytest.approx(25.0 * math.sin(0.05), rel=1e-3)


def test_every_tunnel_geom_has_a_material_and_no_collisions(mjolkudd):
    model = mjolkudd.model
    walls = model.geom_bodyid == 0
    assert walls.sum() >= 4 * 15  # 2 m boxes along 30 m
    assert np.all(model.geom_matid[walls] >= 0)
    assert np.all(model.geom_contype == 0) and np.all(model.geom_conaffinity == 0)
    # albedo variation lives in the geoms' rgba
    assert model.geom_rgba[walls, 0].std() > 0.01


def test_mjx_ray_fails_without_materials_and_we_check_first():
    # The failure we guard against: mjx.ray indexes mat_rgba[geom_matid] even with nmat = 0.
    mj = mujoco.MjSpec()
    mj.worldbody.add_geom(type=mujoco.mjtGeom.mjGEOM_BOX, size=[1, 1, 1], pos=[3, 0, 0])
    body = mj.worldbody.add_body(pos=[0, 0, 0])
    body.add_freejoint()
    body.add_geom(type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[0.1, 0, 0])
    model = mj.compile()
    mx = mjx.put_model(model)
    d = jax.jit(mjx.forward)(mx, mjx.make_data(mx))
    with pytest.raises(TypeError, match="gather"):  # a gather from the empty mat_rgba
        jax.block_until_ready(mjx.ray(mx, d, jnp.zeros(3), jnp.array([1.0, 0, 0])))
    with pytest.raises(ValueError, match="material"):
        check_materials(model)


def test_clutter_and_seeded_random_tunnels():
    a, b = tn.parse_tunnel("random:7"), tn.parse_tunnel("random:7")
    assert a == b and a != tn.parse_tunnel("random:8")
    spec = tn.TunnelSpec(clutter=6, seed=3)
    meta = tn.tunnel_meta(spec)
    assert len(meta.capsule_radius) == 3 and len(meta.box_half) == 3
    model = tn.build_tunnel(spec).compile()
    names = [model.geom(i).name for i in range(model.ngeom)]
    assert sum(n.startswith("pipe") for n in names) == 3
    # clutter stays inside the tunnel, against the walls
    lateral = np.abs(meta.capsule_ends[..., 1] - np.interp(
        meta.capsule_ends[..., 0], meta.centre[:, 0], meta.centre[:, 1]))
    assert np.all(lateral <= spec.width / 2 + 1e-3)


def test_parse_tunnel_json_and_errors(tmp_path):
    good = tmp_path / "t.json"
    good.write_text(json.dumps({"length": 40, "width": 4.0, "clutter": 2, "seed": 5}))
    spec = tn.parse_tunnel(str(good))
    assert (spec.length, spec.width, spec.clutter, spec.height) == (40, 4.0, 2, 3.0)
    cases = {
        "unknown keys": {"lenght": 30},
        "no room for the MAV": {"width": 0.5},
        "length must be": {"length": -3},
        "bends too sharp": {"s_amplitude": 5.0, "s_wavelength": 6.0},
    }
    for message, data in cases.items():
        bad = tmp_path / "bad.json"
        bad.write_text(json.dumps(data))
        with pytest.raises(ValueError, match=message):
            tn.parse_tunnel(str(bad))
    for text in ("nowhere", "random:x", str(tmp_path / "missing.json")):
        with pytest.raises(ValueError):
            tn.parse_tunnel(text)


def test_export_xml_loads_back_in_mujoco(tmp_path):
    path = export_xml(tn.PRESETS["mjolkudd"], tmp_path / "mjolkudd.xml")
    model = mujoco.MjModel.from_xml_path(str(path))
    original = make_world(tn.PRESETS["mjolkudd"]).model
    assert (model.ngeom, model.nbody, model.nu, model.nmat) == (
        original.ngeom, original.nbody, original.nu, original.nmat)
    # MJCF stores 6 significant digits
    np.testing.assert_allclose(model.geom_pos, original.geom_pos, atol=1e-4)
    assert model.body_mass.sum() == pytest.approx(1.5)


# ---------------------------------------------------------------- lidar vs mj_ray


def _mj_ray_scan(world, qpos):
    model = world.model
    data = mujoco.MjData(model)
    data.qpos[:] = np.asarray(qpos)
    mujoco.mj_forward(model, data)
    origin = data.site_xpos[world.lidar_site].copy()
    rot = data.site_xmat[world.lidar_site].reshape(3, 3)
    groups = np.zeros(6, np.uint8)
    groups[tn.WALL_GROUP] = 1
    geom = np.zeros(1, np.int32)
    out = []
    for a in np.asarray(beam_angles(360), np.float64):
        dist = mujoco.mj_ray(model, data, origin, rot @ [math.cos(a), math.sin(a), 0.0],
                             groups, 1, world.mav_body, geom)
        out.append(np.inf if dist < 0 else dist)
    return np.array(out)


@pytest.mark.parametrize("pose", [(2.0, 0.3, 1.0, 0.1), (14.0, -0.6, 1.2, -0.5),
                                  (27.5, 0.0, 0.8, 0.3)])
def test_lidar_equals_mj_ray(mjolkudd, pose):
    x, y, z, yaw = pose
    d = _forward(mjolkudd.mx, initial_data(mjolkudd, jnp.array([x, y, z]), yaw))
    exact = LidarSensor(noise=0.0, dropout=0.0)
    scan = jax.jit(lambda d, k: lidar_scan(mjolkudd, exact, d, d.qpos, k))
    reported, truth = scan(d, jax.random.key(0))
    want = _mj_ray_scan(mjolkudd, d.qpos)
    truth = np.asarray(truth)
    # the cast stops at 1.5 x range_max (18 m): farther echoes are no return
    assert np.any(want > 18.0) or pose[0] < 20  # from 27.5 m, beams back down reach past 18
    want = np.where(want <= 1.5 * exact.range_max, want, np.inf)
    assert np.array_equal(np.isfinite(truth), np.isfinite(want))
    hit = np.isfinite(want)
    # float32 ray-box intersections at up to ~15 m: 1e-4 m is ~7 float32 ulps of range
    np.testing.assert_allclose(truth[hit], want[hit], atol=1e-4)
    # the device report: 0 for no echo or beyond 12 m, the range otherwise
    reported = np.asarray(reported)
    far = ~hit | (want > 12.0)
    assert np.all(reported[far] == 0)
    np.testing.assert_allclose(reported[~far], want[~far], atol=1e-4)


def test_ray_caster_equals_mj_ray_on_boxes_and_pipes():
    """Random rays in a cluttered random tunnel (boxes, crates and capsule pipes), many of
    them cast from beside the pipes, against MuJoCo's C mj_ray (float64)."""
    from jaxheading.sim.rays import cast_rays, scene_of

    world = make_world(tn.random_tunnel(3))
    scene = scene_of(world)
    assert scene.cap_pos.shape[0] > 0  # the case under test: pipes are there
    model, data = world.model, mujoco.MjData(world.model)
    mujoco.mj_forward(model, data)
    groups = np.array([i == tn.WALL_GROUP for i in range(6)], np.uint8)
    rng = np.random.default_rng(0)
    pipes = np.asarray(scene.cap_pos)
    axes, halves = np.asarray(scene.cap_rot)[:, :, 2], np.asarray(scene.cap_size)[:, 1]
    origins = [pipes[i % len(pipes)] + rng.normal(0.0, 0.6, 3) for i in range(4)]
    origins += [np.asarray(world.meta.centre[i]) + [0.0, 0.0, 1.0] for i in (40, 200)]
    cast = jax.jit(lambda o, v: cast_rays(world, None, o, v))
    gid = np.zeros(1, np.int32)
    errors, same_geom, pipe_hits = [], [], 0
    for origin in origins:
        # half the rays aim at points along a pipe's axis (grazing ones included)
        k = rng.integers(0, len(pipes), 150)
        aim = pipes[k] + rng.uniform(-1, 1, (150, 1)) * halves[k, None] * axes[k]
        dirs = np.concatenate([aim - origin + rng.normal(0, 0.05, (150, 3)),
                               rng.normal(size=(150, 3))])
        dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
        dist, geom = (np.asarray(a) for a in cast(jnp.asarray(origin, jnp.float32),
                                                  jnp.asarray(dirs, jnp.float32)))
        for i, v in enumerate(dirs):
            want = mujoco.mj_ray(model, data, origin, v, groups, 1, world.mav_body, gid)
            assert (want < 0) == np.isinf(dist[i])
            if want >= 0:
                errors.append(abs(dist[i] - want))
                same_geom.append(geom[i] == gid[0])
                pipe_hits += model.geom_type[gid[0]] == mujoco.mjtGeom.mjGEOM_CAPSULE
    assert pipe_hits > 50
    # float32 at up to ~25 m, a few ulps; the C code is float64
    assert max(errors) < 1e-4
    # only near-ties (coplanar boxes overlapping at segment seams) may name another geom
    assert np.mean(same_geom) > 0.98


def test_lidar_noise_and_dropouts(mjolkudd):
    d = _forward(mjolkudd.mx, initial_data(mjolkudd, jnp.array([5.0, 0.0, 1.0]), 0.0))
    sensor = LidarSensor(noise=0.01, dropout=0.05)
    scan = jax.jit(lambda k: lidar_scan(mjolkudd, sensor, d, d.qpos, k))
    keys = jax.random.split(jax.random.key(1), 40)
    reported, truth = jax.vmap(scan)(keys)
    reported, truth = np.asarray(reported), np.asarray(truth)
    valid = np.isfinite(truth) & (truth < 11.0)
    dropped = (reported == 0) & valid
    assert 0.03 < dropped.mean() / valid.mean() < 0.07  # 5% dropouts, 40 scans x 360 beams
    ok = valid & (reported > 0)
    rel = reported[ok] / truth[ok] - 1
    assert abs(rel.mean()) < 1e-3 and rel.std() == pytest.approx(0.01, rel=0.1)


# ---------------------------------------------------------------- physics vs mj_step


def test_mjx_step_of_the_mav_equals_mujoco_c_mj_step():
    """The MAV's physics, 150 steps of random thrust and torques (actuator lags included),
    against MuJoCo C in float64: with the sparse mass-matrix factorisation the world uses,
    and with MJX's dense one."""
    from jaxheading.sim.world import _mav_model

    model = _mav_model()
    assert model.opt.jacobian == mujoco.mjtJacobian.mjJAC_SPARSE
    rng = np.random.default_rng(7)
    lo, hi = model.actuator_ctrlrange.T
    ctrls = rng.uniform(lo, hi, (150, model.nu))
    data = mujoco.MjData(model)
    data.qpos[:3] = (1.0, 0.2, 1.0)
    data.qpos[3:7] = (math.cos(0.3), 0.1, 0.0, math.sin(0.3)) / np.linalg.norm(
        (math.cos(0.3), 0.1, 0.0, math.sin(0.3)))
    data.qvel[:] = rng.uniform(-0.5, 0.5, model.nv)
    start = (data.qpos.copy(), data.qvel.copy())
    want = []
    for u in ctrls:
        data.ctrl[:] = u
        mujoco.mj_step(model, data)
        want.append(np.concatenate([data.qpos, data.qvel, data.act]))

    dense = copy.copy(model)  # its mass matrix factored densely by MJX
    dense.opt.jacobian = mujoco.mjtJacobian.mjJAC_DENSE
    got = {}
    for name, m in (("sparse", model), ("dense", dense)):
        mx = mjx.put_model(m)
        d = mjx.make_data(mx).replace(qpos=jnp.asarray(start[0], jnp.float32),
                                      qvel=jnp.asarray(start[1], jnp.float32))

        def step(d, u, mx=mx):
            d = mjx.step(mx, d.replace(ctrl=u))
            return d, jnp.concatenate([d.qpos, d.qvel, d.act])

        _, got[name] = jax.jit(lambda d, c, step=step: jax.lax.scan(step, d, c))(
            d, jnp.asarray(ctrls, jnp.float32))
    want = np.array(want)
    assert np.abs(want[-1, :3] - start[0][:3]).max() > 0.1  # the MAV went somewhere
    for name in ("sparse", "dense"):  # float32 against float64: 7e-5 here on a CPU
        np.testing.assert_allclose(np.asarray(got[name]), want, atol=2e-4, err_msg=name)


# ---------------------------------------------------------------- flight


def _one(world, config, gains, seed=0):
    return jax.jit(lambda g, k: rollout(world, config, g, k))(gains, jax.random.key(seed))


def test_hover_holds_altitude(straight):
    # vx = 0 and no yaw command: the MAV must hold 1 m within +-5 cm for 10 s.
    config = FlightConfig(method="lidar", duration=10.0, vx=0.0, max_offset=0.0, max_yaw=0.0,
                          trace=True, lidar=LidarSensor(noise=0.0, dropout=0.0))
    _, trace = _one(straight, config, jh.LidarParams().replace(theta_geom=1e6))
    z = np.asarray(trace.pos[:, 2])
    assert np.abs(z - 1.0).max() < 0.05
    drift = np.linalg.norm(np.asarray(trace.pos[-1, :2] - trace.pos[0, :2]))
    assert drift < 0.2


def test_lidar_method_flies_mjolkudd_and_the_flipped_sign_crashes(mjolkudd):
    centred = FlightConfig(method="lidar", duration=70.0, max_offset=0.0, max_yaw=0.0)
    good, _ = _one(mjolkudd, centred, jh.LidarParams())
    assert bool(good.success) and not bool(good.crashed)
    assert float(good.progress) > 27.0 and float(good.min_clearance) > 0.5
    flipped, _ = _one(mjolkudd, centred.replace(yaw_sign=-1.0), jh.LidarParams())
    assert bool(flipped.crashed) and not bool(flipped.success)
    assert float(flipped.progress) < 10.0


def test_batched_gains_must_match_the_keys(mjolkudd):
    config = FlightConfig(method="lidar", duration=1.0)
    keys = jax.random.split(jax.random.key(3), 2)
    three = jh.LidarParams().replace(theta_geom=jnp.array([0.5, 1.0, 1.5]))
    for flight in (lambda: fly(mjolkudd, config, three, keys),
                   lambda: fly_chunked(mjolkudd, config, three, keys)):
        with pytest.raises(ValueError, match=r"theta_geom has shape \(3,\).*one per drone \(2,\)"):
            flight()
    two = jh.LidarParams().replace(theta_geom=jnp.array([0.5, 1.0]))  # one per drone flies
    metrics, _ = jax.jit(lambda k: fly(mjolkudd, config, two, k))(keys)
    assert metrics.progress.shape == (2,)


def test_same_key_same_metrics_and_batch_equals_loop(mjolkudd):
    config = FlightConfig(method="lidar", duration=8.0)
    keys = jax.random.split(jax.random.key(3), 3)
    gains = jh.LidarParams()
    run = jax.jit(lambda k: fly(mjolkudd, config, gains, k))
    batch, _ = run(keys)
    again, _ = run(keys)
    for a, b in zip(jax.tree.leaves(batch), jax.tree.leaves(again), strict=True):
        assert np.array_equal(np.asarray(a), np.asarray(b))
    single = jax.jit(lambda k: rollout(mjolkudd, config, gains, k))
    for i in range(3):
        m, _ = single(keys[i])
        # vmapped and single-drone XLA programs may fuse float ops differently
        np.testing.assert_allclose(float(m.rms_lateral), float(batch.rms_lateral[i]),
                                   rtol=1e-3, atol=1e-4)
    # different keys: different initial conditions
    assert len(set(np.round(np.asarray(batch.rms_lateral), 5))) == 3


def test_straight_tunnel_mean_yaw_rate_near_zero(straight):
    config = FlightConfig(method="lidar", duration=42.0, max_offset=0.0, max_yaw=0.0,
                          trace=True)
    metrics, trace = _one(straight, config, jh.LidarParams())
    rates = np.asarray(trace.yaw_rate)[np.asarray(trace.alive)]
    assert abs(rates.mean()) < 0.01 and bool(metrics.success)
    assert float(metrics.rms_lateral) < 0.1


def test_gains_vmap_and_no_retrace(mjolkudd):
    config = FlightConfig(method="lidar", duration=3.0)
    traces = []

    @jax.jit
    def run(theta):
        traces.append(1)
        gains = jh.LidarParams().replace(theta_geom=theta)
        return fly(mjolkudd, config, gains, jax.random.split(jax.random.key(0), 4))[0]

    m = run(jnp.linspace(0.5, 2.0, 4))
    assert m.progress.shape == (4,)
    run(jnp.linspace(0.7, 2.5, 4))
    assert len(traces) == 1


def test_bad_flight_config():
    with pytest.raises(ValueError, match="unknown method"):
        FlightConfig(method="sonar")
    with pytest.raises(ValueError, match="duration"):
        FlightConfig(duration=0.0)


def test_chunked_flight_equals_one_shot(mjolkudd):
    from jaxheading.sim.rollout import fly_chunked

    config = FlightConfig(method="lidar", duration=3.0, trace=True)
    keys = jax.random.split(jax.random.key(5), 2)
    gains = jh.LidarParams()
    whole, whole_trace = jax.jit(lambda k: fly(mjolkudd, config, gains, k))(keys)
    ticks = []
    parts, part_trace = fly_chunked(mjolkudd, config, gains, keys, chunk_s=1.3,
                                    progress=ticks.append)
    assert sum(ticks) == 30 and len(ticks) == 3  # 13 + 13 + 4 ticks at 10 Hz
    # the same program split in three: XLA may fuse float ops differently across chunks
    np.testing.assert_allclose(part_trace.pos, np.asarray(whole_trace.pos), atol=1e-4)
    np.testing.assert_allclose(parts.progress, np.asarray(whole.progress), atol=1e-4)


# ---------------------------------------------------------------- estimators on sim frames


# the other bend is this one mirrored (tests/sim/test_mirror.py): slow
@pytest.mark.parametrize("s, side", [(5.0, +1), pytest.param(20.0, -1, marks=pytest.mark.slow)])
def test_camera_estimators_follow_a_bend(mjolkudd, s, side):
    # mjolkudd's S bends right before x = 7.5 m and left before x = 22.5 m: a MAV on the
    # centreline facing the local tangent sees the far end on that side of the image.
    import jaxheading as jh
    from jaxheading.sim.camera import CameraParams, render
    from jaxheading.sim.truth import farthest_visible_x

    meta = mjolkudd.meta
    i = int(np.argmin(np.abs(meta.s - s)))
    pos = jnp.asarray(meta.centre[i] + np.array([0.0, 0.0, 1.0]))
    yaw = float(np.arctan2(meta.tangent[i, 1], meta.tangent[i, 0]))
    d = _forward(mjolkudd.mx, initial_data(mjolkudd, pos, yaw))
    camera = CameraParams()
    image, _ = jax.jit(lambda q: render(mjolkudd, camera, d, q, jax.random.key(0)))(d.qpos)
    truth, visible = farthest_visible_x(mjolkudd, camera, d, d.qpos)
    centre = camera.width / 2
    assert bool(visible) and np.sign(float(truth) - centre) == side
    for estimate in (jh.depth_heading(jh.DepthParams(), image),
                     jh.contour_heading(jh.ContourParams(), image)):
        assert np.sign(float(estimate.sx) - centre) == side
        assert np.sign(float(estimate.yaw_rate)) == -side  # REP-103: right bend, right turn


@pytest.mark.parametrize("law", ["balance", "inverse_square"])
def test_potential_field_pushes_away_from_the_near_wall(law):
    from jaxheading.sim.rollout import _potential_field

    config = FlightConfig(avoid_walls=True, field_law=law)
    angles = beam_angles(360)
    ranges = jnp.where(jnp.sin(angles) > 0, 0.6, 2.5)  # left wall 0.6 m, right 2.5 m
    assert float(_potential_field(config, ranges, angles)) < 0  # push right (-y)
    assert float(_potential_field(config, ranges[::-1], angles)) > 0
    assert float(_potential_field(config, jnp.full(360, 1.5), angles)) == pytest.approx(0, abs=1e-6)


def _straight_walls(width, offset, angles):
    """Exact ranges from (0, offset) to the walls y = +-width / 2, in float64 NumPy."""
    a = np.asarray(angles, np.float64)
    wall = np.where(np.sin(a) > 0, width / 2 - offset, width / 2 + offset)
    with np.errstate(divide="ignore"):
        r = wall / np.abs(np.sin(a))
    return jnp.asarray(np.where(np.abs(np.sin(a)) > 1e-9, np.minimum(r, 12.0), 12.0),
                       jnp.float32)


@pytest.mark.parametrize("width", [2.0, 3.0, 6.0])
def test_balance_law_pushes_the_offset_back_at_any_width(width):
    """Between straight walls the balance law's push is -centring_gain * offset whatever
    the width, while the paper's 1/r^2 field weakens as about 1 / width^3."""
    from jaxheading.sim.rollout import _potential_field

    angles = beam_angles(360)
    balance = FlightConfig(avoid_walls=True, field_law="balance", centring_gain=1.5)
    square = FlightConfig(avoid_walls=True, field_law="inverse_square")
    for offset in (0.1, -0.15):  # +y: left of the centreline
        ranges = _straight_walls(width, offset, angles)
        assert float(_potential_field(balance, ranges, angles)) == pytest.approx(
            -1.5 * offset, abs=1e-5)
    pushes = [float(_potential_field(square, _straight_walls(w, 0.1, angles), angles))
              for w in (3.0, 6.0)]
    assert 5.0 < pushes[0] / pushes[1] < 10.0  # 8 for a pure 1 / w^3


def test_field_laws_clip_and_refuse_unknown_names():
    from jaxheading.sim.rollout import FIELD_MAX_SPEED, _potential_field

    angles = beam_angles(360)
    ranges = _straight_walls(10.0, 4.0, angles)  # 1 m from the left wall, 9 m from the right
    for law in ("balance", "inverse_square"):
        config = FlightConfig(avoid_walls=True, field_law=law, centring_gain=5.0,
                              field_gain=100.0)
        assert float(_potential_field(config, ranges, angles)) == pytest.approx(-FIELD_MAX_SPEED)
    with pytest.raises(ValueError, match="field_law must be one of inverse_square, balance"):
        FlightConfig(field_law="magnetic")
    for bad in (-1.0, 0.0, float("inf"), float("nan")):
        with pytest.raises(ValueError, match="centring_gain must be a finite number > 0"):
            FlightConfig(centring_gain=bad)


@pytest.mark.parametrize("offset, yaw", [(0.0, 0.0), (0.5, 0.0), (-0.4, 0.2), (0.3, -1.7)])
def test_pursuit_target_is_the_centreline_point_ahead_projected_by_hand(offset, yaw):
    """In the straight tunnel the point 2 m ahead of the nearest sample is (x + 2, 0, 1.5):
    its pinhole projection from the camera 0.12 m ahead of the body, computed in float64
    NumPy, is the target; behind the camera (yaw -1.7 rad) it is the edge on its side."""
    from jaxheading.sim.camera import CameraParams
    from jaxheading.sim.truth import PURSUIT_LOOKAHEAD, centreline_of, pursuit_x_in
    from jaxheading.sim.tunnel import PRESETS

    world = make_world(PRESETS["straight"])
    camera = CameraParams()
    pos = np.array([5.0, offset, 1.0])
    qpos = jnp.asarray(np.concatenate([pos, [math.cos(yaw / 2), 0, 0, math.sin(yaw / 2)]]),
                       jnp.float32)
    x, valid = jax.jit(lambda q: pursuit_x_in(centreline_of(world), camera, q))(qpos)
    target = np.array([5.0 + PURSUIT_LOOKAHEAD, 0.0, PRESETS["straight"].height / 2])
    c, s = math.cos(yaw), math.sin(yaw)
    cam = pos + 0.12 * np.array([c, s, 0.0])
    rel = target - cam
    forward, left = rel[0] * c + rel[1] * s, -rel[0] * s + rel[1] * c
    f = (camera.width / 2) / math.tan(camera.fov / 2)
    want = camera.width / 2 - f * left / forward if forward > 0 else (
        0.0 if left > 0 else camera.width)
    assert bool(valid)
    assert float(x) == pytest.approx(float(np.clip(want, 0, camera.width)), abs=1e-3)


@pytest.mark.parametrize("field, bad", [
    ("duration", True), ("duration", float("nan")), ("duration", 14401.0),
    ("vx", -1.0), ("vx", float("nan")), ("vx", float("inf")), ("vx", 11.0), ("vx", True),
    ("altitude", 0.0), ("altitude", float("nan")), ("altitude", 25.0),
    ("start_s", -1.0), ("start_s", float("nan")), ("start_s", 6000.0),
    ("start_spread", -0.5), ("start_spread", float("inf")),
    ("max_offset", float("nan")), ("max_offset", -0.1), ("max_offset", 11.0),
    ("max_yaw", float("nan")), ("max_yaw", -0.1), ("max_yaw", 4.0),
    ("yaw_sign", 0.5), ("yaw_sign", float("nan")), ("yaw_sign", "1"),
])
def test_flight_config_refuses_numbers_out_of_range(field, bad):
    """Before: start_s=1000 gave success at t=0.01 s, a NaN speed or offset gave NaN metrics
    that did not count as a crash, vx=-1 flew backwards and duration=True flew 1 s."""
    with pytest.raises(ValueError, match=rf"FlightConfig\.{field} must be"):
        FlightConfig(**{field: bad})


def test_flight_config_keeps_sensible_numbers_and_traced_ones():
    FlightConfig(vx=0.0, max_offset=0.0, max_yaw=0.0, yaw_sign=-1, start_s=0.0,
                 duration=np.float64(3.0), altitude=np.float32(1.5))
    FlightConfig(vx=jnp.float32(0.5), max_offset=jnp.ones(4))  # arrays pass: traced fields
    config = FlightConfig()
    assert jax.tree.unflatten(jax.tree.structure(config), jax.tree.leaves(config)) == config


@pytest.mark.parametrize("owner, field, bad", [
    ("LidarSensor", "range_max", -1.0), ("LidarSensor", "range_max", float("nan")),
    ("LidarSensor", "range_max", 2e4), ("LidarSensor", "range_min", -0.1),
    ("LidarSensor", "range_min", 20.0), ("LidarSensor", "noise", float("nan")),
    ("LidarSensor", "noise", -0.01), ("LidarSensor", "dropout", 1.5),
    ("LidarSensor", "n_beams", 0), ("LidarSensor", "n_beams", 2.5),
    ("LidarSensor", "n_beams", 70_000), ("LidarSensor", "rate_hz", 0.0),
    ("LidarSensor", "rate_hz", 1e4), ("LidarSensor", "rate_hz", True),
    ("LidarSensor", "rate_hz", 30.0), ("LidarSensor", "rate_hz", 7.0),  # 3.3, 14.3 steps
    ("ControllerParams", "k_vel", 0.0), ("ControllerParams", "accel_max", float("inf")),
    ("ControllerParams", "tilt_max", 2.0), ("ControllerParams", "k_yaw", -0.4),
    ("ControllerParams", "d_att", float("nan")), ("ControllerParams", "k_z", "9"),
])
def test_sensor_and_controller_refuse_numbers_that_do_not_fly(owner, field, bad):
    """Before: a negative range_max read every return as open space, a NaN noise made every
    range NaN, a zero gain or a tilt past 90 degrees flew into the floor; all silently."""
    from jaxheading.sim.controller import ControllerParams
    from jaxheading.sim.lidar import LidarSensor

    cls = {"LidarSensor": LidarSensor, "ControllerParams": ControllerParams}[owner]
    with pytest.raises(ValueError, match=rf"{owner}\.{field} must be"):
        cls(**{field: bad})


@pytest.mark.parametrize("field", ["lidar", "controller", "camera"])
def test_flight_config_refuses_parts_of_the_wrong_kind(field):
    """Before: lidar=None or camera="x" raised AttributeError deep inside the rollout."""
    with pytest.raises(ValueError, match=rf"FlightConfig\.{field} must be a"):
        FlightConfig(**{field: "x"})


def test_tree_maps_build_pytrees_without_the_constructors_checks():
    """An axis spec (`jax.tree.map(lambda _: 0, config)`) is no sensor: unflattening skips
    `__post_init__`, construction and `.replace` do not."""
    from jaxheading.sim.lidar import LidarSensor

    spec = jax.tree.map(lambda _: 0, FlightConfig())
    assert spec.lidar.range_max == 0 and spec.vx == 0
    with pytest.raises(ValueError, match=r"LidarSensor\.range_max"):
        LidarSensor().replace(range_max=0.0)
    with pytest.raises(ValueError, match=r"FlightConfig\.altitude"):
        FlightConfig().replace(altitude=0.0)


def test_a_start_above_the_ceiling_is_refused(straight):
    """Before: altitude 10 m in a 3 m tunnel flew, and every drone crashed at 0.01 s."""
    from jaxheading.sim import rollout as ro

    keys = jax.random.split(jax.random.key(0), 2)
    with pytest.raises(ValueError, match="FlightConfig.altitude .* must lie below the ceiling"):
        ro.fly_chunked(straight, FlightConfig(duration=1.0, altitude=10.0), jh.LidarParams(),
                       keys)


def test_a_start_past_the_finish_is_refused_before_anything_compiles(straight, monkeypatch):
    """start_s beyond the 40 m straight tunnel was clipped to its end: success at once."""
    from jaxheading.sim import rollout as ro

    monkeypatch.setattr(ro.jax, "jit", lambda *a, **k: pytest.fail("compiled"))
    keys = jax.random.split(jax.random.key(0), 2)
    length = float(straight.meta.length)
    for config in (FlightConfig(start_s=1000.0),
                   FlightConfig(start_s=length - 2.0, start_spread=1.5)):
        for flight in (ro.fly_chunked, ro.fly):
            with pytest.raises(ValueError, match="start_s \\+ start_spread .* must lie before "
                                                 "the finish"):
                flight(straight, config, jh.LidarParams(), keys)
    ro.check_start(straight, FlightConfig(start_s=length - 1.5))  # just before: flies


@pytest.mark.parametrize("chunk_s", [float("inf"), float("nan"), 0.0, -1.0, True, None])
def test_fly_chunked_refuses_chunks_that_are_no_finite_time(straight, chunk_s, monkeypatch):
    """Before: chunk_s=inf raised OverflowError (cannot convert float infinity to integer)."""
    from jaxheading.sim import rollout as ro

    monkeypatch.setattr(ro.jax, "jit", lambda *a, **k: pytest.fail("compiled"))
    with pytest.raises(ValueError, match="chunk_s must be a finite number of seconds > 0"):
        ro.fly_chunked(straight, FlightConfig(duration=1.0), jh.LidarParams(),
                       jax.random.split(jax.random.key(0), 2), chunk_s=chunk_s)


def test_flown_duration_is_whole_sensor_ticks(straight):
    from jaxheading.sim.rollout import flown_duration

    assert flown_duration(straight, FlightConfig(duration=0.001)) == 0.1  # one 10 Hz tick
    assert flown_duration(straight, FlightConfig(duration=0.15)) == 0.2
    assert flown_duration(straight, FlightConfig(duration=70.0)) == 70.0
    assert flown_duration(straight, FlightConfig(method="depth", duration=0.001)) == 0.05
