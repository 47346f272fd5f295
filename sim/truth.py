"""Geometric truth of where the tunnel goes, as the camera sees it.

The label is the image x of the farthest visible centreline point: centreline samples at
mid-height ahead of the MAV are projected into the camera; a sample counts if it lies in
front of the camera, inside the image, and nothing blocks the ray to it (`mjx.ray`).
The farthest such sample along the tunnel is where the open space is.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
from mujoco import mjx

from sim.lidar import sensor_pose
from sim.metrics import tunnel_arrays
from sim.rays import cast_rays
from sim.world import CAMERA_OFFSET

__all__ = ["farthest_visible_x", "random_pose", "LOOKAHEAD", "STEP"]

LOOKAHEAD = 40.0  # m of centreline examined ahead of the MAV
STEP = 0.25  # m between examined samples


def farthest_visible_x(world, camera, d: mjx.Data, qpos):
    """(x_px, valid): image x (continuous pixels, 0..W) of the farthest visible centreline
    point, for a camera with `camera.width`, `camera.fov` at the MAV pose `qpos`."""
    tunnel = tunnel_arrays(world.meta)
    origin, rot = sensor_pose(qpos, CAMERA_OFFSET)
    index = _nearest(tunnel, qpos[:3])
    spacing = float(world.meta.s[1] - world.meta.s[0])
    stride = max(1, int(round(STEP / spacing)))
    count = int(LOOKAHEAD / STEP)
    n = tunnel.s.shape[0]
    idx = jnp.clip(index + stride * jnp.arange(1, count + 1), 0, n - 1)
    up = jnp.cross(tunnel.tangent[idx], tunnel.normal[idx])
    points = tunnel.centre[idx] + 0.5 * tunnel.height * up
    rel = points - origin
    dist = jnp.linalg.norm(rel, axis=-1)
    body = rel @ rot  # camera frame = body frame: x forward, y left, z up
    f = (camera.width / 2) / math.tan(camera.fov / 2)
    ahead = body[:, 0] > 0.05
    x = camera.width / 2 - f * body[:, 1] / jnp.where(ahead, body[:, 0], 1.0)
    y = camera.height / 2 - f * body[:, 2] / jnp.where(ahead, body[:, 0], 1.0)
    inside = ahead & (x >= 0) & (x <= camera.width) & (y >= 0) & (y <= camera.height)
    hit, _ = cast_rays(world, d, origin, rel / jnp.maximum(dist, 1e-6)[:, None])
    visible = inside & (hit >= dist - 0.05) & (idx < n - 1)
    far = jnp.max(jnp.where(visible, jnp.arange(count), -1))
    return jnp.where(far >= 0, x[jnp.maximum(far, 0)], camera.width / 2), far >= 0


def _nearest(tunnel, pos):
    """Index of the centreline sample nearest to pos (a global search, for arbitrary poses)."""
    offsets = pos[:2] - tunnel.centre[:, :2]
    return jnp.argmin((offsets * offsets).sum(-1)).astype(jnp.int32)


def random_pose(world, key, max_yaw: float = 0.5, margin: float = 0.6, altitude: float = 1.0):
    """A random qpos inside the tunnel: uniform along it, laterally within the walls less a
    margin, yawed up to max_yaw off the tangent."""
    tunnel = tunnel_arrays(world.meta)
    k_s, k_lat, k_yaw = jax.random.split(key, 3)
    n = tunnel.s.shape[0]
    i = jax.random.randint(k_s, (), int(0.05 * n) + 10, int(0.8 * n))
    half = tunnel.half_width[i] - margin
    lateral = half * jax.random.uniform(k_lat, (), minval=-1.0, maxval=1.0)
    pos = tunnel.centre[i] + lateral * tunnel.normal[i] + jnp.array([0.0, 0.0, altitude])
    yaw = jnp.arctan2(tunnel.tangent[i, 1], tunnel.tangent[i, 0]) + max_yaw * \
        jax.random.uniform(k_yaw, (), minval=-1.0, maxval=1.0)
    quat = jnp.array([jnp.cos(yaw / 2), 0.0, 0.0, jnp.sin(yaw / 2)])
    return jnp.concatenate([pos, quat])
