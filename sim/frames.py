"""Onboard frames of a flight, re-rendered from its trace, with the flown estimator's result.

Camera frames are re-rendered from the traced poses (`Trace.pos`, `Trace.quat`: the pose
at each sensor tick, before that tick's physics steps) with fresh sensor noise drawn from
`seed`, so the drawn estimate can differ from the flown one by the noise; captions give
the yaw rate that was actually commanded (`Trace.yaw_rate`, after `FlightConfig.yaw_sign`).
Shared by the figures (`sim.plots`) and the video (`sim.video`). `true_scans` re-casts
noise-free lidar scans at the traced poses (the geometry's truth, for `sim.paper_stats`).
"""

from __future__ import annotations

import dataclasses
import math
import weakref

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from jaxheading import methods
from jaxheading.sim.camera import render
from jaxheading.sim.lidar import beam_angles, lidar_scan
from jaxheading.sim.paper_stats import alive_ticks
from jaxheading.sim.tunnel import PRESETS

__all__ = ["trace_arrays", "alive_ticks", "tunnel_name", "tick_dt", "static_data", "drone_params",
           "frames", "true_scans", "lidar_line_x", "MARK_TEXT"]

_BATCH = 16  # camera frames rendered per vmapped call (one compile serves strip and video)
MARK_TEXT = {
    "contour": "red: dark-region outline and box centre",
    "depth": "red: far-cluster centroid",
    "lidar": "red: lidar d_sum direction",
    "cnn": "red: the CNN's centroid (drawn at mid-height)",
}


def trace_arrays(trace):
    """{field: NumPy array} of a `sim.rollout.Trace` (a dict of them is returned as it is)."""
    if isinstance(trace, dict):
        return trace
    if trace is None:
        raise ValueError("this report needs a trace: fly with FlightConfig(trace=True)")
    return {f.name: np.asarray(jax.device_get(getattr(trace, f.name)))
            for f in dataclasses.fields(trace)}


def tunnel_name(spec) -> str:
    for name, preset in PRESETS.items():
        if preset == spec:
            return name
    return f"tunnel {spec.length:g} m x {spec.width:g} m"


def tick_dt(world, config) -> float:
    from jaxheading.sim.rollout import timing

    return float(timing(world, config)[3])


_STATIC_DATA: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def static_data(world) -> mjx.Data:
    """MJX data carrying the static geoms' poses (all a camera or lidar ray hits).

    From MuJoCo's C `mj_forward` and `mjx.put_data`: milliseconds, where a jitted
    `mjx.forward` compiles for seconds; the static geoms' poses are the same either way.
    """
    if world not in _STATIC_DATA:
        data = mujoco.MjData(world.model)
        mujoco.mj_forward(world.model, data)
        _STATIC_DATA[world] = mjx.put_data(world.model, data)
    return _STATIC_DATA[world]


def drone_params(params, drone: int):
    """One drone's params from the flight's (leaves (N,) or scalars)."""
    def pick(g):
        g = jnp.asarray(g, jnp.float32)
        return g[drone] if g.ndim >= 1 else g

    return jax.tree.map(pick, params)


@jax.jit
def _render_batch(world, cam, d, qpos, keys):
    """Camera images `(B, H, W, 3)` uint8 at poses qpos `(B, 7)`."""
    return jax.vmap(lambda q, k: render(world, cam, d, q, k)[0])(qpos, keys)


@jax.jit
def _estimate_batch(world, config, params, d, images, qpos, keys):
    """The method's estimate for each frame: dict of `(B, ...)` arrays (see `_draw_estimate`),
    with the flown params, as `sim.rollout` estimates."""
    estimator = methods.get(config.method)
    if estimator.sensor == "lidar":
        angles = beam_angles(config.lidar.n_beams)

        def one(q, k):
            ranges, _ = lidar_scan(world, config.lidar, d, q, k)
            res = estimator.run(params, (ranges, angles))
            return {"heading": res.heading, "valid": res.valid}

        return jax.vmap(one)(qpos, keys)
    res = estimator.run(params, images, config.cnn)
    sy = getattr(res, "sy", jnp.full_like(res.sx, images.shape[1] / 2))  # the CNN: sx only
    out = {"sx": res.sx, "sy": sy, "valid": res.valid}
    if hasattr(res, "mask") and config.method == "contour":
        out["mask"] = res.mask
    if config.method == "depth":
        out["depth"] = res.depth
    return out


def frames(world, config, params, trace, drone, ticks, seed, progress=None):
    """Yield (tick, image uint8 (H, W, 3), estimate dict of NumPy scalars/arrays) in order.

    Rendered `_BATCH` poses at a time (the last batch padded, so one compile serves all);
    the next batch is dispatched before the current one is handed out.
    """
    from jaxheading.sim.rollout import camera_params

    cam = camera_params(config)
    d = static_data(world)
    g = drone_params(params, drone)
    tr = trace
    ticks = np.asarray(ticks, int)
    qpos_all = np.concatenate([tr["pos"][drone, ticks], tr["quat"][drone, ticks]], -1)
    keys_all = jax.random.split(jax.random.PRNGKey(seed), max(len(ticks), 1))

    def submit(start):
        idx = np.arange(start, start + _BATCH).clip(max=len(ticks) - 1)
        q = jnp.asarray(qpos_all[idx], jnp.float32)
        k_cam, k_est = jnp.moveaxis(jax.vmap(jax.random.split)(keys_all[idx]), 1, 0)
        images = _render_batch(world, cam, d, q, k_cam)
        return images, _estimate_batch(world, config, g, d, images, q, k_est)

    pending = submit(0) if len(ticks) else None
    for start in range(0, len(ticks), _BATCH):
        images, est = pending
        if start + _BATCH < len(ticks):
            pending = submit(start + _BATCH)
        images, est = np.asarray(images), jax.tree.map(np.asarray, est)
        count = min(_BATCH, len(ticks) - start)
        for j in range(count):
            yield int(ticks[start + j]), images[j], {k: v[j] for k, v in est.items()}
        if progress is not None:
            progress(count)


@jax.jit
def _scan_batch(world, sensor, d, qpos):
    """True ranges `(B, beams)` (inf: no return) at poses qpos `(B, 7)`."""
    key = jax.random.PRNGKey(0)  # unused: the truth carries no noise
    return jax.vmap(lambda q: lidar_scan(world, sensor, d, q, key)[1])(qpos)


def true_scans(world, config, trace, drone, ticks, batch: int = 64):
    """Noise-free lidar ranges `(len(ticks), beams)` at the traced poses of `drone`: what
    the tunnel's geometry gives (inf where a beam hits nothing), whatever the method flown.

    `batch` poses per call, the last call padded (one compile per world)."""
    tr = trace_arrays(trace)
    ticks = np.asarray(ticks, int)
    qpos = np.concatenate([tr["pos"][drone, ticks], tr["quat"][drone, ticks]], -1)
    d = static_data(world)
    out = []
    for start in range(0, len(ticks), batch):
        idx = np.arange(start, start + batch).clip(max=len(ticks) - 1)
        ranges = _scan_batch(world, config.lidar, d, jnp.asarray(qpos[idx], jnp.float32))
        out.append(np.asarray(ranges)[: min(batch, len(ticks) - start)])
    return np.concatenate(out) if out else np.zeros((0, config.lidar.n_beams))


def lidar_line_x(heading: float, width: int, fov: float) -> float:
    """Image x (continuous, px) where a body-frame direction `heading` projects, clipped."""
    if math.cos(heading) <= 1e-6:  # behind the camera: the edge on its side
        return 0.0 if heading > 0 else float(width)
    f = (width / 2) / math.tan(fov / 2)
    return float(np.clip(width / 2 - f * math.tan(heading), 0.0, float(width)))

