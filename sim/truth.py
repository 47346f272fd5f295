"""Geometric truth of where the tunnel goes, as the camera sees it, and random poses.

The label is the image x of the farthest visible centreline point: centreline samples at
mid-height ahead of the MAV are projected into the camera; a sample counts if it lies in
front of the camera, inside the image, and nothing blocks the ray to it. The farthest
such sample along the tunnel is where the open space is. `pursuit_x_in` gives another
target, for steering: the image x of the centreline point a fixed distance ahead.

Both work on a `Centreline` (the tunnel's centreline samples as arrays, padded by
repeating the last sample so that tunnels of different lengths stack) and a
`sim.rays.Scene`, so a batch of different tunnels is one `vmap`; the `World` versions
wrap them.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from jaxheading.pytree import pytree_dataclass
from jaxheading.sim.lidar import sensor_pose
from jaxheading.sim.rays import EXACT, cast_scene, scene_of, stack_scenes
from jaxheading.sim.world import CAMERA_OFFSET

__all__ = ["Centreline", "centreline_of", "stack_centrelines", "stack_tunnels",
           "farthest_visible_x", "farthest_visible_x_in", "pursuit_x_in", "random_pose",
           "random_pose_in", "LOOKAHEAD", "PURSUIT_LOOKAHEAD", "STEP"]

LOOKAHEAD = 40.0  # m of centreline examined ahead of the MAV
PURSUIT_LOOKAHEAD = 2.0  # m: the pure-pursuit target (`pursuit_x_in`); 1-2 m centre best
STEP = 0.25  # m between examined samples


@pytree_dataclass
class Centreline:
    """Samples every `spacing` m (0.1): floor-centre points (N, 3), unit tangent and left
    normal (N, 3), half width (N,), tunnel height, and the number of real samples."""

    centre: jax.Array
    tangent: jax.Array
    normal: jax.Array
    half_width: jax.Array
    height: jax.Array
    count: jax.Array


def _spacing(world) -> float:
    return float(world.meta.s[1] - world.meta.s[0])


def centreline_of(world, samples: int | None = None) -> Centreline:
    """The world's centreline, padded to `samples` by repeating the last sample."""
    meta = world.meta
    n = len(meta.s)
    samples = samples or n
    if samples < n:
        raise ValueError(f"tunnel has {n} centreline samples, more than {samples}")
    pad = lambda a: jnp.asarray(np.concatenate([a, np.repeat(a[-1:], samples - n, 0)]))
    return Centreline(centre=pad(meta.centre), tangent=pad(meta.tangent),
                      normal=pad(meta.normal), half_width=pad(meta.half_width),
                      height=jnp.float32(meta.height), count=jnp.int32(n))


def stack_centrelines(worlds) -> Centreline:
    samples = max(len(w.meta.s) for w in worlds)
    lines = [centreline_of(w, samples) for w in worlds]
    return jax.tree.map(lambda *x: jnp.stack(x), *lines)


def stack_tunnels(worlds):
    """(Centreline, Scene) of several worlds, each stacked on a leading tunnel axis."""
    spacing = {_spacing(w) for w in worlds}
    if len(spacing) != 1:
        raise ValueError(f"tunnels sampled at different spacings {sorted(spacing)}")
    return stack_centrelines(worlds), stack_scenes(worlds)


def _nearest(line: Centreline, pos):
    """Index of the centreline sample nearest to pos (a global search, for any pose)."""
    offsets = pos[:2] - line.centre[:, :2]
    return jnp.argmin((offsets * offsets).sum(-1)).astype(jnp.int32)


def farthest_visible_x_in(line: Centreline, scene, camera, qpos, spacing: float = 0.1,
                          fov=None):
    """(x_px, valid): image x (continuous pixels, 0..W) of the farthest visible centreline
    point, for a camera with `camera.width` and horizontal FoV `fov` (rad, may be traced;
    None: `camera.fov`) at the MAV pose `qpos`."""
    origin, rot = sensor_pose(qpos, CAMERA_OFFSET)
    index = _nearest(line, qpos[:3])
    stride = max(1, int(round(STEP / spacing)))
    count = int(LOOKAHEAD / STEP)
    idx = jnp.clip(index + stride * jnp.arange(1, count + 1), 0, line.count - 1)
    up = jnp.cross(line.tangent[idx], line.normal[idx])
    points = line.centre[idx] + 0.5 * line.height * up
    rel = points - origin
    dist = jnp.linalg.norm(rel, axis=-1)
    body = jnp.matmul(rel, rot, precision=EXACT)  # camera = body frame: x ahead, y left, z up
    fov = camera.fov if fov is None else fov
    f = (camera.width / 2) / jnp.tan(fov / 2)
    ahead = body[:, 0] > 0.05
    x = camera.width / 2 - f * body[:, 1] / jnp.where(ahead, body[:, 0], 1.0)
    y = camera.height / 2 - f * body[:, 2] / jnp.where(ahead, body[:, 0], 1.0)
    inside = ahead & (x >= 0) & (x <= camera.width) & (y >= 0) & (y <= camera.height)
    hit, _ = cast_scene(scene, origin, rel / jnp.maximum(dist, 1e-6)[:, None])
    visible = inside & (hit >= dist - 0.05) & (idx < line.count - 1)
    far = jnp.max(jnp.where(visible, jnp.arange(count), -1))
    return jnp.where(far >= 0, x[jnp.maximum(far, 0)], camera.width / 2), far >= 0


def pursuit_x_in(line: Centreline, camera, qpos, lookahead: float = PURSUIT_LOOKAHEAD,
                 spacing: float = 0.1, fov=None):
    """(x_px, valid): image x (continuous px, clipped to 0..W) of the centreline point
    `lookahead` m ahead of the sample nearest the MAV, at mid-height: a pure-pursuit
    target. Steering at it pulls the MAV onto the centreline, where steering at the
    farthest visible point cuts every bend (`benchmarks/oracle_heading.py`). A point
    outside the view (or behind) gives the edge on its side; valid is always True."""
    origin, rot = sensor_pose(qpos, CAMERA_OFFSET)
    ahead = jnp.clip(_nearest(line, qpos[:3]) + int(round(lookahead / spacing)), 0,
                     line.count - 1)
    up = jnp.cross(line.tangent[ahead], line.normal[ahead])
    body = jnp.matmul(line.centre[ahead] + 0.5 * line.height * up - origin, rot, precision=EXACT)
    fov = camera.fov if fov is None else fov
    f = (camera.width / 2) / jnp.tan(fov / 2)
    x = camera.width / 2 - f * body[1] / jnp.maximum(body[0], 1e-3)
    x = jnp.where(body[0] > 1e-3, x, jnp.where(body[1] > 0, 0.0, camera.width))
    return jnp.clip(x, 0.0, camera.width), jnp.bool_(True)


def farthest_visible_x(world, camera, d, qpos):
    """`farthest_visible_x_in` on a World (`d` unused: the tunnel is static)."""
    return farthest_visible_x_in(centreline_of(world), scene_of(world), camera, qpos,
                                 _spacing(world))


def random_pose_in(line: Centreline, key, max_yaw: float = 0.5, margin: float = 0.6,
                   altitude: float = 1.0):
    """A random qpos inside the tunnel: uniform along it (5-80% of its length, clear of
    the closed back wall), laterally within the walls less a margin, yawed up to max_yaw
    off the tangent."""
    k_s, k_lat, k_yaw = jax.random.split(key, 3)
    n = line.count
    lo = (n * 5) // 100 + 10
    i = jax.random.randint(k_s, (), lo, jnp.maximum((n * 8) // 10, lo + 1))
    half = line.half_width[i] - margin
    lateral = half * jax.random.uniform(k_lat, (), minval=-1.0, maxval=1.0)
    pos = line.centre[i] + lateral * line.normal[i] + jnp.array([0.0, 0.0, altitude])
    yaw = jnp.arctan2(line.tangent[i, 1], line.tangent[i, 0]) + max_yaw * \
        jax.random.uniform(k_yaw, (), minval=-1.0, maxval=1.0)
    quat = jnp.array([jnp.cos(yaw / 2), 0.0, 0.0, jnp.sin(yaw / 2)])
    return jnp.concatenate([pos, quat])


def random_pose(world, key, max_yaw: float = 0.5, margin: float = 0.6, altitude: float = 1.0):
    """`random_pose_in` on a World."""
    return random_pose_in(centreline_of(world), key, max_yaw, margin, altitude)
