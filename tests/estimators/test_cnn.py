"""Method c: the Flax CNN, its preprocessing, data, training, checkpoints and CLI."""

import json
import math
import os
import subprocess
import sys
import textwrap

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

import jaxheading as jh
from jaxheading.cnn import (
    Architecture,
    HeadingCNN,
    load_model,
    parameter_count,
    preprocess,
    weights_dict,
)
from jaxheading.train import cnn_train
from jaxheading.train.cnn_data import DataSettings, paper_label, sample_batch, tunnel_set

TINY = Architecture(widths=(4, 8), dense=8)
SMALL_DATA = DataSettings(width=64, height=48)


def _frames(n, seed=0):
    """uint8 RGB frames (n, 48, 64, 3): bright walls and a dark open patch at a known x."""
    rng = np.random.default_rng(seed)
    xs = rng.uniform(0.15, 0.85, n)
    cols = (np.arange(64) + 0.5) / 64
    frames = np.full((n, 48, 64, 3), 190, np.uint8)
    for i, x in enumerate(xs):
        frames[i, 12:36, np.abs(cols - x) < 0.12] = 15
    noise = rng.integers(-10, 10, frames.shape)
    return np.clip(frames + noise, 0, 255).astype(np.uint8), xs.astype(np.float32)


def test_paper_architecture_shape_and_parameter_count():
    model = HeadingCNN(rngs=nnx.Rngs(0))
    out = model(jnp.zeros((3, 128, 128, 1)) + 0.3)
    assert out.shape == (3,)
    assert np.all((out > 0) & (out < 1))  # sigmoid output
    # 3x3 valid convs: 128 -> 126 -> pool 63 -> 61 -> pool 30; 30 * 30 * 64 features
    expected = (3 * 3 * 1 * 32 + 32) + (3 * 3 * 32 * 64 + 64) + (30 * 30 * 64 * 128 + 128) \
        + (128 + 1)
    assert parameter_count(model) == expected == 7_391_873
    shapes = {k: v.shape for k, v in weights_dict(model).items()}
    assert shapes["convs.0.kernel"] == (3, 3, 1, 32) and shapes["dense.kernel"] == (57600, 128)


def test_preprocess_equals_opencv_grey_and_area_resize():
    image = (np.random.default_rng(1).random((120, 160, 3)) * 255).astype(np.uint8)
    ours = np.asarray(jax.jit(preprocess)(image))[..., 0]
    grey = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY).astype(np.float32)
    ref = cv2.resize(grey, (128, 128), interpolation=cv2.INTER_AREA) / 255.0
    # float32 matmuls against OpenCV's float32 area sums
    np.testing.assert_allclose(ours, ref, atol=2e-6)


@pytest.mark.parametrize("before, after", [((480, 640), (512, 512)), ((480, 640), (128, 128)),
                                           ((120, 160), (128, 128)), ((7, 3), (3, 7)),
                                           ((1, 5), (4, 1)), ((5, 5), (5, 5)),
                                           ((479, 641), (512, 512))])  # no short period
def test_area_resize_by_bands_equals_the_dense_weights(before, after):
    """`_image.area_resize` (the weights' bands as multiply-adds) against the dense
    `area_weights` products in float64, shrinking, enlarging and both at once, with a
    channel axis, by static slices where the bands repeat and by gathers where they do not
    (479 -> 512); against OpenCV's INTER_AREA where it shrinks; and its gradient against
    the dense transpose A^T G B."""
    from jaxheading._image import area_resize
    from jaxheading.runtime.resize import area_weights

    rng = np.random.default_rng(sum(before + after))
    x = (rng.random(before + (3,)) * 255).astype(np.float32)
    rows, cols = (area_weights(n, m).astype(np.float64) for n, m in zip(before, after, strict=True))
    want = np.einsum("jw,iwc->ijc", cols, np.einsum("ih,hwc->iwc", rows, x.astype(np.float64)))
    got = np.asarray(jax.jit(lambda a: area_resize(a, *after))(x))
    assert got.shape == after + (3,)
    np.testing.assert_allclose(got, want, rtol=0, atol=2e-7 * 255)
    if after[0] <= before[0] and after[1] <= before[1]:
        ref = cv2.resize(x, after[::-1], interpolation=cv2.INTER_AREA)
        np.testing.assert_allclose(got, ref, rtol=0, atol=4e-7 * 255)
    g = rng.standard_normal(after).astype(np.float32)
    grad = np.asarray(jax.grad(lambda a: jnp.sum(area_resize(a, *after) * g))(x[..., 0]))
    np.testing.assert_allclose(grad, rows.T @ g @ cols, rtol=0, atol=1e-6)


def test_dropout_only_with_a_key_and_heading_sign():
    model = HeadingCNN(TINY, rngs=nnx.Rngs(0))
    x = jnp.full((4, 128, 128, 1), 0.5)
    assert np.array_equal(model(x), model(x))  # deterministic without a key
    noisy = model(x, jax.random.key(0))
    assert not np.allclose(noisy, model(x))
    # REP-103: sx right of centre turns right (negative rate), like the other methods
    res = jh.cnn_heading(jh.CnnParams(), model, np.zeros((48, 64, 3), np.uint8))
    assert float(res.yaw_rate) == pytest.approx(-(float(res.sx_unit) - 0.5) / 2.5, abs=1e-6)


def test_tiny_training_lowers_the_loss_on_a_toy_set():
    frames, xs = _frames(64)
    x = jax.vmap(preprocess)(frames)
    arch = Architecture(widths=(4, 8), dense=32)  # higher rates saturate the sigmoid at 0
    settings = cnn_train.TrainSettings(arch=arch)
    model = HeadingCNN(arch, rngs=nnx.Rngs(0))
    graphdef, params = nnx.split(model)
    optimizer = cnn_train.make_optimizer(settings)
    params, opt_state = cnn_train.replicate((params, optimizer.init(params)))
    step = cnn_train.make_step(graphdef, optimizer, settings)
    first = float(cnn_train.mape(xs, nnx.merge(graphdef, params)(x)))
    for i in range(80):
        params, opt_state, _ = step(params, opt_state, x, jnp.asarray(xs), jnp.ones(len(xs)),
                                    jax.random.key(i))
    last = float(cnn_train.mape(xs, nnx.merge(graphdef, params)(x)))
    assert last < 0.5 * first, (first, last)
    assert step._cache_size() == 1  # one compile for every step


def test_a_donated_step_equals_the_plain_one_and_takes_its_inputs():
    # train() donates; a caller who keeps its arrays must not get them deleted by default
    arch = Architecture(widths=(4, 8), dense=8)
    settings = cnn_train.TrainSettings(arch=arch)
    graphdef, params = nnx.split(HeadingCNN(arch, rngs=nnx.Rngs(0)))
    optimizer = cnn_train.make_optimizer(settings)
    x = jax.random.uniform(jax.random.key(1), (8, 128, 128, 1))
    y = jax.random.uniform(jax.random.key(2), (8,), minval=0.2, maxval=0.8)
    out = {}
    for donate in (False, True):
        state = jax.tree.map(jnp.copy, (params, optimizer.init(params)))
        step = cnn_train.make_step(graphdef, optimizer, settings, donate=donate)
        out[donate] = jax.device_get(step(*state, x, y, jnp.ones(8), jax.random.key(3)))
        deleted = [leaf.is_deleted() for leaf in jax.tree.leaves(state)]
        assert all(deleted) if donate else not any(deleted)
    for a, b in zip(jax.tree.leaves(out[False]), jax.tree.leaves(out[True]), strict=True):
        np.testing.assert_array_equal(a, b)


def test_a_pooled_step_equals_the_step_on_the_batch_it_picks():
    # train() keeps a pool that fits on the device and gathers there; the host used to
    arch = Architecture(widths=(4, 8), dense=8)
    settings = cnn_train.TrainSettings(arch=arch)
    graphdef, params = nnx.split(HeadingCNN(arch, rngs=nnx.Rngs(0)))
    optimizer = cnn_train.make_optimizer(settings)
    rng = np.random.default_rng(4)
    pool = (rng.random((20, 128, 128, 1), np.float32),
            rng.uniform(0.2, 0.8, 20).astype(np.float32), (np.arange(20) % 3 > 0) * 1.0)
    pick = np.array([19, 3, 3, 0, 7, 12, 5, 19])
    state = (params, optimizer.init(params))
    plain = cnn_train.make_step(graphdef, optimizer, settings)
    pooled = cnn_train.make_step(graphdef, optimizer, settings, pooled=True, donate=True)
    want = jax.device_get(plain(*state, *(a[pick] for a in pool), jax.random.key(3)))
    on_device = cnn_train.replicate(pool)
    got = jax.device_get(pooled(*jax.tree.map(jnp.copy, state), on_device,
                                jnp.asarray(pick, jnp.int32), jax.random.key(3)))
    for a, b in zip(jax.tree.leaves(want), jax.tree.leaves(got), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-7)
    assert not any(a.is_deleted() for a in on_device)  # the pool is not donated


def test_a_pool_goes_on_the_device_only_where_it_fits(monkeypatch):
    monkeypatch.setattr(cnn_train, "free_bytes", lambda device: 1000)
    assert cnn_train.pool_fits_devices(500)
    assert not cnn_train.pool_fits_devices(501)
    monkeypatch.setattr(cnn_train, "free_bytes", lambda device: None)  # unknown: the host
    assert not cnn_train.pool_fits_devices(1)


# label (i) also trains in test_tiny_training_lowers_the_loss_on_a_toy_set (the default)
@pytest.mark.parametrize("label", [pytest.param(label, marks=pytest.mark.slow)
                                   if label == "paper" else label for label in cnn_train.LABELS])
def test_the_label_setting_picks_what_the_net_learns(label):
    # MAPE saturates the sigmoid at higher rates
    lr = {"truth": 2e-2, "pursuit": 2e-2, "paper": 1e-3}[label]
    """Label (i) says 0.2 everywhere, the truth and the pursuit target 0.8 where there is
    one (elsewhere: 0.0 flagged missing, and NaN): the net learns the label it is told, and
    a missing target is not learned."""
    x = jax.random.uniform(jax.random.key(0), (32, 128, 128, 1))
    ok = np.arange(32) % 4 != 0
    data = dict(x=x, label=np.full(32, 0.2, np.float32), truth_ok=ok,
                truth=np.where(ok, 0.8, 0.0).astype(np.float32),
                pursuit=np.where(ok, 0.8, np.nan).astype(np.float32))
    arch = Architecture(widths=(4, 8), dense=16)
    settings = cnn_train.TrainSettings(arch=arch, label=label, lr=lr)
    graphdef, params = nnx.split(HeadingCNN(arch, rngs=nnx.Rngs(0)))
    optimizer = cnn_train.make_optimizer(settings)
    params, opt_state = cnn_train.replicate((params, optimizer.init(params)))
    step = cnn_train.make_step(graphdef, optimizer, settings)
    y, w = cnn_train.targets(settings, data)
    for i in range(100):
        params, opt_state, _ = step(params, opt_state, x, y, w, jax.random.key(i))
    pred = float(jnp.mean(nnx.merge(graphdef, params)(x)))
    if label != "paper":  # the missing targets would pull it to 0.6 (or NaN) if they counted
        assert pred == pytest.approx(0.8, abs=0.05)
    else:  # MAPE with Adam overshoots towards 0 (the reason the truth has another loss)
        assert pred < 0.3


def test_soft_cross_entropy_is_the_textbook_one_and_masks():
    z = jnp.array([-30.0, -1.0, 0.0, 2.0, 30.0])
    t = jnp.array([0.0, 0.3, 0.5, 0.9, 1.0])
    p = jax.nn.sigmoid(z.astype(jnp.float64) if jax.config.x64_enabled else z)
    textbook = -(t * jnp.log(jnp.clip(p, 1e-30)) + (1 - t) * jnp.log(jnp.clip(1 - p, 1e-30)))
    np.testing.assert_allclose(cnn_train.soft_cross_entropy(t, z, jnp.ones(5)),
                               jnp.mean(textbook), rtol=1e-5)
    w = jnp.array([1.0, 0.0, 1.0, 0.0, 1.0])
    np.testing.assert_allclose(cnn_train.soft_cross_entropy(t, z, w),
                               (textbook[0] + textbook[2] + textbook[4]) / 3, rtol=1e-5)
    # the gradient where the sigmoid saturates on the wrong side is not zero
    g = jax.grad(lambda z: cnn_train.soft_cross_entropy(jnp.ones(1), z, jnp.ones(1)))
    assert float(g(jnp.array([-30.0]))[0]) == pytest.approx(-1.0, abs=1e-6)


def test_keras_decay_schedule():
    settings = cnn_train.TrainSettings()
    opt = cnn_train.make_optimizer(settings)
    params = {"w": jnp.ones(3)}
    state = opt.init(params)
    # Adam's first step moves each weight by ~lr; after t updates by lr / (1 + decay t)
    for _ in range(1000):
        updates, state = opt.update({"w": jnp.ones(3)}, state, params)
    assert float(-updates["w"][0]) == pytest.approx(1e-3 / (1 + 5e-6 * 999), rel=1e-3)


def test_checkpoint_round_trip_is_exact(tmp_path):
    model = HeadingCNN(TINY, rngs=nnx.Rngs(3))
    _, params = nnx.split(model)
    settings = cnn_train.TrainSettings(arch=TINY)
    opt = cnn_train.make_optimizer(settings)
    state = opt.init(params)
    state = opt.update(jax.tree.map(jnp.ones_like, params), state, params)[1]
    key = jax.random.key(7)
    manager = cnn_train._checkpointer(tmp_path)
    cnn_train._save(manager, 5, params, state, key)
    blank = nnx.split(HeadingCNN(TINY, rngs=nnx.Rngs(4)))[1]
    epoch, p2, s2, k2 = cnn_train._restore(cnn_train._checkpointer(tmp_path), blank,
                                            opt.init(blank), jax.random.key(0))
    assert epoch == 5
    for a, b in zip(jax.tree.leaves((params, state)), jax.tree.leaves((p2, s2)), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert np.array_equal(jax.random.key_data(key), jax.random.key_data(k2))


_SHARDED = textwrap.dedent("""
    import os, sys
    os.environ["XLA_FLAGS"] = "--xla_force_host_platform_device_count=" + sys.argv[1]
    import jax, jax.numpy as jnp, numpy as np
    from flax import nnx
    from jaxheading.cnn import Architecture, HeadingCNN
    from jaxheading.train import cnn_train
    arch = Architecture(widths=(4, 8), dense=8)
    settings = cnn_train.TrainSettings(arch=arch)
    graphdef, params = nnx.split(HeadingCNN(arch, rngs=nnx.Rngs(0)))
    opt = cnn_train.make_optimizer(settings)
    step = cnn_train.make_step(graphdef, opt, settings)
    x = jax.random.uniform(jax.random.key(1), (16, 128, 128, 1))
    y = jax.random.uniform(jax.random.key(2), (16,), minval=0.2, maxval=0.8)
    start = cnn_train.replicate((params, opt.init(params)))
    params, state = start
    for i in range(3):
        params, state, loss = step(params, state, x, y, jnp.ones(16), jax.random.key(10 + i))
    assert len(jax.devices()) == int(sys.argv[1])
    # the same steps from a pool held whole on every device, each taking its indices
    pooled = cnn_train.make_step(graphdef, opt, settings, pooled=True)
    pool = cnn_train.replicate((x, y, jnp.ones(16)))
    pick = cnn_train.replicate(jnp.arange(16, dtype=jnp.int32))
    p2, s2 = start
    for i in range(3):
        p2, s2, loss2 = pooled(p2, s2, pool, pick, jax.random.key(10 + i))
    for a, b in zip(jax.tree.leaves(params), jax.tree.leaves(p2), strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-6)
    np.savez(sys.argv[2], loss=np.asarray(loss),
             **{str(i): np.asarray(v) for i, v in enumerate(jax.tree.leaves(params))})
""")


def test_sharded_train_step_equals_single_device(tmp_path):
    """Data parallel over 8 forced CPU devices: the same parameters after 3 steps, from a
    batch and from a pool on every device."""
    out = {}
    env = {**os.environ, "JAX_PLATFORMS": "cpu"}
    for n in (1, 8):
        path = tmp_path / f"{n}.npz"
        subprocess.run([sys.executable, "-c", _SHARDED, str(n), str(path)], check=True,
                       env=env, timeout=300)
        out[n] = np.load(path)
    for k in out[1].files:
        # float32 sums split over 8 devices: reassociation only
        np.testing.assert_allclose(out[8][k], out[1][k], rtol=1e-5, atol=1e-6)


_SHARDED_DRAW = textwrap.dedent("""
    import os, sys
    os.environ["XLA_FLAGS"] = "--xla_force_host_platform_device_count=2"
    import jax, numpy as np
    from jax.sharding import Mesh
    from jaxheading.train.cnn_data import DataSettings, sample_batch, tunnel_set
    tunnels, data = tunnel_set([3, 4]), DataSettings(width=64, height=48)
    mesh = Mesh(np.array(jax.devices()), ("batch",))
    draw = lambda mesh: jax.jit(lambda k: sample_batch(tunnels, data, k, 8, chunk=2,
                                                       mesh=mesh))(jax.random.key(3))
    alone, spread = draw(None), draw(mesh)
    assert len(spread["x"].sharding.device_set) == 2
    for f in alone:  # each device renders its half of the same keys
        np.testing.assert_allclose(np.asarray(spread[f]), np.asarray(alone[f]), atol=1e-6)
    print("ok")
""")


@pytest.mark.slow  # ~45 s: two compiles of the renderer in a subprocess
def test_a_batch_drawn_over_two_devices_is_the_one_device_batch():
    """`sample_batch` with a mesh (shard_map: each device renders its share, `chunk` at
    a time) gives the samples of the same keys drawn on one device."""
    env = {**os.environ, "JAX_PLATFORMS": "cpu"}
    proc = subprocess.run([sys.executable, "-c", _SHARDED_DRAW], capture_output=True,
                          text=True, env=env, timeout=300)
    assert proc.returncode == 0 and proc.stdout.strip().endswith("ok"), proc.stderr[-3000:]


@pytest.fixture(scope="module")
def tunnels():
    return tunnel_set([3, 4])


def test_sample_batch_shapes_ranges_and_keys(tunnels):
    draw = jax.jit(lambda k: sample_batch(tunnels, SMALL_DATA, k, 6))
    a, b = draw(jax.random.key(0)), draw(jax.random.key(0))
    assert a["x"].shape == (6, 128, 128, 1) and a["label"].shape == (6,)
    assert np.all((a["label"] >= 0) & (a["label"] <= 1))
    assert np.all((a["truth"] >= 0) & (a["truth"] <= 1))
    for f in a:
        np.testing.assert_array_equal(a[f], b[f])  # same key, same samples
    c = draw(jax.random.key(1))
    assert not np.allclose(a["x"], c["x"])


def test_randomised_samples_keep_the_pose_and_get_their_truth_from_the_drawn_camera(tunnels):
    """With randomisation a frame differs from the plain one of the same key and pose,
    and its truth is `farthest_visible_x_in` at the drawn (tilted) pose and FoV."""
    import dataclasses

    from jaxheading.sim.randomise import Randomisation, render_randomised
    from jaxheading.sim.truth import farthest_visible_x_in, random_pose_in
    from jaxheading.train.cnn_data import sample

    randomised = dataclasses.replace(SMALL_DATA, randomise=True)
    key = jax.random.key(5)
    a = jax.jit(lambda k: sample(tunnels, SMALL_DATA, k))(key)
    b = jax.jit(lambda k: sample(tunnels, randomised, k))(key)
    assert not np.allclose(a["x"], b["x"])
    # the same draw by hand: tunnel, pose, then the randomised render's pose and FoV
    cam = randomised.camera()

    @jax.jit
    def by_hand(key):
        k_tunnel, k_pose, k_noise = jax.random.split(key, 3)
        t = jax.random.randint(k_tunnel, (), 0, tunnels.size)
        line = jax.tree.map(lambda x: x[t], tunnels.line)
        scene = jax.tree.map(lambda x: x[t], tunnels.scene)
        qpos = random_pose_in(line, k_pose, randomised.max_yaw, randomised.margin)
        _, _, q_used, fov = render_randomised(scene, cam, Randomisation(), qpos, k_noise)
        return (qpos, q_used, fov, *farthest_visible_x_in(line, scene, cam, q_used, fov=fov))

    qpos, q_used, fov, x, ok = by_hand(key)
    assert float(jnp.abs(fov - cam.fov)) > 0 and not np.allclose(q_used, qpos)
    assert bool(b["truth_ok"]) == bool(ok)
    if bool(ok):
        assert float(b["truth"]) == pytest.approx(float(x) / randomised.width, abs=1e-5)


# the left bend is the right one mirrored (tests/sim/test_mirror.py): slow
@pytest.mark.parametrize("s,side", [(9.0, "right"),
                                    pytest.param(21.0, "left", marks=pytest.mark.slow)])
def test_labels_i_and_ii_agree_in_sign_on_clear_bends(s, side):
    """mjolkudd turns right after ~10 m and left after ~22 m (see test_sim's bend test):
    a MAV on the centreline just before a bend, facing along the tunnel."""
    from jaxheading.sim.camera import render
    from jaxheading.sim.truth import farthest_visible_x
    from jaxheading.sim.tunnel import PRESETS
    from jaxheading.sim.world import initial_data, make_world

    world = make_world(PRESETS["mjolkudd"])
    meta = world.meta
    i = int(np.argmin(np.abs(meta.s - s)))
    yaw = math.atan2(meta.tangent[i, 1], meta.tangent[i, 0])
    d = initial_data(world, jnp.asarray(meta.centre[i] + [0.0, 0.0, 1.0]), yaw)
    camera = DataSettings(width=160, height=120).camera()
    image, _ = render(world, camera, d, d.qpos, jax.random.key(0))
    label = float(paper_label(image))
    truth_x, ok = farthest_visible_x(world, camera, d, d.qpos)
    truth = float(truth_x) / camera.width
    assert bool(ok)
    want = 1.0 if side == "right" else -1.0
    assert np.sign(label - 0.5) == np.sign(truth - 0.5) == want, (label, truth)


def test_train_cli_then_estimate_and_fly_with_the_weights(tmp_path):
    """A tiny run end to end: weights, bundle, curves; then `estimate cnn` and `fly`."""
    import imageio.v3 as iio

    from jaxheading.runtime import HeadingRuntime, read_bundle

    out = tmp_path / "cnn"
    env = {**os.environ, "JAX_PLATFORMS": "cpu"}
    cli = [sys.executable, "-m", "jaxheading.app.cli"]
    subprocess.run(cli + ["train-cnn", "--epochs", "2", "--steps", "2", "--batch", "8",
                          "--images", "24", "--eval-images", "8", "--tunnels", "2",
                          "--test-tunnels", "1", "--render", "64x48", "--widths", "4,8",
                          "--dense", "8", "--out", str(out)], check=True, env=env,
                   timeout=600, capture_output=True)
    for name in ("weights.npz", "arch.json", "curves.png", "history.csv", "summary.json"):
        assert (out / name).exists(), name
    summary = json.loads((out / "summary.json").read_text())
    assert summary["final"]["epoch"] == 2 and math.isfinite(summary["final"]["test_mape"])
    bundle = read_bundle(out / "bundle")
    assert bundle.method == "cnn" and bundle.estimator["arch"]["widths"] == [4, 8]
    # the three ways to load the network give the same one; the NumPy runtime agrees
    frame = _frames(1)[0][0]
    outs = [float(jh.cnn_heading(jh.CnnParams(), load_model(p), frame).sx_unit)
            for p in (out, out / "weights.npz", out / "bundle")]
    assert outs[0] == outs[1] == outs[2]
    runtime = HeadingRuntime.from_bundle(out / "bundle").step_image(frame)
    assert runtime.sx / 64 == pytest.approx(outs[0], abs=1e-5)
    iio.imwrite(tmp_path / "f.png", frame)
    est = subprocess.run(cli + ["estimate", "cnn", str(tmp_path / "f.png"), "--json",
                                "--weights", str(out / "bundle")], check=True, env=env,
                         capture_output=True, text=True, timeout=300)
    assert json.loads(est.stdout.splitlines()[-1])["sx"] == pytest.approx(outs[0], abs=1e-5)
    fly = subprocess.run(cli + ["fly", "--method", "cnn", "--weights", str(out), "--drones",
                                "2", "--duration", "1", "--tunnel", "straight", "--json"],
                         check=True, env=env, capture_output=True, text=True, timeout=600)
    assert "success_rate" in json.loads(fly.stdout.splitlines()[-1])


def test_cnn_method_needs_weights_and_resume_refuses_other_settings(tmp_path):
    from jaxheading.sim.rollout import FlightConfig

    with pytest.raises(ValueError, match="needs a trained network"):
        FlightConfig(method="cnn")
    (tmp_path / "settings.json").write_text(json.dumps({"epochs": 1, "batch": 999}))
    with pytest.raises(ValueError, match="other settings"):
        cnn_train.train(cnn_train.TrainSettings(arch=TINY), tmp_path)
    with pytest.raises(ValueError, match="overlap"):
        cnn_train.TrainSettings(train_seeds=(1, 2), test_seeds=(2,))
    with pytest.raises(ValueError, match="fewer than one batch"):
        cnn_train.TrainSettings(images=10, batch=32)


def test_shards_round_trip_and_real_images_are_labelled_by_method_a(tmp_path, tunnels):
    import imageio.v3 as iio

    from jaxheading.train.cnn_data import generate, label_folder, load_shards, save_shards

    data = generate(tunnels, SMALL_DATA, jax.random.key(5), 5, chunk=5)
    save_shards(tmp_path / "shards", data, shard=2)
    assert len(list((tmp_path / "shards").glob("shard_*.npz"))) == 3
    back = load_shards(tmp_path / "shards")
    for f in data:
        np.testing.assert_array_equal(back[f], data[f])
    assert np.all((data["pursuit"] >= 0) & (data["pursuit"] <= 1))
    # a shard written before the pursuit target existed loads, its pursuit NaN
    (tmp_path / "old").mkdir()
    np.savez(tmp_path / "old" / "shard_00000.npz",
             **{f: data[f] for f in ("x", "label", "truth", "truth_ok")})
    old = load_shards(tmp_path / "old")
    assert np.isnan(old["pursuit"]).all() and len(old["pursuit"]) == 5
    frames, _ = _frames(2)
    for i, frame in enumerate(frames):
        iio.imwrite(tmp_path / f"real_{i}.png", frame)
    real = label_folder(tmp_path)
    assert real["x"].shape == (2, 128, 128, 1) and not real["truth_ok"].any()
    for frame, label in zip(frames, real["label"], strict=True):
        assert float(label) == pytest.approx(float(paper_label(jnp.asarray(frame))), abs=1e-6)


@pytest.mark.parametrize("shape", [(2, 6, 8, 3), (1, 7, 5, 2)])
def test_max_pool_equals_block_reduce_and_its_gradient_the_windowed_pool(shape):
    from skimage.measure import block_reduce

    from jaxheading.cnn import max_pool
    x = jax.random.normal(jax.random.key(0), shape)  # no ties: one subgradient
    b, h, w, c = shape
    ref = block_reduce(np.asarray(x)[:, : h // 2 * 2, : w // 2 * 2], (1, 2, 2, 1), np.max)
    np.testing.assert_array_equal(max_pool(x), ref)
    np.testing.assert_array_equal(max_pool(x), nnx.max_pool(x, (2, 2), strides=(2, 2)))
    weights = jax.random.normal(jax.random.key(1), (b, h // 2, w // 2, c))
    ours = jax.grad(lambda x: (max_pool(x) * weights).sum())(x)
    windowed = jax.grad(lambda x: (nnx.max_pool(x, (2, 2), strides=(2, 2)) * weights).sum())(x)
    np.testing.assert_array_equal(ours, windowed)
    # and the train step's gradient holds no select_and_scatter (slow on GPUs)
    model = HeadingCNN(TINY, rngs=nnx.Rngs(0))
    graphdef, params = nnx.split(model)
    grad = jax.grad(lambda p: nnx.merge(graphdef, p)(jnp.zeros((2, 128, 128, 1))).sum())
    assert "select_and_scatter" not in str(jax.make_jaxpr(grad)(params))


@pytest.mark.parametrize("dtype", [None, jnp.bfloat16])
@pytest.mark.parametrize("cin", [1, 3])
def test_conv_valid_equals_flax_and_scipy(dtype, cin):
    """The one-channel patch matmul (and the flax path beside it) against nnx.Conv and
    scipy's correlate, values and weight gradients, in float32 and in bfloat16."""
    from scipy.signal import correlate

    from jaxheading.cnn import conv_valid
    conv = nnx.Conv(cin, 4, (3, 3), padding="VALID", dtype=dtype, rngs=nnx.Rngs(2))
    conv.bias[...] = jax.random.normal(jax.random.key(3), (4,))
    x = jax.random.uniform(jax.random.key(4), (2, 9, 7, cin))
    ours, flax = conv_valid(conv, x), conv(x)
    assert ours.dtype == flax.dtype == (dtype or jnp.float32)
    tol = dict(rtol=1e-2, atol=1e-2) if dtype else dict(rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(np.asarray(ours, np.float32), np.asarray(flax, np.float32),
                               **tol)
    k, bias = np.asarray(conv.kernel[...], np.float64), np.asarray(conv.bias[...], np.float64)
    ref = np.stack([[sum(correlate(np.asarray(x[n, ..., c], np.float64), k[..., c, f],
                                   mode="valid") for c in range(cin)) + bias[f]
                     for f in range(4)] for n in range(2)]).transpose(0, 2, 3, 1)
    np.testing.assert_allclose(np.asarray(ours, np.float32), ref, **tol)
    graphdef, params = nnx.split(conv)
    grads = [jax.grad(lambda p, f=f: (f(nnx.merge(graphdef, p), x).astype(jnp.float32)
                                      ** 2).sum())(params)
             for f in (conv_valid, lambda c, x: c(x))]
    for a, b in zip(jax.tree.leaves(grads[0]), jax.tree.leaves(grads[1]), strict=True):
        np.testing.assert_allclose(np.asarray(a, np.float32), np.asarray(b, np.float32),
                                   rtol=5e-2 if dtype else 1e-4, atol=5e-2 if dtype else 1e-4)


def test_pool_then_relu_equals_the_papers_relu_then_pool_values_and_gradient():
    """`conv_block` pools before the ReLU: the same outputs and weight gradients as ReLU
    then pool, with a third of the pre-activations negative and windows that are all."""
    from jaxheading.cnn import conv_block, conv_valid, max_pool
    conv = nnx.Conv(1, 8, (3, 3), padding="VALID", rngs=nnx.Rngs(5))
    conv.bias[...] = jnp.linspace(-0.6, 0.2, 8)
    x = jax.random.uniform(jax.random.key(6), (3, 21, 17, 1))
    papers = lambda c, x: max_pool(nnx.relu(conv_valid(c, x)))
    pre = conv_valid(conv, x)
    assert 0.2 < float((pre < 0).mean()) < 0.8
    np.testing.assert_array_equal(conv_block(conv, x), papers(conv, x))
    graphdef, params = nnx.split(conv)
    weights = jax.random.normal(jax.random.key(7), papers(conv, x).shape)
    grads = [jax.grad(lambda p, f=f: (f(nnx.merge(graphdef, p), x) * weights).sum())(params)
             for f in (conv_block, papers)]
    for a, b in zip(jax.tree.leaves(grads[0]), jax.tree.leaves(grads[1]), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-6)
    # odd output sides (19 x 15): conv_block crops its input, and the input's gradient
    # (what the layer below receives) stays the same, zero on the cropped row and column
    assert pre.shape[1] % 2 and pre.shape[2] % 2
    dx = [jax.grad(lambda x, f=f: (f(conv, x) * weights).sum())(x) for f in (conv_block, papers)]
    np.testing.assert_allclose(dx[0], dx[1], rtol=1e-6, atol=1e-6)
    assert not dx[1][:, -1].any() and not dx[1][:, :, -1].any()
