"""The RPLidar A2 on top of the MAV, cast with `mjx.ray` against the tunnel's geoms.

Ranges come from `sim.rays.trace_rays`, so they are differentiable in the MAV's pose
(the gradient path of the tuners) also in tunnels with pipes.

360 beams, body-frame CCW angles from -pi (REP-103), 0.15-12 m, 10 Hz. The device's
range noise grows with distance; a beam with no echo within 12 m, one closer than
0.15 m, or a random dropout is reported as 0, the RPLidar's own "invalid" code, which
`jaxheading.lidar_heading` reads as "no return" (open space at range_max).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from mujoco import mjx

from jaxheading.pytree import pytree_dataclass, static_field
from jaxheading.runtime.schema import PAPER
from jaxheading.sim.rays import trace_rays

__all__ = ["LidarSensor", "beam_angles", "lidar_scan", "sensor_pose"]


@pytree_dataclass
class LidarSensor:
    """RPLidar A2 model. noise: 1-sigma range noise as a fraction of range (datasheet ~1%)."""

    range_min: float = PAPER.range_min
    range_max: float = PAPER.range_max
    noise: float = 0.01
    dropout: float = 0.02  # probability that a beam reads 0
    n_beams: int = static_field(PAPER.lidar_beams)
    rate_hz: float = static_field(PAPER.lidar_hz)


def beam_angles(n_beams: int = PAPER.lidar_beams):
    return -jnp.pi + 2 * jnp.pi * jnp.arange(n_beams, dtype=jnp.float32) / n_beams


def quat_to_mat(quat):
    """Rotation matrix of a (w, x, y, z) unit quaternion."""
    w, x, y, z = quat[0], quat[1], quat[2], quat[3]
    return jnp.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def sensor_pose(qpos, offset):
    """World position and rotation of a sensor at body-frame `offset`, from the free joint."""
    rot = quat_to_mat(qpos[3:7])
    return qpos[:3] + rot @ jnp.asarray(offset, jnp.float32), rot


def lidar_scan(world, sensor: LidarSensor, d: mjx.Data, qpos, key):
    """One scan: ranges (n_beams,) as the device reports them (0 = invalid), and the truth.

    `key` drives the noise and the dropouts; pass `noise=0, dropout=0` for exact ranges.
    """
    from jaxheading.sim.world import LIDAR_OFFSET

    origin, rot = sensor_pose(qpos, LIDAR_OFFSET)
    angles = beam_angles(sensor.n_beams)
    body_dirs = jnp.stack([jnp.cos(angles), jnp.sin(angles), jnp.zeros_like(angles)], -1)
    rng, _, hit = trace_rays(world, d, origin, body_dirs @ rot.T)
    truth = jnp.where(hit, rng, jnp.inf)
    k_noise, k_drop = jax.random.split(key)
    finite = jnp.where(hit, rng, 0.0)
    noisy = finite * (1.0 + sensor.noise * jax.random.normal(k_noise, truth.shape))
    dropped = jax.random.uniform(k_drop, truth.shape) < sensor.dropout
    invalid = (~hit | (noisy > sensor.range_max) | (noisy < sensor.range_min)
               | dropped)
    return jnp.where(invalid, 0.0, noisy), truth
