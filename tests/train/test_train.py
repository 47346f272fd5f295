"""Tuning (train/): search space, cost, resumable and sharded sweeps, CMA-ES, gradients.

Everything flies one tiny world (a 6 m tunnel, 2 m wide, with a gentle bend) for 3 s, so
the JAX compiles dominate the run time. To keep them few:

- every `BatchRunner` that `train.sweep` and `train.cmaes` build is taken from one cache
  (`runners`), so the sweep tests, the single-device half of the sharding test and CMA-ES
  share one compiled runner of 32 episodes;
- `evaluate` and `value_and_grad(smooth_loss)` are jitted once with the `FlightConfig` as
  a traced argument: configs that differ only in non-static fields (initial spread, lidar
  noise, yaw sign) reuse the same executable. `remat=True` in the base config makes its
  static fields those of `train.grad.grad_config`, so the gradient path is one compile
  too (remat changes nothing in a forward pass).
"""

import dataclasses
import json
import math
import os
import re
import shutil
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxheading as jh
import jaxheading.train.cmaes
import jaxheading.train.sweep
from jaxheading.params import default_params
from jaxheading.sim.lidar import LidarSensor
from jaxheading.sim.rollout import FlightConfig, Metrics
from jaxheading.sim.tunnel import TunnelSpec
from jaxheading.sim.world import make_world
from jaxheading.train.batch import BatchRunner
from jaxheading.train.cmaes import CmaesSettings, run_cmaes
from jaxheading.train.cnn_data import DataSettings
from jaxheading.train.cnn_train import TrainSettings
from jaxheading.train.cost import CostWeights, evaluate, hard_cost, smooth_cost
from jaxheading.train.files import sealed, unseal
from jaxheading.train.grad import GradSettings, grad_config, run_grad, smooth_loss
from jaxheading.train.space import axes, decode, encode, grid_points
from jaxheading.train.sweep import (
    SweepSettings,
    episode_keys,
    missing_chunks,
    run_sweep,
    sweep_table,
)

# A 2 m wide tunnel with one bend: wide enough for the paper's gains, narrow enough that
# weak turning (theta_geom near its upper bound, a 0.1 rad/s rate limit) from the wider
# initial spread below hits a wall on some episodes (checked in the CMA-ES test).
SPEC = dict(length=6.0, width=2.0, s_amplitude=0.5, s_wavelength=12.0)
BASE = dict(method="lidar", duration=3.0, remat=True)
PARAMS = jh.LidarParams(median_window=1)  # the raw scan: the tiny tunnel needs no filter
CONFIG = FlightConfig(**BASE, max_yaw=1.2, max_offset=0.3)
SMOOTH = FlightConfig(**BASE, lidar=LidarSensor(noise=0.0, dropout=0.0))  # for the FD check
# 12 cells x 3 episodes = 36 items: a full chunk of 32 and a padded one of 4; cell 10 is
# split across the two chunks. 32 = the CMA-ES population x episodes: one runner for both.
SETTINGS = SweepSettings(method="lidar", tunnel="tiny", cells=(3, 4), episodes=3, seed=0,
                         chunk=32, duration=CONFIG.duration, estimator={"median_window": 1})
EPISODES = 32  # every `evaluate` below flies (3 candidates, 32 episodes): one compile
BAD = (0.97, 0.03)  # unit coords: theta_geom ~3.7 rad, max_yaw_rate ~0.11 rad/s
CRASH_ONLY = CostWeights(crash=1.0, progress=0.0, lateral=0.0, oscillation=0.0)


@pytest.fixture(scope="module")
def world():
    return make_world(TunnelSpec(**SPEC))


class SharedRunners:
    """Stands in for `BatchRunner` in train.sweep / train.cmaes: one runner per
    (world, config, size, devices), so tests share compiles and can inspect the runner."""

    def __init__(self):
        self.cache = {}
        self.requests = 0

    @staticmethod
    def key(world, config, size, devices=None):
        return id(world), config, size, tuple(devices or jax.devices())

    def __call__(self, world, config, size, devices=None, what="episodes per batch",
                 tunnels=None):
        self.requests += 1
        key = self.key(world, config, size, devices)
        if key not in self.cache:
            assert tunnels is None  # these tests fly one tunnel
            self.cache[key] = BatchRunner(world, config, size, devices, what)
        return self.cache[key]


@pytest.fixture(scope="module")
def runners():
    shared = SharedRunners()
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(jaxheading.train.sweep, "BatchRunner", shared)
        mp.setattr(jaxheading.train.cmaes, "BatchRunner", shared)
        yield shared


@pytest.fixture(scope="module")
def evaluate_jit():
    return jax.jit(evaluate, static_argnames="smooth")


@pytest.fixture(scope="module")
def loss_and_grad(world):
    return jax.jit(jax.value_and_grad(
        lambda u, keys, config: smooth_loss(world, config, PARAMS, u, keys)))


@pytest.fixture(scope="module")
def reference_sweep(world, runners, tmp_path_factory):
    """The uninterrupted sweep on one device."""
    out = tmp_path_factory.mktemp("sweep_ref")
    assert run_sweep(world, CONFIG, SETTINGS, out, devices=jax.devices()[:1]) == 2
    return out


def _chunk_files(out):
    return {p.name: p.read_bytes() for p in sorted((out / "chunks").iterdir())}


def _unit(*points):
    return jnp.asarray(np.array(points, np.float32))


# ---------------------------------------------------------------- space


@pytest.mark.parametrize("method", ["lidar", "depth", "contour"])
def test_unit_coordinates_round_trip_and_clip(method):
    u = jax.random.uniform(jax.random.key(0), (64, 2))
    paper = default_params(method)
    np.testing.assert_allclose(encode(decode(paper, u)), u, atol=1e-6)
    (a0, a1) = axes(method)
    out = decode(paper, _unit((-0.5, 1.5), (2.0, -3.0)))  # outside: clipped to the bounds
    np.testing.assert_allclose(getattr(out, a0.name), [a0.search.low, a0.search.high],
                               rtol=1e-6)
    np.testing.assert_allclose(getattr(out, a1.name), [a1.search.high, a1.search.low],
                               rtol=1e-6)
    # the paper's own settings are inside the search space ...
    for axis in (a0, a1):
        assert axis.search.low < getattr(paper, axis.name) < axis.search.high
    # ... and the settings a search does not vary keep the base's values, batched alike
    point = decode(paper, _unit((0.2, 0.7), (0.1, 0.1)))
    gains = {a0.name, a1.name}
    for field in dataclasses.fields(paper):
        if field.name in gains or field.metadata.get("static"):
            continue
        for got, want in zip(jax.tree.leaves(getattr(point, field.name)),
                             jax.tree.leaves(getattr(paper, field.name)), strict=True):
            np.testing.assert_allclose(got, [want, want], rtol=1e-7, err_msg=field.name)


def test_unknown_method_has_no_space():
    with pytest.raises(ValueError, match="unknown method 'sonar'"):
        axes("sonar")
    assert [a.name for a in axes("cnn")] == ["beta", "max_yaw_rate"]
    assert [a.name for a in axes("lidar")] == ["theta_geom", "max_yaw_rate"]


def test_grid_points_are_cell_centres_axis_0_slowest():
    p = grid_points(3, 4)
    assert p.shape == (12, 2) and p.dtype == np.float32
    np.testing.assert_allclose(p[:4, 0], 1 / 6)  # first axis constant over a row of 4
    np.testing.assert_allclose(p[:4, 1], [1 / 8, 3 / 8, 5 / 8, 7 / 8])
    np.testing.assert_allclose(np.unique(p[:, 0]), [1 / 6, 3 / 6, 5 / 6], rtol=1e-6)
    assert len({tuple(x) for x in p}) == 12


# ---------------------------------------------------------------- cost


def _metrics(crashed, progress_frac, **overrides):
    fields = dict(
        crashed=crashed, reached_end=not crashed and progress_frac >= 1.0,
        success=not crashed and progress_frac >= 1.0, progress=4.0 * progress_frac,
        progress_frac=progress_frac, time=3.0, rms_lateral=0.2, min_clearance=0.5,
        rms_yaw_rate=0.3, sign_flips_per_s=0.4, rms_heading_error=0.1, soft_wall=0.05,
        smooth_progress=progress_frac, smooth_lateral=0.2, smooth_oscillation=0.05)
    fields.update(overrides)
    return Metrics(**{k: jnp.asarray(v, jnp.float32) for k, v in fields.items()})


def test_a_crash_costs_more_than_a_success():
    ok = _metrics(False, 1.0)
    # even with no lateral offset and no oscillation, a crash 60 % of the way costs more
    crash = _metrics(True, 0.6, rms_lateral=0.0, sign_flips_per_s=0.0)
    assert float(hard_cost(crash)) > float(hard_cost(ok))
    # the weights select the terms
    assert float(hard_cost(crash, CRASH_ONLY)) == 1.0 and float(hard_cost(ok, CRASH_ONLY)) == 0
    for m in (ok, crash):
        s = smooth_cost(m, horizon=3.0, tick_dt=0.1)
        assert np.isfinite(float(s)) and float(s) > 0


def test_evaluate_scores_each_candidate_on_common_episodes(world, evaluate_jit):
    keys = episode_keys(3, EPISODES)
    cost = evaluate_jit(world, CONFIG, decode(PARAMS, _unit((0.4, 0.6), (0.4, 0.6), BAD)),
                        keys)
    assert cost.shape == (3,)
    assert np.all(np.isfinite(cost))
    assert float(cost[0]) == float(cost[1])  # same gains, same episodes: the same cost
    assert float(cost[0]) != float(cost[2])


# ---------------------------------------------------------------- sweep


def test_interrupted_sweep_resumes_to_the_uninterrupted_result(world, runners,
                                                              reference_sweep, tmp_path):
    out = tmp_path / "a"
    one_device = jax.devices()[:1]
    assert run_sweep(world, CONFIG, SETTINGS, out, max_chunks=1, devices=one_device) == 1
    assert list(_chunk_files(out)) == ["chunk_00000.csv"]
    with pytest.raises(ValueError, match=r"1 chunks are missing .*\(first 1\)"):
        sweep_table(out, SETTINGS)  # a report only from the whole sweep
    # a kill during the next chunk's write leaves its temporary file half written, and a
    # chunk file cut short (a full disk, a copy interrupted) must not count as finished
    stray = out / "chunks" / ".chunk_00001.csv.0badf00d.tmp"
    stray.write_text("cell,episode,theta_geom\n10,2,0.")
    whole = (reference_sweep / "chunks" / "chunk_00001.csv").read_text()
    (out / "chunks" / "chunk_00001.csv").write_text(whole[: len(whole) // 2])
    assert missing_chunks(out, SETTINGS) == [1]  # only whole chunks count
    seen = []
    assert run_sweep(world, CONFIG, SETTINGS, out, progress=seen.append,
                     devices=one_device) == 1
    assert seen == [32, 4]  # the chunk on disk is reported too
    assert run_sweep(world, CONFIG, SETTINGS, out, devices=one_device) == 0  # all done
    stray.unlink()  # ignored throughout: never read as a chunk
    assert _chunk_files(out) == _chunk_files(reference_sweep)
    # a chunk of another sweep (another tunnel, the same file names) is never mixed in
    other = dataclasses.replace(SETTINGS, tunnel_spec={"length": 7.0})
    assert missing_chunks(out, other) == [0, 1]
    table = sweep_table(out, SETTINGS)
    assert table == sweep_table(reference_sweep, SETTINGS)  # exactly: the same floats
    assert [r["episodes"] for r in table] == [3] * 12
    meta = (out / "sweep.json").read_text()
    for change in (dict(episodes=4), dict(seed=1), dict(chunk=8)):
        with pytest.raises(ValueError, match="different sweep"):
            run_sweep(world, CONFIG, dataclasses.replace(SETTINGS, **change), out)
    assert (out / "sweep.json").read_text() == meta  # refused before touching anything
    assert _chunk_files(out) == _chunk_files(reference_sweep)
    # every sweep above flew on one runner, compiled once
    assert runners.cache[runners.key(world, CONFIG, 32, one_device)].traces == 1


def test_a_chunk_that_is_not_its_own_items_is_flown_again(reference_sweep, tmp_path):
    out = tmp_path / "moved"
    shutil.copytree(reference_sweep, out)
    chunks = out / "chunks"
    assert missing_chunks(out, SETTINGS) == []
    # chunk 0 copied onto chunk 1: sealed for this sweep, but another index's rows
    shutil.copy(chunks / "chunk_00000.csv", chunks / "chunk_00001.csv")
    assert missing_chunks(out, SETTINGS) == [1]
    with pytest.raises(ValueError, match="missing or not whole"):
        sweep_table(out, SETTINGS)
    # sealed for index 1 (as a forged or buggy writer would) yet holding chunk 0's rows
    body = unseal((reference_sweep / "chunks" / "chunk_00000.csv").read_text(),
                  f"{SETTINGS.identity}/0")
    (chunks / "chunk_00001.csv").write_text(sealed(body, f"{SETTINGS.identity}/1"))
    assert missing_chunks(out, SETTINGS) == [1]
    # the right rows, in order, but the seal of another index: refused as well
    body = unseal((reference_sweep / "chunks" / "chunk_00001.csv").read_text(),
                  f"{SETTINGS.identity}/1")
    (chunks / "chunk_00001.csv").write_text(sealed(body, f"{SETTINGS.identity}/0"))
    assert missing_chunks(out, SETTINGS) == [1]
    shutil.copy(reference_sweep / "chunks" / "chunk_00001.csv", chunks / "chunk_00001.csv")
    assert sweep_table(out, SETTINGS) == sweep_table(reference_sweep, SETTINGS)


_TINY_ARCH = jh.cnn.Architecture(widths=(2,), dense=4)
BAD_SETTINGS = [
    (CmaesSettings, dict(method="lidar", sigma=math.nan), "sigma must be"),
    (CmaesSettings, dict(method="lidar", population=0), "population must be"),
    (CmaesSettings, dict(method="lidar", population=4096, episodes=4096), "per generation"),
    (CmaesSettings, dict(method="nope"), "nope"),
    (GradSettings, dict(method="lidar", steps=0), "steps must be"),
    (GradSettings, dict(method="lidar", horizon=math.inf), "horizon must be"),
    (GradSettings, dict(method="lidar", fresh_episodes="no"), "fresh_episodes must be"),
    (SweepSettings, dict(method="lidar", tunnel="t", chunk=-1), "chunk must be"),
    (SweepSettings, dict(method="lidar", tunnel="t", chunk=0), "chunk must be"),
    (SweepSettings, dict(method="lidar", tunnel="t", cells=(0, 3)), "cells must be"),
    (SweepSettings, dict(method="lidar", tunnel="t", estimator=[1]), "estimator must be"),
    (SweepSettings, dict(method="lidar", tunnel="t", duration=math.nan), "duration must be"),
    (TrainSettings, dict(epochs=math.inf), "epochs must be"),
    (TrainSettings, dict(epochs=1.5), "epochs must be"),
    (TrainSettings, dict(images=math.nan), "images must be"),
    (TrainSettings, dict(mirror="no"), "mirror must be"),
    (TrainSettings, dict(seed=-1), "seed must be"),
    (TrainSettings, dict(train_seeds=()), "train_seeds must be"),
    (TrainSettings, dict(test_seeds=(900, -3)), "test_seeds: a seed must be"),
    (TrainSettings, dict(batch=10**9), "batch must be"),
    # a typo'd setting was dropped without a word, and the default flown
    (SweepSettings, dict(method="lidar", tunnel="t", estimator={"theta_gem": 1.0}),
     "method lidar has no setting 'theta_gem'"),
    (DataSettings, dict(width=0), "width must be"),
    (DataSettings, dict(height=480.0), "height must be"),
    (DataSettings, dict(width=8192, height=8192), "width * height must be at most"),
    (DataSettings, dict(max_yaw=math.nan), "max_yaw must be"),
    (DataSettings, dict(margin=-0.1), "margin must be"),
    (DataSettings, dict(randomise="yes"), "randomise must be"),
]


@pytest.mark.parametrize("cls, fields, message", BAD_SETTINGS,
                         ids=[f"{c.__name__} {f}" for c, f, _ in BAD_SETTINGS])
def test_settings_classes_refuse_what_the_flags_refuse(cls, fields, message):
    with pytest.raises(ValueError, match=re.escape(message)):
        cls(**fields)


def test_settings_classes_and_settings_files_share_one_check():
    from jaxheading.train.tune import SWEEP_DEFAULTS, TUNE_DEFAULTS, check_settings

    for key, value in (("chunk", 0), ("episodes", 5000), ("seed", -1), ("duration", math.inf)):
        with pytest.raises(ValueError) as by_file:
            check_settings({key: value}, SWEEP_DEFAULTS)
        with pytest.raises(ValueError) as by_class:
            SweepSettings(method="lidar", tunnel="t", **{key: value})
        assert str(by_class.value) == str(by_file.value)
    for key, value in (("population", 3), ("episodes", 0)):
        with pytest.raises(ValueError) as by_file:
            check_settings({key: value}, TUNE_DEFAULTS)
        with pytest.raises(ValueError) as by_class:
            CmaesSettings(method="lidar", **{key: value})
        assert str(by_class.value) == str(by_file.value)
    # the train-cnn flags' range is TrainSettings'
    from jaxheading.app.experiments import _limited

    with pytest.raises(Exception, match=r"\[1, 1024\]"):
        _limited("batch")("1025")
    with pytest.raises(ValueError, match=r"batch must be an integer in \[1, 1024\]"):
        TrainSettings(batch=1025)


def test_train_settings_from_dict_reads_to_dict_and_names_bad_fields():
    settings = TrainSettings(epochs=2, arch=_TINY_ARCH, train_seeds=(1, 2), test_seeds=(9,))
    assert TrainSettings.from_dict(json.loads(json.dumps(settings.to_dict()))) == settings
    assert TrainSettings.from_dict({}) == TrainSettings()  # absent fields: the defaults
    with pytest.raises(ValueError, match=r"unknown settings \['epoch'\]"):
        TrainSettings.from_dict({"epoch": 3})
    with pytest.raises(ValueError, match="arch or data"):
        TrainSettings.from_dict({"data": {"wdth": 3}})


_SHARDED = """
import json, sys
import jax
import numpy as np
import jaxheading.train.sweep
from jaxheading.sim.rollout import FlightConfig
from jaxheading.sim.tunnel import TunnelSpec
from jaxheading.sim.world import make_world
from jaxheading.train.batch import BatchRunner
import jaxheading as jh
from jaxheading.train.space import decode, grid_points
from jaxheading.train.sweep import SweepSettings, episode_keys, run_sweep

assert len(jax.devices()) == 8, jax.devices()
made = []
class Recorded(BatchRunner):
    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        made.append(self)
jaxheading.train.sweep.BatchRunner = Recorded
world = make_world(TunnelSpec(**{spec}))
config = FlightConfig(**{config})
settings = SweepSettings(**{settings})
assert run_sweep(world, config, settings, sys.argv[1]) == 2
(runner,) = made
# the jitted rollout's own output (before the runner copies it to the host) is spread
# over all 8 devices, 32 / 8 = 4 episodes on each
sharding = runner.sharding
gains = decode(jh.LidarParams(median_window=1), grid_points(4, 8))
keys = episode_keys(0, 32)
index = jax.device_put(np.zeros(32, np.int32), sharding)
out = runner._run(jax.device_put(gains, sharding), jax.device_put(keys, sharding), index, None)
for leaf in jax.tree.leaves(out):
    assert len(leaf.sharding.device_set) == 8, leaf.sharding
    assert sorted(s.data.shape[0] for s in leaf.addressable_shards) == [4] * 8
print(json.dumps(dict(devices=len(jax.devices()), size=runner.size, traces=runner.traces,
                      spans=len(out.crashed.sharding.device_set))))
"""


def test_sharded_sweep_matches_one_device(reference_sweep, tmp_path):
    code = textwrap.dedent(_SHARDED).format(
        spec=repr(SPEC), config=repr(dict(BASE, max_yaw=CONFIG.max_yaw,
                                          max_offset=CONFIG.max_offset)),
        settings=repr(dataclasses.asdict(SETTINGS)))
    env = dict(os.environ, JAX_PLATFORMS="cpu",
               XLA_FLAGS=(os.environ.get("XLA_FLAGS", "")
                          + " --xla_force_host_platform_device_count=8").strip())
    out = tmp_path / "sharded"
    proc = subprocess.run([sys.executable, "-c", code, str(out)], capture_output=True,
                          text=True, env=env, timeout=600)
    assert proc.returncode == 0, proc.stderr[-4000:]
    info = json.loads(proc.stdout.strip().splitlines()[-1])
    assert info == dict(devices=8, size=32, traces=1, spans=8)

    mine, theirs = sweep_table(reference_sweep, SETTINGS), sweep_table(out, SETTINGS)
    assert [r["cell"] for r in theirs] == [r["cell"] for r in mine]
    for a, b in zip(mine, theirs, strict=True):
        # The same gains and episodes, so the same discrete outcomes ...
        for key in ("theta_geom", "max_yaw_rate", "episodes", "success_rate", "crash_rate"):
            assert a[key] == b[key], key
        # ... but not bitwise the same floats: each device flies a batch of 4 instead of
        # 32, and XLA's CPU code for another batch size may vectorise and associate the
        # float32 sums (360 lidar beams, the physics) differently; the closed loop carries
        # those last-bit differences through 30 sensor ticks. Seen: <= 5e-7 on the cost.
        for key in ("cost", "progress_frac", "rms_lateral", "rms_yaw_rate",
                    "sign_flips_per_s", "min_clearance"):
            np.testing.assert_allclose(b[key], a[key], rtol=1e-5, atol=1e-5, err_msg=key)


# ---------------------------------------------------------------- CMA-ES


def test_cmaes_improves_on_a_bad_start_without_recompiling(world, runners, evaluate_jit):
    keys = episode_keys(7, EPISODES)  # common episodes, none of which CMA-ES flew
    paper = encode(PARAMS)
    start = _unit(BAD)[0]
    # the premise: the bad start crashes often on these episodes, the paper's gains less
    crash = evaluate_jit(world, CONFIG, decode(PARAMS, jnp.stack([start, paper, start])),
                         keys, CRASH_ONLY)
    assert float(crash[0]) >= 0.2 and float(crash[0]) > float(crash[1]), crash

    requests = runners.requests
    settings = CmaesSettings("lidar", population=8, episodes=4, generations=4, sigma=0.4,
                             seed=0)
    best, mean, history = run_cmaes(world, CONFIG, settings, decode(PARAMS, start))
    assert runners.requests == requests + 1  # one runner for the whole search ...
    runner = runners.cache[runners.key(world, CONFIG, 32)]
    assert runner.traces == 1  # ... compiled once, not once per generation
    assert [h["generation"] for h in history] == [0, 1, 2, 3]
    assert history[-1]["rollouts"] == settings.rollouts == 128
    assert best.shape == mean.shape == (2,)
    assert np.all((0 <= best) & (best <= 1)) and np.all((0 <= mean) & (mean <= 1))

    cost = evaluate_jit(world, CONFIG, decode(PARAMS, jnp.stack([start, best, mean])), keys)
    assert float(cost[1]) < float(cost[0]), (cost, best)
    assert float(cost[2]) < float(cost[0]), (cost, mean)


# ---------------------------------------------------------------- gradients


def _central_differences(loss_and_grad, u, keys, config, eps):
    out = []
    for i in range(2):
        e = jnp.zeros(2).at[i].set(eps)
        hi, _ = loss_and_grad(u + e, keys, config)
        lo, _ = loss_and_grad(u - e, keys, config)
        out.append((float(hi) - float(lo)) / (2 * eps))
    return np.array(out)


# a second point of the same check: slow
@pytest.mark.parametrize("point", [(0.3, 0.9), pytest.param((0.4, 0.15), marks=pytest.mark.slow)])
def test_gradient_matches_central_differences(loss_and_grad, point):
    # Noise-free lidar, no median filter, 3 s. At (0.3, 0.9) the rate limit (1.1 rad/s)
    # never binds, so the loss does not depend on it: both derivatives are exactly 0, and
    # the theta_geom one agrees with FD to < 1 %. At (0.4, 0.15) (0.15 rad/s) the limit
    # binds on some ticks: the loss has kinks where a tick enters or leaves the clip, so FD
    # over +-eps is rougher there (seen: 5 % on theta_geom, 0.1 % on the rate limit).
    # Discontinuities exist too (a lidar beam sweeping past the open end's edge jumps from
    # ~5 m to range_max; the nearest-sample arc length in sim.metrics.locate jumps by
    # lateral * curvature * 0.1 m): FD is only meaningful where none falls inside +-eps.
    keys = episode_keys(7, 2)
    u = _unit(point)[0]
    loss, grad = loss_and_grad(u, keys, SMOOTH)
    grad = np.asarray(grad)
    fd = _central_differences(loss_and_grad, u, keys, SMOOTH, eps=3e-3)
    assert np.isfinite(float(loss)) and np.all(np.isfinite(grad))
    norm = np.linalg.norm(fd)
    assert norm > 0.05
    for i in range(2):
        if abs(fd[i]) > 0.2 * norm:  # a component that matters: within 10 %
            assert abs(grad[i] - fd[i]) < 0.1 * abs(fd[i]), (i, grad, fd)
        else:  # a negligible one: small on the scale of the gradient
            assert abs(grad[i] - fd[i]) < 0.1 * norm, (i, grad, fd)
    if point[1] == 0.9:
        assert grad[1] == 0.0 and fd[1] == 0.0
    else:
        assert abs(fd[0]) > 0.2 * norm and abs(fd[1]) > 0.5 * norm  # both are checked


def test_gradient_is_finite_from_starts_that_crash(world, loss_and_grad, evaluate_jit):
    keys = episode_keys(1, 2)
    cases = [(CONFIG, BAD),  # weak turning from a wide spread: one of the two hits a wall
             (CONFIG.replace(yaw_sign=-1.0), (0.3, 0.9))]  # steering at the walls: both do
    for config, point in cases:
        u = _unit(point)[0]
        crashed = evaluate_jit(world, config, decode(PARAMS, jnp.stack([u] * 3)),
                               jnp.concatenate([keys] * (EPISODES // 2)), CRASH_ONLY)
        assert float(crashed[0]) > 0, point  # the premise: these episodes crash
        loss, grad = loss_and_grad(u, keys, config)
        assert np.isfinite(float(loss)), point
        assert np.all(np.isfinite(np.asarray(grad))) and np.any(np.asarray(grad) != 0), grad


@pytest.mark.slow
def test_gradient_is_finite_in_a_cluttered_tunnel():
    clutter = make_world(TunnelSpec(**SPEC, clutter=4))
    assert len(clutter.meta.capsule_radius) == 2 and len(clutter.meta.box_half) == 2
    value_and_grad = jax.jit(jax.value_and_grad(
        lambda u, keys, config: smooth_loss(clutter, config, PARAMS, u, keys)))
    config = CONFIG.replace(start_spread=1.5)  # starts at 1-2.5 m; the clutter (4-6 m) is
    # in the lidar's view all along
    for point in ((0.3, 0.9), (0.3, 0.5), BAD):
        loss, grad = value_and_grad(_unit(point)[0], episode_keys(2, 2), config)
        assert np.isfinite(float(loss)) and np.all(np.isfinite(np.asarray(grad))), point


# the gradient's correctness stays fast (central differences); the descent is slow
@pytest.mark.slow
def test_gradient_descent_improves_on_a_bad_start(world, loss_and_grad):
    settings = GradSettings("lidar", steps=5, episodes=2, horizon=CONFIG.duration,
                            learning_rate=0.2, seed=0)
    path = grad_config(CONFIG, settings, SPEC["length"])
    fixed = [episode_keys(100 + i, 2) for i in range(4)]  # 8 episodes, the same for both

    def loss(u):
        return float(np.mean([loss_and_grad(jnp.asarray(u), k, path)[0] for k in fixed]))

    start = _unit(BAD)[0]
    final, history = run_grad(world, CONFIG, settings, decode(PARAMS, start))
    assert len(history) == settings.steps
    assert all(math.isfinite(h["loss"]) and math.isfinite(h["grad_norm"]) for h in history)
    assert np.all((0 <= final) & (final <= 1))
    assert loss(final) < loss(start), (final, [h["loss"] for h in history])
    # each step records the hard cost of the point it flew; best_iterate returns that point
    from jaxheading.train.grad import best_iterate

    best = min(history, key=lambda h: h["hard_cost"])
    np.testing.assert_array_equal(best_iterate(history), np.float32(best["u"]))
    np.testing.assert_allclose(history[0]["u"], start, atol=1e-5)  # via gains and back


@pytest.mark.slow
@pytest.mark.parametrize("method", ["contour", "depth"])
def test_camera_methods_have_a_finite_surrogate_gradient(method):
    # The real camera estimators are discrete; the soft dark-centroid surrogate carries
    # the gradient (FlightConfig.surrogate, switched on by grad_config for camera methods).
    from jaxheading.sim.camera import CameraParams
    from jaxheading.train.grad import GradSettings, grad_config, smooth_loss

    world = make_world(TunnelSpec(length=8.0, s_amplitude=0.5, s_wavelength=16.0))
    config = FlightConfig(method=method, camera=CameraParams(width=24, height=18))
    config = grad_config(config, GradSettings(method=method, horizon=0.5, episodes=2), 8.0)
    assert config.surrogate
    keys = jax.random.split(jax.random.key(0), 2)
    grad = jax.jit(jax.grad(lambda u: smooth_loss(world, config, method, u, keys)))(
        jnp.array([0.4, 0.5]))
    assert np.all(np.isfinite(np.asarray(grad))) and abs(float(grad[0])) > 0
