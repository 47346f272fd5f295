"""Analytic test scenes: a straight box tunnel seen by a self-lit camera and a 2D lidar.

NumPy only. This is a stand-in for the MJX sim (`sim/`) that needs no physics: it gives
the demo and the tests frames and scans whose geometric truth is known. The MAV sits at
lateral offset `offset` (m, + = left) and yaw `yaw` (rad, + = CCW) in a tunnel running
along world +x, `width` x `height`, open at its far end `length` metres ahead.
Frames follow the conventions of `jaxheading._image` (RGB uint8, x right, y down).
"""

from __future__ import annotations

import math

import numpy as np

from jaxheading.runtime.schema import PAPER

__all__ = ["tunnel_frame", "tunnel_scan", "vanishing_point_x"]


def _camera_rays(width_px: int, height_px: int, fov: float):
    """Unit ray directions in the body frame (x fwd, y left, z up), `(H, W, 3)`."""
    f = (width_px / 2) / math.tan(fov / 2)
    u = np.arange(width_px) + 0.5 - width_px / 2
    v = np.arange(height_px) + 0.5 - height_px / 2
    uu, vv = np.meshgrid(u, v)
    rays = np.stack([np.full_like(uu, f), -uu, -vv], axis=-1)
    return rays / np.linalg.norm(rays, axis=-1, keepdims=True)


def _yaw(vectors, yaw: float):
    c, s = math.cos(yaw), math.sin(yaw)
    x, y = vectors[..., 0], vectors[..., 1]
    out = vectors.copy()
    out[..., 0], out[..., 1] = c * x - s * y, s * x + c * y
    return out


def _hit_box(origin, rays, width, height, length):
    """Distance along each ray to the first of walls/floor/ceiling; inf past the open end."""
    dist = np.full(rays.shape[:-1], np.inf)
    normal_axis = np.zeros(rays.shape[:-1], dtype=np.int64)
    planes = [(1, width / 2), (1, -width / 2)]
    if rays.shape[-1] == 3:
        planes += [(2, 0.0), (2, height)]
    with np.errstate(divide="ignore", invalid="ignore"):
        for axis, level in planes:
            t = (level - origin[axis]) / rays[..., axis]
            hit = (t > 1e-9) & (t < dist)
            dist = np.where(hit, t, dist)
            normal_axis = np.where(hit, axis, normal_axis)
    x_end = origin[0] + dist * rays[..., 0]
    return np.where(x_end > length, np.inf, dist), normal_axis


def tunnel_frame(
    width_px: int = PAPER.image_width, height_px: int = PAPER.image_height, *,
    yaw: float = 0.0, offset: float = 0.0,
    altitude: float = 1.0, tunnel_width: float = 3.5, tunnel_height: float = 3.0,
    length: float = 30.0, fov: float = PAPER.camera_fov, dust: float = 0.05,
    noise: float = 0.01, seed: int = 0,
) -> np.ndarray:
    """An RGB uint8 frame lit only by a light at the camera: inverse-square, cosine, dust.

    Intensity: L = albedo * cos(incidence) / D^2 (scaled so a wall 1.5 m away reads ~0.8),
    attenuated by T = exp(-dust * D) with a little airlight (eqs. 1-2), gamma 1/2.2 and
    Gaussian noise. The open end returns no light: far = dark.
    """
    rays = _yaw(_camera_rays(width_px, height_px, fov), yaw)
    origin = np.array([0.0, offset, altitude])
    dist, axis = _hit_box(origin, rays, tunnel_width, tunnel_height, length)
    cos_inc = np.abs(np.take_along_axis(rays, axis[..., None], -1)[..., 0])
    rng = np.random.default_rng(seed)
    albedo = 0.6 + 0.1 * rng.standard_normal(dist.shape).clip(-2, 2)
    with np.errstate(divide="ignore", invalid="ignore"):
        radiance = np.where(np.isfinite(dist), albedo * cos_inc * (1.5 / dist) ** 2, 0.0)
    transmission = np.exp(-dust * np.where(np.isfinite(dist), dist, 1e3))
    grey = radiance * transmission + 0.003 * (1 - transmission)  # faint LED backscatter
    grey = np.clip(grey, 0, 1) ** (1 / 2.2) + noise * rng.standard_normal(grey.shape)
    grey = np.clip(grey, 0, 1)
    tint = np.array([1.0, 0.97, 0.9])  # warm LEDs on grey rock
    return np.round(255 * np.clip(grey[..., None] * tint, 0, 1)).astype(np.uint8)


def tunnel_scan(
    n_beams: int = 360, *, yaw: float = 0.0, offset: float = 0.0, tunnel_width: float = 3.5,
    length: float = 30.0, range_max: float = PAPER.range_max, noise: float = 0.0, seed: int = 0,
):
    """A 2D scan at the MAV's height: (ranges, angles), body-frame CCW angles from -pi.

    Beams that hit nothing within range_max (down the tunnel, or behind it) read +inf,
    the ROS convention for "no return".
    """
    angles = (-math.pi + 2 * math.pi * np.arange(n_beams) / n_beams).astype(np.float32)
    rays = _yaw(np.stack([np.cos(angles), np.sin(angles)], -1).astype(np.float64), yaw)
    dist, _ = _hit_box(np.array([0.0, offset]), rays, tunnel_width, 0.0, length)
    behind = (rays[..., 0] < 0) & ~np.isfinite(dist)
    dist = np.where(behind, np.inf, dist)
    rng = np.random.default_rng(seed)
    ranges = dist + noise * rng.standard_normal(dist.shape)
    return np.where(ranges > range_max, np.inf, ranges).astype(np.float32), angles


def vanishing_point_x(width_px: int = PAPER.image_width, *, yaw: float = 0.0,
                      fov: float = PAPER.camera_fov) -> float:
    """Image x (px) of the tunnel axis at infinity: where the open end appears."""
    f = (width_px / 2) / math.tan(fov / 2)
    return width_px / 2 + f * math.tan(yaw)
