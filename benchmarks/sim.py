"""Throughput of the MJX tunnel simulator (drone-steps/s) against batch size, with a C baseline.

    python -m benchmarks.sim                     # physics, lidar, camera loops; CPU defaults
    python -m benchmarks.sim --quick             # a tiny smoke run
    python -m benchmarks.sim --batches 1,8,32 --camera-batches 1,2 --out sim.json

One drone-step = one drone advanced by one 100 Hz physics step (`sim.world.TIMESTEP`).
Rows, all on the tunnel preset `--tunnel` (default 'mjolkudd'), per batch size B:

  physics   MJX: `jax.vmap` over drones of a `lax.scan` of N steps of `mjx.step`, each
            step preceded by `sim.metrics.locate` (for the floor height) and the cascaded
            controller `sim.controller.control` with a constant Command (vx 0.5 m/s,
            vy 0, altitude 1 m, yaw rate 0): the closed loop minus its sensors.
  lidar     MJX: `sim.rollout.fly(world, FlightConfig(method='lidar', duration=T),
            default_params('lidar'), keys)`: 360-beam `mjx.ray` scans at 10 Hz (with noise,
            dropouts and the 5-beam median), `jaxheading.lidar_heading`, the controller
            and the flight metrics.
  contour,  MJX: the same `fly` with method 'contour' / 'depth' and the 160x120 ray-cast
  depth     camera of `sim.camera` at 20 Hz (skipped, with a note, if it cannot be used).

  C         The same physics (and, in the lidar row, the same lidar loop) in MuJoCo C on all
            host cores: `--c-workers` workers (default os.cpu_count()) each own a slice
            of the drones and run its whole episode: per step `sim.metrics.locate`'s
            floor lookup and the controller, ported to NumPy (vectorised over the slice;
            in plain Python floats per drone for slices under `--c-vector-min` drones,
            where NumPy's per-call overhead would dominate), then `mujoco.mj_step` on one
            MjData per drone; every 10 steps a 360-beam `mujoco.mj_multiRay` from the
            lidar pose (geom group `sim.tunnel.WALL_GROUP`, the MAV body excluded), the
            same noise, dropout and 5-beam median, and the paper's sector vector sum.
            Workers are processes by default (`--c-pool process`, spawned: no fork after
            JAX); `--c-pool thread` uses threads, which only scale where MuJoCo's
            bindings release the GIL in mj_step / mj_multiRay. The C lidar row leaves out
            the flight metrics that `fly` also accumulates (cheap next to the ray casts).
            There is no C row for the cameras.

Each start state comes from the drone's PRNG key through `sim.rollout.init_state`, so the
MJX and C drones of a row start identically. Timing follows
benchmarks/estimators.py: MJX functions are compiled for each batch (untimed, reported)
and run once untimed; C pools are started and warmed untimed; every timing repeats the
call until `--min-time` seconds and `--min-reps` calls and reports the median per call,
MJX calls ending in `jax.block_until_ready`. drone-steps/s = B * steps / median.
MJX/C is the ratio of drone-steps/s (> 1: MJX is faster).

Before timing, a check runs MJX and C drones (noise-free lidar) from the same starts
through the closed loop for `--check-duration` s (default 2) and asserts that they reach
the same x within `--check-tol` m; the physics rows also compare final x, drone by drone.
JAX picks its default device (CPU here, the GPU on a GPU machine); the C baseline always
runs on the host CPUs.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib.metadata
import json
import math
import multiprocessing
import os
import sys
import threading
import time
from concurrent.futures import ProcessPoolExecutor, ThreadPoolExecutor

with contextlib.redirect_stdout(sys.stderr):  # mujoco.mjx prints "Failed to import warp"
    import mujoco.mjx  # noqa: F401

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from jax import lax
from mujoco import mjx

from benchmarks._timing import machine, print_machine_header, time_calls
from benchmarks._timing import progress as _progress
from jaxheading.params import default_params
from jaxheading.sim import rollout as _rollout
from jaxheading.sim import world as _world
from jaxheading.sim.controller import Command, ControllerParams, G, control
from jaxheading.sim.lidar import LidarSensor
from jaxheading.sim.metrics import WINDOW, locate, tunnel_arrays
from jaxheading.sim.rollout import FlightConfig, fly
from jaxheading.sim.tunnel import PRESETS, WALL_GROUP, TunnelSpec, tunnel_meta

DEFAULT_BATCHES = {"cpu": "1,16,64,256", "accel": "1,64,256,1024,4096"}
DEFAULT_CAMERA_BATCHES = {"cpu": "1,4", "accel": "1,16,64"}
QUICK_BATCHES = "1,4"
QUICK_CAMERA_BATCHES = "1"
DT = _world.TIMESTEP
CAMERA_SIZE = (160, 120)  # W x H of the camera rows


# --------------------------------------------------------------------------- timing


def bench_jax(fn, args, min_time: float, min_reps: int):
    """jit `fn`, compile for `args` (untimed), warm up once, then time; (timing, output)."""
    t0 = time.perf_counter()
    compiled = jax.jit(fn).lower(*args).compile()
    compile_s = time.perf_counter() - t0
    out = jax.block_until_ready(compiled(*args))  # warm-up run, untimed
    timing = time_calls(lambda: jax.block_until_ready(compiled(*args)), min_time, min_reps)
    timing["compile_s"] = compile_s
    return timing, out


# --------------------------------------------------------------------------- MJX side

def episode_steps(duration: float, sensor_hz: float) -> int:
    """Physics steps of a `fly` episode: whole sensor ticks, as `sim.rollout` counts them."""
    steps_per_tick = max(1, int(round(1.0 / (sensor_hz * DT))))
    return int(math.ceil(duration * sensor_hz)) * steps_per_tick


def start_state(world, config: FlightConfig, key):
    """(MJX data after `mjx.forward`, centreline index) of a drone's start, as `fly` draws it.

    Uses `sim.rollout.init_state` where it exists, else the older inline draw of `rollout`.
    """
    init_state = getattr(_rollout, "init_state", None)
    if init_state is not None:
        state = init_state(world, config, key)
        return state.d, jnp.asarray(state.acc["index"], jnp.int32)
    tunnel = tunnel_arrays(world.meta)
    k_off, k_yaw, _ = jax.random.split(key, 3)
    offset = config.max_offset * jax.random.uniform(k_off, (), minval=-1.0, maxval=1.0)
    yaw_err = config.max_yaw * jax.random.uniform(k_yaw, (), minval=-1.0, maxval=1.0)
    i0 = int(round(config.start_s / float(world.meta.s[1] - world.meta.s[0])))
    start = tunnel.centre[i0] + offset * tunnel.normal[i0] + jnp.array([0, 0, config.altitude])
    heading0 = jnp.arctan2(tunnel.tangent[i0, 1], tunnel.tangent[i0, 0])
    d = mjx.forward(world.mx, _world.initial_data(world, start, heading0 + yaw_err))
    return d, jnp.int32(i0)


def physics_episode(world, config: FlightConfig, n_steps: int, key):
    """One drone, `n_steps` of locate -> control -> mjx.step; returns the final qpos[:7]."""
    tunnel = tunnel_arrays(world.meta)
    d, i0 = start_state(world, config, key)
    f32 = jnp.float32
    cmd = Command(vx=f32(config.vx), vy=f32(0.0), altitude=f32(config.altitude),
                  yaw_rate=f32(0.0))

    def step(carry, _):
        d, index = carry
        index, *_ = locate(tunnel, d.qpos[:3], index)
        ctrl = control(config.controller, d.qpos[:7], d.qvel[:6], tunnel.floor_z[index], cmd)
        return (mjx.step(world.mx, d.replace(ctrl=ctrl)), index), None

    (d, _), _ = lax.scan(step, (d, i0), None, length=n_steps)
    return d.qpos[:7]


def make_keys(seed: int, batch: int):
    return jax.random.split(jax.random.key(seed), batch)


def start_poses_np(world, config: FlightConfig, keys):
    """Start qpos[:7] (B, 7) as float64 NumPy and centreline indices (B,) of `keys`' drones."""
    def one(k):
        d, i0 = start_state(world, config, k)
        return d.qpos[:7], i0

    qpos, i0 = jax.jit(jax.vmap(one))(keys)
    return np.asarray(qpos, np.float64), np.asarray(i0, np.int64)


# --------------------------------------------------------------------------- C side

def quat_to_mat_np(q):
    """(B, 3, 3) rotation matrices of (B, 4) (w, x, y, z) unit quaternions."""
    w, x, y, z = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


def control_np(p: dict, q, v, floor_z, vx_ref, vy_ref, altitude, yaw_rate):
    """`sim.controller.control` in NumPy over a batch: q (B, 7), v (B, 6) -> ctrl (B, 4)."""
    w, x, y, z = q[:, 3], q[:, 4], q[:, 5], q[:, 6]
    roll = np.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = np.arcsin(np.clip(2 * (w * y - z * x), -1.0, 1.0))
    yaw = np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    c, s = np.cos(yaw), np.sin(yaw)
    vx = c * v[:, 0] + s * v[:, 1]
    vy = -s * v[:, 0] + c * v[:, 1]
    ax = np.clip(p["k_vel"] * (vx_ref - vx), -p["accel_max"], p["accel_max"])
    ay = np.clip(p["k_vel"] * (vy_ref - vy), -p["accel_max"], p["accel_max"])
    pitch_ref = np.clip(np.arctan2(ax, G), -p["tilt_max"], p["tilt_max"])
    roll_ref = np.clip(-np.arctan2(ay, G), -p["tilt_max"], p["tilt_max"])
    az = p["k_z"] * (floor_z + altitude - q[:, 2]) - p["d_z"] * v[:, 2]
    tilt = np.maximum(np.cos(roll) * np.cos(pitch), 0.5)
    out = np.empty((q.shape[0], 4))
    out[:, 0] = np.clip(_world.MAV_MASS * (G + az) / tilt, 0.0, _world.THRUST_MAX)
    out[:, 1] = p["k_att"] * (roll_ref - roll) - p["d_att"] * v[:, 3]
    out[:, 2] = p["k_att"] * (pitch_ref - pitch) - p["d_att"] * v[:, 4]
    out[:, 3] = p["k_yaw"] * (yaw_rate - v[:, 5])
    tmax = np.asarray(_world.TORQUE_MAX)
    out[:, 1:] = np.clip(out[:, 1:], -tmax, tmax)
    return out


def control_scalar(p: dict, q, v, floor_z, vx_ref, vy_ref, altitude, yaw_rate) -> list:
    """`control_np` for one drone in plain Python floats (much cheaper than NumPy for one)."""
    w, x, y, z = q[3], q[4], q[5], q[6]
    roll = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = math.asin(min(max(2 * (w * y - z * x), -1.0), 1.0))
    yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    c, s = math.cos(yaw), math.sin(yaw)
    vx = c * v[0] + s * v[1]
    vy = -s * v[0] + c * v[1]
    amax, tmax = p["accel_max"], p["tilt_max"]
    ax = min(max(p["k_vel"] * (vx_ref - vx), -amax), amax)
    ay = min(max(p["k_vel"] * (vy_ref - vy), -amax), amax)
    pitch_ref = min(max(math.atan2(ax, G), -tmax), tmax)
    roll_ref = min(max(-math.atan2(ay, G), -tmax), tmax)
    az = p["k_z"] * (floor_z + altitude - q[2]) - p["d_z"] * v[2]
    tilt = max(math.cos(roll) * math.cos(pitch), 0.5)
    thrust = min(max(_world.MAV_MASS * (G + az) / tilt, 0.0), _world.THRUST_MAX)
    t0, t1, t2 = _world.TORQUE_MAX
    tau_x = p["k_att"] * (roll_ref - roll) - p["d_att"] * v[3]
    tau_y = p["k_att"] * (pitch_ref - pitch) - p["d_att"] * v[4]
    tau_z = p["k_yaw"] * (yaw_rate - v[5])
    return [thrust, min(max(tau_x, -t0), t0), min(max(tau_y, -t1), t1),
            min(max(tau_z, -t2), t2)]


def sector_masks(angles, centre, left, right, tol=1e-5):
    """Beams in the centre, left and right sectors; an edge beam counts once (centre first)."""
    inside = lambda lo_hi: (angles >= lo_hi[0] - tol) & (angles <= lo_hi[1] + tol)
    in_c = inside(centre)
    in_l = inside(left) & ~in_c
    in_r = inside(right) & ~in_c & ~in_l
    return in_c | in_l | in_r


def lidar_heading_np(ranges, cos_a, sin_a, member, lid: dict):
    """The paper's vector sum (method d) on (B, N) device ranges (0 = invalid) -> rates (B,).

    As `jaxheading.lidar_heading` reads them: 0 and > range_max are open space at
    range_max. Every beam of these scans is then usable (the sensor model already set the
    too-close ones to 0), so the masked median of the library is a plain circular median.
    """
    rmax = lid["range_max"]
    r = np.where((ranges == 0.0) | (ranges > rmax), rmax, ranges)
    k = lid["median_window"]
    if k > 1:
        h = k // 2
        padded = np.concatenate([r[:, -h:], r, r[:, :h]], axis=1)
        windows = np.lib.stride_tricks.sliding_window_view(padded, k, axis=1)
        r = np.partition(windows, h, axis=-1)[..., h]
    sx = (r * cos_a * member).sum(-1)
    sy = (r * sin_a * member).sum(-1)
    nonzero = (np.abs(sx) + np.abs(sy)) > 0
    heading = np.arctan2(np.where(nonzero, sy, 0.0), np.where(nonzero, sx, 1.0))
    rate = np.clip(heading / lid["theta_geom"], -lid["max_yaw_rate"], lid["max_yaw_rate"])
    return np.where(nonzero, rate, 0.0)


class CWorker:
    """One worker's MuJoCo model, MjData pool and tunnel arrays (one per thread/process)."""

    def __init__(self, spec: TunnelSpec):
        self.model = _world.build_world_spec(spec).compile()
        self.mav_body = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_BODY, "mav")
        meta = tunnel_meta(spec)
        self.centre_xy = np.asarray(meta.centre[:, :2], np.float64)
        self.floor_z = np.asarray(meta.floor_z, np.float64)
        self.centre_list = self.centre_xy.tolist()
        self.floor_list = self.floor_z.tolist()
        self.geomgroup = np.array([i == WALL_GROUP for i in range(6)], np.uint8)
        self.gains = {k: float(v) for k, v in vars(ControllerParams()).items()}
        self.datas: list[mujoco.MjData] = []

    def _locate_floor(self, pos, index):
        """`sim.metrics.locate`'s windowed nearest centreline sample -> (index, floor z)."""
        n = self.centre_xy.shape[0]
        window = np.clip(index[:, None] + np.arange(-WINDOW, WINDOW + 1), 0, n - 1)
        off = pos[:, None, :2] - self.centre_xy[window]
        index = window[np.arange(len(index)), np.argmin((off * off).sum(-1), axis=1)]
        return index, self.floor_z[index]

    def _locate_floor_scalar(self, x, y, index):
        """`_locate_floor` for one drone: walk downhill from `index` within the window.

        The squared distance to the samples of a smooth centreline has one minimum near
        the drone, so the walk ends where the window's argmin is (the check asserts it).
        """
        cxy, n = self.centre_list, len(self.centre_list)
        lo, hi = max(index - WINDOW, 0), min(index + WINDOW, n - 1)
        dist2 = lambda i: (x - cxy[i][0]) ** 2 + (y - cxy[i][1]) ** 2
        best = dist2(index)
        while index < hi and (d := dist2(index + 1)) < best:
            index, best = index + 1, d
        while index > lo and (d := dist2(index - 1)) < best:
            index, best = index - 1, d
        return index, self.floor_list[index]

    def start(self, qpos0):
        """MjData for len(qpos0) drones at qpos0, hovering (sim.world.initial_data +
        mjx.forward); returns (datas, qpos (b, 7), qvel (b, 6))."""
        m, b = self.model, len(qpos0)
        while len(self.datas) < b:
            self.datas.append(mujoco.MjData(m))
        datas = self.datas[:b]
        hover = np.zeros(m.nu)
        hover[0] = _world.MAV_MASS * 9.81
        q, v = np.empty((b, 7)), np.empty((b, 6))
        for i, d in enumerate(datas):
            mujoco.mj_resetData(m, d)
            d.qpos[:7] = qpos0[i]
            d.act[:] = hover
            d.ctrl[:] = hover
            mujoco.mj_forward(m, d)
            q[i], v[i] = d.qpos[:7], d.qvel[:6]
        return datas, q, v

    def run(self, task: dict) -> np.ndarray:
        """One slice's episode; returns the final qpos[:7] of its drones, (b, 7)."""
        m = self.model
        qpos0, n_steps, lid = task["qpos"], task["n_steps"], task["lidar"]
        b = len(qpos0)
        datas, q, v = self.start(qpos0)
        index = np.asarray(task["i0"], np.int64).copy()
        idx = index.tolist()
        yaw_rate = np.zeros(b)
        rates = yaw_rate.tolist()
        p = self.gains
        vx_ref, alt = task["vx"], task["altitude"]
        scalar = b < task["vector_min"]
        if lid is not None:
            rng = np.random.default_rng(task["seed"])
            n = lid["n_beams"]
            angles = -np.pi + 2 * np.pi * np.arange(n) / n
            body_dirs = np.stack([np.cos(angles), np.sin(angles), np.zeros(n)], -1)
            cos_a, sin_a = np.cos(angles), np.sin(angles)
            member = sector_masks(angles, lid["centre"], lid["left"], lid["right"])
            offset = np.asarray(_world.LIDAR_OFFSET)
            dist = np.empty((b, n))
            geomid = np.empty(n, np.int32)
        for k in range(n_steps):
            if lid is not None and k % lid["steps_per_tick"] == 0:  # sim.lidar.lidar_scan
                rot = quat_to_mat_np(q[:, 3:7])
                origin = q[:, :3] + rot @ offset
                dirs = np.einsum("bij,nj->bni", rot, body_dirs)
                for i, d in enumerate(datas):
                    mujoco.mj_multiRay(m, d, origin[i], dirs[i].reshape(-1), self.geomgroup,
                                       1, self.mav_body, geomid, dist[i], None, n,
                                       mujoco.mjMAXVAL)
                hit = dist >= 0
                truth = np.where(hit, dist, 0.0)
                noisy = truth * (1.0 + lid["noise"] * rng.standard_normal(dist.shape))
                dropped = rng.random(dist.shape) < lid["dropout"]
                invalid = (~hit | (noisy > lid["range_max"]) | (noisy < lid["range_min"])
                           | dropped)
                ranges = np.where(invalid, 0.0, noisy)
                yaw_rate = lidar_heading_np(ranges, cos_a, sin_a, member, lid)
                rates = yaw_rate.tolist()
            if scalar:  # per drone in Python floats
                for i, d in enumerate(datas):
                    qi, vi = d.qpos.tolist(), d.qvel.tolist()
                    idx[i], floor = self._locate_floor_scalar(qi[0], qi[1], idx[i])
                    d.ctrl[:] = control_scalar(p, qi, vi, floor, vx_ref, 0.0, alt, rates[i])
                    mujoco.mj_step(m, d)
                if lid is not None and (k + 1) % lid["steps_per_tick"] == 0:
                    for i, d in enumerate(datas):
                        q[i] = d.qpos[:7]
            else:  # vectorised over the slice in NumPy
                index, floor = self._locate_floor(q[:, :3], index)
                u = control_np(p, q, v, floor, vx_ref, 0.0, alt, yaw_rate)
                for i, d in enumerate(datas):
                    d.ctrl[:] = u[i]
                    mujoco.mj_step(m, d)
                    q[i], v[i] = d.qpos[:7], d.qvel[:6]
        if scalar:
            for i, d in enumerate(datas):
                q[i] = d.qpos[:7]
        return q.copy()


_LOCAL = threading.local()


def _c_init(spec: TunnelSpec) -> None:
    _LOCAL.worker = CWorker(spec)


def _c_task(task: dict) -> np.ndarray:
    return _LOCAL.worker.run(task)


class CBaseline:
    """A pool of `workers` CWorkers (processes or threads) sharing out the drones."""

    def __init__(self, spec: TunnelSpec, workers: int, kind: str, vector_min: int):
        self.workers, self.kind, self.vector_min = workers, kind, vector_min
        if kind == "process":  # spawn: forking a process that runs JAX is unsafe
            self.pool = ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context(
                "spawn"), initializer=_c_init, initargs=(spec,))
        else:
            self.pool = ThreadPoolExecutor(workers, initializer=_c_init, initargs=(spec,))

    def run(self, qpos, i0, n_steps: int, lidar: dict | None, seed: int, vx: float,
            altitude: float) -> np.ndarray:
        """All drones' episodes, slices in parallel; the final qpos[:7], (B, 7)."""
        chunks = np.array_split(np.arange(len(qpos)), min(self.workers, len(qpos)))
        futures = [self.pool.submit(_c_task, {
            "qpos": qpos[c], "i0": i0[c], "n_steps": n_steps, "lidar": lidar,
            "seed": seed * 1000 + j, "vx": vx, "altitude": altitude,
            "vector_min": self.vector_min,
        }) for j, c in enumerate(chunks)]
        return np.concatenate([f.result() for f in futures])

    def warm(self, qpos, i0, lidar, vx, altitude) -> None:
        """Start every worker (model build, first MjData) with a short untimed episode."""
        n = self.workers
        self.run(np.repeat(qpos[:1], n, 0), np.repeat(i0[:1], n, 0), 20, lidar, 0, vx, altitude)

    def close(self) -> None:
        self.pool.shutdown()


def lidar_task_params(config: FlightConfig, params) -> dict:
    sensor = config.lidar
    return {
        "n_beams": sensor.n_beams,
        "steps_per_tick": max(1, int(round(1.0 / (sensor.rate_hz * DT)))),
        "noise": float(sensor.noise), "dropout": float(sensor.dropout),
        "range_min": float(sensor.range_min), "range_max": float(sensor.range_max),
        "theta_geom": float(params.theta_geom), "max_yaw_rate": float(params.max_yaw_rate),
        "median_window": params.median_window, "centre": tuple(params.centre_sector),
        "left": tuple(params.left_sector), "right": tuple(params.right_sector),
    }


def bench_c(cb: CBaseline, qpos, i0, n_steps, lidar, config, seed, min_time, min_reps):
    call = lambda: cb.run(qpos, i0, n_steps, lidar, seed, float(config.vx),
                          float(config.altitude))
    out = call()  # warm-up, untimed (also the output compared)
    return time_calls(call, min_time, min_reps), out


# --------------------------------------------------------------------------- check

def check_agreement(world, cb: CBaseline, duration: float, n_drones: int, seed: int):
    """MJX and C drones with noise-free lidar from the same starts: x, y, yaw after `duration`."""
    sensor = LidarSensor(noise=0.0, dropout=0.0)
    hz = sensor.rate_hz
    n_ticks = int(round(duration * hz))
    # `fly` traces the state at the start of each tick: one tick more puts the last row
    # at t = duration (half a tick keeps ceil() from rounding up a float error).
    config = FlightConfig(method="lidar", duration=(n_ticks + 0.5) / hz, trace=True,
                          lidar=sensor)
    gains = default_params("lidar")
    keys = make_keys(seed + 7, n_drones)
    _, trace = jax.jit(lambda k: fly(world, config, gains, k))(keys)
    mjx_pos = np.asarray(trace.pos[:, n_ticks])
    mjx_yaw = np.asarray(trace.yaw[:, n_ticks])
    qpos, i0 = start_poses_np(world, config, keys)
    n_steps = episode_steps(n_ticks / hz, hz)
    c_q = cb.run(qpos, i0, n_steps, lidar_task_params(config, gains), seed,
                 float(config.vx), float(config.altitude))
    c_yaw = np.arctan2(2 * (c_q[:, 3] * c_q[:, 6] + c_q[:, 4] * c_q[:, 5]),
                       1 - 2 * (c_q[:, 5] ** 2 + c_q[:, 6] ** 2))
    start_yaw = np.arctan2(2 * qpos[:, 3] * qpos[:, 6], 1 - 2 * qpos[:, 6] ** 2)
    return [{"start": qpos[i, :3].tolist(), "start_yaw": float(start_yaw[i]),
             "mjx_xyz": mjx_pos[i].tolist(), "c_xyz": c_q[i, :3].tolist(),
             "mjx_yaw": float(mjx_yaw[i]), "c_yaw": float(c_yaw[i]),
             "dx": float(mjx_pos[i, 0] - c_q[i, 0])} for i in range(n_drones)]


# --------------------------------------------------------------------------- reporting


def _version(dist: str) -> str:
    try:
        return importlib.metadata.version(dist)
    except importlib.metadata.PackageNotFoundError:
        return "?"


def environment(args) -> dict:
    return {
        **machine(),
        "loadavg_start": list(os.getloadavg()) if hasattr(os, "getloadavg") else None,
        "mujoco": mujoco.__version__,
        "mujoco_mjx": _version("mujoco-mjx"),
        "tunnel": args.tunnel,
        "c_pool": args.c_pool,
        "c_workers": args.c_workers,
        "c_vector_min": args.c_vector_min,
        "min_time_s": args.min_time,
        "min_reps": args.min_reps,
        "seed": args.seed,
        "durations_s": {"physics": args.physics_duration, "lidar": args.lidar_duration,
                        "camera": args.camera_duration},
    }


def print_header(env: dict) -> None:
    print_machine_header("MJX tunnel simulator throughput", env)
    if env["loadavg_start"] is not None:
        print(f"- load average at start: {', '.join(f'{x:.2f}' for x in env['loadavg_start'])}"
              f" (at end: {', '.join(f'{x:.2f}' for x in env['loadavg_end'])})")
    print(f"- python {env['python']}, jax {env['jax']}, jaxlib {env['jaxlib']}, mujoco "
          f"{env['mujoco']}, mujoco-mjx {env['mujoco_mjx']}, numpy {env['numpy']}")
    print(f"- jax backend: {env['jax_backend']}, devices: {', '.join(env['jax_devices'])} "
          f"({env['jax_device_kind']})")
    if env["xla_flags"]:
        print(f"- XLA_FLAGS: {env['xla_flags']}")
    print(f"- tunnel: {env['tunnel']}; episode lengths: physics {env['durations_s']['physics']:g}"
          f" s, lidar {env['durations_s']['lidar']:g} s, camera "
          f"{env['durations_s']['camera']:g} s (100 Hz physics: 1 s = 100 drone-steps)")
    print(f"- C baseline: MuJoCo {env['mujoco']} C on {env['c_workers']} {env['c_pool']} "
          f"workers, each with a slice of the drones: mj_step per drone, the controller in "
          f"NumPy over the slice (per drone in Python floats below {env['c_vector_min']} "
          f"drones a worker), mj_multiRay lidar")
    print(f"- timing: median per call over >= {env['min_time_s']:g} s and >= {env['min_reps']} "
          f"calls; MJX compiled per batch and run once untimed, C pool started and run once "
          f"untimed")
    print()


def _fmt(x, spec):
    return "—" if x is None else format(x, spec)


def print_table(rows: list[dict]) -> None:
    cols = ["loop", "batch", "steps/drone", "MJX s/call", "MJX drone-steps/s", "C s/call",
            "C drone-steps/s", "MJX/C", "MJX compile s"]
    print("| " + " | ".join(cols) + " |")
    print("|" + "|".join("---" if i == 0 else "---:" for i in range(len(cols))) + "|")
    for r in rows:
        cells = [r["loop"], str(r["batch"]), str(r["steps"]), _fmt(r["mjx_s"], ".4f"),
                 _fmt(r["mjx_steps_per_s"], ",.0f"), _fmt(r["c_s"], ".4f"),
                 _fmt(r["c_steps_per_s"], ",.0f"), _fmt(r["ratio"], ".2f"),
                 _fmt(r["mjx_compile_s"], ".1f")]
        print("| " + " | ".join(cells) + " |")
    print()


def print_check(check: list[dict], duration: float, tol: float, rows: list[dict]) -> None:
    print(f"Agreement, MJX (float32) vs C (float64), same starts, noise-free lidar closed loop "
          f"after {duration:g} s (asserted |dx| < {tol:g} m):")
    print()
    for c in check:
        mx, cx = c["mjx_xyz"], c["c_xyz"]
        print(f"- start ({c['start'][0]:.3f}, {c['start'][1]:+.3f}) yaw {c['start_yaw']:+.3f}: "
              f"MJX x {mx[0]:.4f} y {mx[1]:+.4f} yaw {c['mjx_yaw']:+.4f}; C x {cx[0]:.4f} "
              f"y {cx[1]:+.4f} yaw {c['c_yaw']:+.4f}; |dx| {abs(c['dx']):.2e} m")
    phys = [r for r in rows if r["loop"] == "physics" and r.get("max_abs_dx") is not None]
    if phys:
        print()
        print("Physics rows, final x of every drone, MJX vs C (asserted < the same tolerance):")
        print()
        for r in phys:
            print(f"- batch {r['batch']}, {r['steps']} steps: max |dx| {r['max_abs_dx']:.2e} m "
                  f"(x of drone 0: MJX {r['x0_mjx']:.4f}, C {r['x0_c']:.4f})")
    print()


# --------------------------------------------------------------------------- main

def _parse_batches(text: str) -> list[int]:
    return [int(b) for b in text.split(",") if b.strip()]


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--batches", default=None,
                   help=f"comma-separated drone batches of the physics and lidar rows (default "
                        f"CPU {DEFAULT_BATCHES['cpu']}, GPU {DEFAULT_BATCHES['accel']}; "
                        f"--quick: {QUICK_BATCHES})")
    p.add_argument("--camera-batches", default=None,
                   help=f"batches of the camera rows (default CPU {DEFAULT_CAMERA_BATCHES['cpu']}"
                        f", GPU {DEFAULT_CAMERA_BATCHES['accel']}; --quick: "
                        f"{QUICK_CAMERA_BATCHES}; '' = no camera rows)")
    p.add_argument("--quick", action="store_true",
                   help="tiny smoke run: small batches, short episodes and timings")
    p.add_argument("--physics-duration", type=float, default=None,
                   help="seconds of flight per drone, physics rows (default 5; --quick 0.2)")
    p.add_argument("--lidar-duration", type=float, default=None,
                   help="seconds per drone, lidar rows (default 1; --quick 0.2)")
    p.add_argument("--camera-duration", type=float, default=None,
                   help="seconds per drone, camera rows (default 0.25; --quick 0.1)")
    p.add_argument("--check-duration", type=float, default=None,
                   help="seconds of the MJX-vs-C agreement check (default 2; --quick 0.5)")
    p.add_argument("--check-tol", type=float, default=0.05,
                   help="asserted bound on |x_MJX - x_C| in m (default %(default)s)")
    p.add_argument("--tunnel", default="mjolkudd", choices=sorted(PRESETS),
                   help="tunnel preset (default %(default)s)")
    p.add_argument("--c-workers", type=int, default=os.cpu_count() or 1,
                   help="C baseline workers (default: all cores, %(default)s here)")
    p.add_argument("--c-pool", choices=("process", "thread"), default="process",
                   help="C baseline workers are processes (default) or threads")
    p.add_argument("--c-vector-min", type=int, default=16,
                   help="C workers with at least this many drones run the controller "
                        "vectorised in NumPy, smaller slices per drone in Python floats "
                        "(default %(default)s)")
    p.add_argument("--no-c", action="store_true", help="skip the C baseline")
    p.add_argument("--min-time", type=float, default=None,
                   help="minimum seconds per timing (default 1.0; --quick: 0.05)")
    p.add_argument("--min-reps", type=int, default=3, help="minimum calls per timing")
    p.add_argument("--seed", type=int, default=0, help="PRNG seed of the drones' keys")
    p.add_argument("--out", default=None, help="write the results as JSON to this file")
    args = p.parse_args(argv)
    where = "cpu" if jax.default_backend() == "cpu" else "accel"
    q = args.quick
    args.batches = _parse_batches(args.batches if args.batches is not None else
                                  (QUICK_BATCHES if q else DEFAULT_BATCHES[where]))
    args.camera_batches = _parse_batches(
        args.camera_batches if args.camera_batches is not None else
        (QUICK_CAMERA_BATCHES if q else DEFAULT_CAMERA_BATCHES[where]))
    defaults = {"physics_duration": (0.2, 5.0), "lidar_duration": (0.2, 1.0),
                "camera_duration": (0.1, 0.25), "check_duration": (0.5, 2.0),
                "min_time": (0.05, 1.0)}
    for name, (quick, full) in defaults.items():
        if getattr(args, name) is None:
            setattr(args, name, quick if q else full)
    if any(b < 1 for b in args.batches + args.camera_batches) or args.min_reps < 1:
        p.error("batch sizes and --min-reps must be >= 1")
    if args.c_workers < 1:
        p.error("--c-workers must be >= 1")
    return args


def _row(loop, batch, steps, mjx_t, c_t=None, **extra) -> dict:
    n = batch * steps
    c_rate = None if c_t is None else n / c_t["median_s"]
    mjx_rate = n / mjx_t["median_s"]
    return {"loop": loop, "batch": batch, "steps": steps, "drone_steps": n,
            "mjx_s": mjx_t["median_s"], "mjx_steps_per_s": mjx_rate,
            "mjx_reps": mjx_t["reps"], "mjx_compile_s": mjx_t["compile_s"],
            "c_s": None if c_t is None else c_t["median_s"], "c_steps_per_s": c_rate,
            "c_reps": None if c_t is None else c_t["reps"],
            "ratio": None if c_rate is None else mjx_rate / c_rate, **extra}


def main(argv=None) -> int:
    args = parse_args(argv)
    env = environment(args)
    wall0 = time.perf_counter()
    log = lambda msg: _progress(f"[{time.perf_counter() - wall0:6.1f}s] {msg}")
    spec = PRESETS[args.tunnel]
    world = _world.make_world(spec)
    notes = []

    base = FlightConfig(method="lidar", duration=1.0)
    lidar_gains = default_params("lidar")
    cb = None
    check = []
    if not args.no_c:
        log(f"starting {args.c_workers} C {args.c_pool} workers")
        cb = CBaseline(spec, args.c_workers, args.c_pool, args.c_vector_min)
        qpos, i0 = start_poses_np(world, base, make_keys(args.seed, 1))
        cb.warm(qpos, i0, lidar_task_params(base, lidar_gains), float(base.vx),
                float(base.altitude))
        log(f"agreement check, {args.check_duration:g} s")
        check = check_agreement(world, cb, args.check_duration, 4, args.seed)
        bad = [c for c in check if not abs(c["dx"]) < args.check_tol]
        if bad:
            print_check(check, args.check_duration, args.check_tol, [])
            raise AssertionError(f"MJX and C disagree after {args.check_duration} s: {bad}")

    rows = []
    # ---- physics only
    n_phys = int(round(args.physics_duration / DT))
    for batch in args.batches:
        keys = make_keys(args.seed, batch)
        log(f"physics batch {batch}: MJX")
        fn = lambda k, n=n_phys: jax.vmap(lambda kk: physics_episode(world, base, n, kk))(k)
        mt, mout = bench_jax(fn, (keys,), args.min_time, args.min_reps)
        ct, extra = None, {}
        if cb is not None:
            log(f"physics batch {batch}: C")
            qpos, i0 = start_poses_np(world, base, keys)
            ct, cout = bench_c(cb, qpos, i0, n_phys, None, base, args.seed, args.min_time,
                               args.min_reps)
            dx = np.abs(np.asarray(mout)[:, 0] - cout[:, 0])
            extra = {"max_abs_dx": float(dx.max()), "x0_mjx": float(mout[0, 0]),
                     "x0_c": float(cout[0, 0])}
            if not dx.max() < args.check_tol:
                raise AssertionError(f"physics batch {batch}: MJX and C final x differ by "
                                     f"{dx.max():.3g} m")
        rows.append(_row("physics", batch, n_phys, mt, ct, **extra))

    # ---- lidar closed loop
    lidar_cfg = FlightConfig(method="lidar", duration=args.lidar_duration)
    n_lidar = episode_steps(args.lidar_duration, lidar_cfg.lidar.rate_hz)
    for batch in args.batches:
        keys = make_keys(args.seed, batch)
        log(f"lidar batch {batch}: MJX")
        fn = lambda k: fly(world, lidar_cfg, lidar_gains, k)
        mt, _ = bench_jax(fn, (keys,), args.min_time, args.min_reps)
        ct = None
        if cb is not None:
            log(f"lidar batch {batch}: C")
            qpos, i0 = start_poses_np(world, lidar_cfg, keys)
            ct, _ = bench_c(cb, qpos, i0, n_lidar, lidar_task_params(lidar_cfg, lidar_gains),
                            lidar_cfg, args.seed, args.min_time, args.min_reps)
        rows.append(_row("lidar", batch, n_lidar, mt, ct))
    if cb is not None:
        cb.close()

    # ---- camera closed loops
    camera = None
    if args.camera_batches:
        try:
            import jaxheading.sim.camera as camera
        except Exception as err:  # another engineer's module; absent or broken
            notes.append(f"camera rows skipped: `import sim.camera` failed ({err!r})")
    if camera is not None:
        params = camera.CameraParams(width=CAMERA_SIZE[0], height=CAMERA_SIZE[1])
        for method in ("contour", "depth"):
            cfg = FlightConfig(method=method, duration=args.camera_duration, camera=params)
            gains = default_params(method)
            n_cam = episode_steps(args.camera_duration, 20.0)
            for batch in args.camera_batches:
                log(f"{method} {CAMERA_SIZE[0]}x{CAMERA_SIZE[1]} batch {batch}: MJX")
                fn = lambda k, c=cfg, g=gains: fly(world, c, g, k)
                try:
                    mt, _ = bench_jax(fn, (make_keys(args.seed, batch),), args.min_time,
                                      args.min_reps)
                except Exception as err:
                    notes.append(f"{method} batch {batch} failed: {type(err).__name__}: {err}")
                    break
                rows.append(_row(f"{method} {CAMERA_SIZE[0]}x{CAMERA_SIZE[1]}", batch, n_cam,
                                 mt))
    wall = time.perf_counter() - wall0
    env["loadavg_end"] = list(os.getloadavg()) if hasattr(os, "getloadavg") else None

    print_header(env)
    print_table(rows)
    if cb is not None:
        print_check(check, args.check_duration, args.check_tol, rows)
    for note in notes:
        print(f"Note: {note}")
    if notes:
        print()
    print(f"Measured in {wall:.1f} s (excluding imports; including compiles and the check).")
    if args.out:
        with open(args.out, "w") as f:
            json.dump({"environment": env, "wall_s": wall, "rows": rows, "check": check,
                       "notes": notes}, f, indent=2)
            f.write("\n")
        print(f"Wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
