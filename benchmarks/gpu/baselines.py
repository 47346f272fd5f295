"""The CPU baselines' workers for benchmarks.gpu: one spawned process per host core.

- OpenCV / NumPy estimators (section 2): each worker holds a copy of the synthetic frames
  and scans and runs benchmarks/estimators.py's OpenCV pipelines (methods a, b) or
  benchmarks/sim.py's NumPy vector sum (method d) on the frames a task names, with
  cv2.setNumThreads(1).
- The camera closed loop in MuJoCo C (section 3): `CameraCWorker`, mj_multiRay per pixel.
- The lidar closed loop in MuJoCo C (sections 3 and 5) is benchmarks/sim.py's CBaseline,
  started once per run by `harness.Run.c_pool`.

The workers are spawned, not forked (forking a process that runs JAX is unsafe), and run
JAX, if at all, on the CPU: `keep_workers_on_cpu` sets JAX_PLATFORMS=cpu in the
environment they inherit, so that 16 of them do not each open a context on the GPU.
"""

from __future__ import annotations

import math
import multiprocessing
import os
from concurrent.futures import ProcessPoolExecutor

import numpy as np


def keep_workers_on_cpu() -> None:
    """Start this process's JAX backends, then set JAX_PLATFORMS=cpu for the processes it
    spawns from now on (this one keeps its devices: JAX has read the variable already)."""
    import jax

    jax.devices()
    os.environ["JAX_PLATFORMS"] = "cpu"


def spawn_pool(workers: int, initializer, initargs) -> ProcessPoolExecutor:
    """Worker processes, spawned (forking a process that runs JAX is unsafe), and started
    before this returns (a few trivial tasks per worker), so that no timing pays for it."""
    pool = ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn"),
                               initializer=initializer, initargs=initargs)
    try:
        list(pool.map(_ready, range(4 * workers)))
    except BaseException:
        pool.shutdown(cancel_futures=True)
        raise
    return pool


def c_lidar_rate(run, config, drones: int, steps: int, what: str, min_time: float,
                 reps: int) -> tuple[float, dict]:
    """(drone-steps/s, timing) of `drones` lidar episodes of `steps` physics steps flown
    with the paper's lidar params in MuJoCo C on the run's pool (`Run.c_pool`:
    benchmarks/sim.py's CBaseline, mj_step + mj_multiRay at 10 Hz), from the start states
    `fly` draws; logs "C lidar loop, `what`" first."""
    import benchmarks.sim as bsim
    from jaxheading.params import default_params

    pool = run.c_pool()
    qpos, i0 = run.starts(drones)
    run.log(f"C lidar loop, {what}")
    task = bsim.lidar_task_params(config, default_params("lidar"))
    timing, _ = bsim.bench_c(pool, qpos, i0, steps, task, config, 0, min_time, reps)
    return drones * steps / timing["median_s"], timing


_WORKER: dict = {}  # per worker process: frames, scans and the baseline functions


def cv_init(frames: dict, scans, lidar: dict) -> None:
    import cv2

    cv2.setNumThreads(1)
    from benchmarks.estimators import cv_contour, make_cv_depth
    from benchmarks.sim import sector_masks

    n = scans.shape[1]
    angles = -np.pi + 2 * np.pi * np.arange(n) / n
    _WORKER.update(frames=frames, scans=scans, lidar=lidar, cos=np.cos(angles),
                   sin=np.sin(angles), fns={"a": make_cv_depth("fixed"), "b": cv_contour},
                   member=sector_masks(angles, lidar["centre"], lidar["left"],
                                       lidar["right"]))


def cv_task(task) -> list:
    """(method, size, codes): each code indexes the worker's frames (or scans)."""
    method, size, codes = task
    if method == "d":
        from benchmarks.sim import lidar_heading_np

        w = _WORKER
        return lidar_heading_np(w["scans"][codes], w["cos"], w["sin"], w["member"],
                                w["lidar"]).tolist()
    frames, fn = _WORKER["frames"][size], _WORKER["fns"][method]
    return [fn(frames[c]) for c in codes]


def _ready(_) -> int:
    """A task that only makes its worker start: the worker's pid."""
    return os.getpid()


class CameraCWorker:
    """The camera closed loop in MuJoCo C for one worker's slice of drones.

    Per physics step: benchmarks/sim.py's floor lookup, NumPy controller and mj_step per
    drone; every `steps_per_frame` steps (20 Hz) per drone one mj_multiRay of W x H rays
    from the camera pose (sim.camera.pixel_rays' directions, the tunnel's geom group, the
    MAV excluded), a plain inverse-square shading of the ranges into a uint8 frame (no
    texture, LED cone or sensor noise: less work than the MJX renderer does), the method's
    OpenCV pipeline (benchmarks/estimators.py) and the paper's centroid -> yaw-rate map.
    """

    def __init__(self, spec, width: int, height: int, fov: float):
        from benchmarks.estimators import cv_contour, make_cv_depth
        from benchmarks.sim import CWorker

        self.base = CWorker(spec)
        self.width, self.height = width, height
        f = (width / 2) / math.tan(fov / 2)
        uu, vv = np.meshgrid(np.arange(width) + 0.5 - width / 2,
                             np.arange(height) + 0.5 - height / 2)
        rays = np.stack([np.full_like(uu, f), -uu, -vv], -1).reshape(-1, 3)
        self.rays = rays / np.linalg.norm(rays, axis=-1, keepdims=True)
        self.estimators = {"depth": make_cv_depth("fixed"), "contour": cv_contour}

    def _frame(self, dist) -> np.ndarray:
        hit = dist >= 0
        d = np.where(hit, dist, 1.0)
        level = np.where(hit, 0.75 * (1.5 / np.maximum(d, 0.05)) ** 2 * np.exp(-0.05 * d), 0.0)
        grey = np.round(255 * np.clip(level + 0.001, 0, 1) ** (1 / 2.2)).astype(np.uint8)
        return np.repeat(grey.reshape(self.height, self.width, 1), 3, axis=-1)

    def run(self, task: dict) -> np.ndarray:
        import mujoco

        from benchmarks.sim import control_np, quat_to_mat_np
        from jaxheading.sim.world import CAMERA_OFFSET

        w = self.base
        m, qpos0 = w.model, task["qpos"]
        b, n = len(qpos0), len(self.rays)
        datas, q, v = w.start(qpos0)
        index = np.asarray(task["i0"], np.int64).copy()
        yaw_rate = np.zeros(b)
        estimate = self.estimators[task["method"]]
        offset = np.asarray(CAMERA_OFFSET)
        geomid, dist = np.empty(n, np.int32), np.empty(n)
        for k in range(task["n_steps"]):
            if k % task["steps_per_frame"] == 0:
                rot = quat_to_mat_np(q[:, 3:7])
                origin = q[:, :3] + rot @ offset
                for i, d in enumerate(datas):
                    dirs = self.rays @ rot[i].T
                    mujoco.mj_multiRay(m, d, origin[i], dirs.reshape(-1), w.geomgroup, 1,
                                       w.mav_body, geomid, dist, None, n, mujoco.mjMAXVAL)
                    sx = estimate(self._frame(dist))
                    yaw_rate[i] = np.clip(-(sx / self.width - 0.5) / task["beta"],
                                          -task["max_yaw_rate"], task["max_yaw_rate"])
            index, floor = w._locate_floor(q[:, :3], index)
            u = control_np(w.gains, q, v, floor, task["vx"], 0.0, task["altitude"], yaw_rate)
            for i, d in enumerate(datas):
                d.ctrl[:] = u[i]
                mujoco.mj_step(m, d)
                q[i], v[i] = d.qpos[:7], d.qvel[:6]
        return q.copy()


def camera_init(spec, width, height, fov) -> None:
    import cv2

    cv2.setNumThreads(1)
    _WORKER["camera"] = CameraCWorker(spec, width, height, fov)


def camera_task(task: dict) -> np.ndarray:
    return _WORKER["camera"].run(task)
