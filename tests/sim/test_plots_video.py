"""sim.plots, sim.video, sim.frames: flight figures and videos, read back with imageio;
sim.metrics: metric summaries."""

import dataclasses
import math

import imageio.v3 as iio
import jax
import numpy as np
import pytest

from jaxheading.params import default_params
from jaxheading.sim import metrics as sim_metrics
from jaxheading.sim import plots, video
from jaxheading.sim.camera import CameraParams
from jaxheading.sim.frames import lidar_line_x
from jaxheading.sim.rollout import FlightConfig, Metrics, Trace, fly_chunked, timing
from jaxheading.sim.tunnel import TunnelSpec
from jaxheading.sim.world import make_world

SMALL = CameraParams(width=64, height=48)
N_DRONES = 3


@pytest.fixture(scope="module")
def world():
    return make_world(TunnelSpec(length=8.0, s_amplitude=0.5, s_wavelength=16.0))


@pytest.fixture(scope="module")
def flight(world):
    """Lidar flights with the estimator's sign flipped: drones turn into a wall and crash."""
    config = FlightConfig(method="lidar", duration=5.0, trace=True, yaw_sign=-1.0,
                          camera=SMALL)
    keys = jax.random.split(jax.random.PRNGKey(0), N_DRONES)
    metrics, trace = fly_chunked(world, config, default_params("lidar"), keys, chunk_s=10.0)
    assert np.any(metrics.crashed), "these tests need at least one crash"
    return config, metrics, trace


def _red(img):
    r, g, b = (img[..., i].astype(int) for i in range(3))
    return (r > 150) & (g < 90) & (b < 90)


def _green(img):
    r, g, b = (img[..., i].astype(int) for i in range(3))
    return (g > 120) & (r < 90) & (b < 90)


def _read_png(path):
    assert path.exists() and path.stat().st_size > 1000
    img = iio.imread(path)
    assert img.ndim == 3 and img.shape[2] in (3, 4) and img.dtype == np.uint8
    return img[..., :3]


# ---------------------------------------------------------------- metrics


def test_per_drone_and_aggregate_match_numpy(flight):
    _, metrics, _ = flight
    rows = sim_metrics.per_drone(metrics)
    names = [f.name for f in dataclasses.fields(Metrics)]
    assert len(rows) == N_DRONES and all(list(r) == names for r in rows)
    for r in rows:
        assert all(type(r[k]) is bool for k in ("crashed", "reached_end", "success"))
        assert all(type(v) is float for k, v in r.items() if k not in
                   ("crashed", "reached_end", "success"))
    col = lambda k: np.array([r[k] for r in rows], np.float64)
    agg = sim_metrics.aggregate(metrics)
    expected = {
        "success_rate": col("success").mean(), "crash_rate": col("crashed").mean(),
        "mean_progress": col("progress").mean(),
        "mean_progress_frac": col("progress_frac").mean(),
        "rms_lateral": col("rms_lateral").mean(), "rms_yaw_rate": col("rms_yaw_rate").mean(),
        "sign_flips_per_s": col("sign_flips_per_s").mean(),
        "min_clearance": col("min_clearance").min(), "mean_time": col("time").mean(),
    }
    assert set(agg) == set(expected)
    for k, v in expected.items():
        assert type(agg[k]) is float
        assert agg[k] == pytest.approx(v, rel=1e-6), k
    assert agg["crash_rate"] > 0


# ---------------------------------------------------------------- figures


def test_topdown_draws_crashes_red_and_successes_green(world, flight, tmp_path):
    _, metrics, trace = flight
    img = _read_png(plots.save_topdown(tmp_path / "top.png", world, trace, metrics))
    h, w = img.shape[:2]
    assert w > h > 200  # the tunnel runs along x, equal aspect
    assert _red(img).sum() > 30
    # The same paths, all declared successes: no red left anywhere, green appears.
    n = len(metrics.crashed)
    good = metrics.replace(crashed=np.zeros(n, bool), success=np.ones(n, bool),
                           reached_end=np.ones(n, bool))
    img = _read_png(plots.save_topdown(tmp_path / "good.png", world, trace, good))
    assert _red(img).sum() == 0 and _green(img).sum() > 30


def test_yaw_rate_plot(flight, tmp_path):
    _, _, trace = flight
    img = _read_png(plots.save_yaw_rates(tmp_path / "yaw.png", trace, 0.1, "lidar"))
    h, w = img.shape[:2]
    assert w > h > 200


@pytest.mark.parametrize("method", ["contour", "depth"])
def test_camera_strip(world, flight, method, tmp_path):
    # The lidar flight's poses serve the camera methods too: the strip re-renders them.
    config, _, trace = flight
    config = config.replace(method=method)
    gains = default_params(method)
    if method == "depth":  # gains as fly() holds them: one per drone
        gains = jax.tree.map(lambda g: np.full(N_DRONES, g, np.float32), gains)
    img = _read_png(plots.save_camera_strip(tmp_path / "strip.png", world, config, gains,
                                             trace, drone=1, n_frames=6))
    h, w = img.shape[:2]
    assert w > h > 200
    assert _red(img).sum() > 30  # the estimator's marks


def _one_pose_trace(world, s, yaw_offset):
    """A one-tick, one-drone trace on the centreline at arc length s, yawed off the tangent."""
    meta = world.meta
    i = int(np.argmin(np.abs(meta.s - s)))
    yaw = math.atan2(meta.tangent[i, 1], meta.tangent[i, 0]) + yaw_offset
    values = dict(
        pos=(meta.centre[i] + [0.0, 0.0, 1.0])[None, None],
        quat=np.array([[[math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]]]),
        yaw=np.array([[yaw]]), alive=np.ones((1, 1), bool),
    )
    return Trace(**{f.name: np.asarray(values.get(f.name, np.zeros((1, 1))), np.float32)
                    if f.name != "alive" else values["alive"]
                    for f in dataclasses.fields(Trace)})


@pytest.mark.parametrize("yaw_offset", [0.4, -0.4])
def test_lidar_strip_line_points_to_the_open_side(world, flight, yaw_offset, tmp_path):
    # Nose turned left of the tunnel axis (+yaw) -> the tunnel opens to the right of the
    # image -> d_sum has a negative (rightward) heading -> the red line right of centre.
    config, _, _ = flight
    trace = _one_pose_trace(world, 1.5, yaw_offset)
    img = _read_png(plots.save_camera_strip(tmp_path / "lidar.png", world, config,
                                             default_params("lidar"), trace, n_frames=1))
    cols = np.nonzero(_red(img))[1]
    assert cols.size > 50  # a vertical line over the frame's height
    # The frame is centred in the figure; 4 % of the figure is ~3 px of the 64 px image.
    centre, margin = img.shape[1] / 2, 0.04 * img.shape[1]
    if yaw_offset > 0:
        assert cols.min() > centre + margin
    else:
        assert cols.max() < centre - margin


def test_lidar_line_projection():
    fov = math.radians(75.0)
    assert lidar_line_x(0.0, 64, fov) == pytest.approx(32.0)
    f = 32 / math.tan(fov / 2)
    assert lidar_line_x(-0.2, 64, fov) == pytest.approx(32 + f * math.tan(0.2))
    assert lidar_line_x(1.2, 64, fov) == 0.0  # outside the field of view: clipped
    assert lidar_line_x(-2.5, 64, fov) == 64.0  # behind, to the right


# ---------------------------------------------------------------- video


@pytest.mark.filterwarnings("ignore:os.fork:RuntimeWarning")  # imageio reads via ffmpeg
def test_video_has_one_frame_per_alive_tick(world, flight, tmp_path):
    config, _, trace = flight
    config = config.replace(method="contour")
    calls = []
    path = video.write_video(tmp_path / "v.mp4", world, config, default_params("contour"), trace,
                              drone=0, progress=calls.append)
    assert path.exists() and path.stat().st_size > 1000
    n_alive = int(np.asarray(trace.alive[0]).sum())
    frames = iio.imread(path, index=None)
    assert frames.shape[0] == n_alive == sum(calls)
    h, w = frames.shape[1:3]
    assert h % 2 == 0 and w % 2 == 0 and w > h >= 2 * SMALL.height
    assert _red(frames[n_alive // 2]).sum() > 30  # the estimator's overlay survives H.264
    tick_dt = timing(world, config)[3]
    assert iio.immeta(path)["fps"] == pytest.approx(1.0 / tick_dt)
