"""The RPLidar A2 on top of the MAV, cast against the tunnel's geoms (`sim.rays`).

Ranges come from `sim.rays.trace_rays`, so they are differentiable in the MAV's pose
(the gradient path of the tuners) also in tunnels with pipes.

360 beams, body-frame CCW angles from -pi (REP-103), 0.15-12 m, 10 Hz. The device's
range noise grows with distance; a beam with no echo within 12 m, one closer than
0.15 m, or a random dropout is reported as 0, the RPLidar's own "invalid" code, which
`jaxheading.lidar_heading` reads as "no return" (open space at range_max).
"""

from __future__ import annotations

import numbers

import jax
import jax.numpy as jnp
from mujoco import mjx

from jaxheading.pytree import check_in_range, is_plain_number, pytree_dataclass, static_field
from jaxheading.runtime.conventions import MAX_BEAMS, MAX_RANGE
from jaxheading.runtime.schema import PAPER
from jaxheading.sim.rays import EXACT, narrow_matmul, scene_of, trace_scene

__all__ = ["LidarSensor", "beam_angles", "lidar_scan", "lidar_scan_scene", "sensor_pose"]

_CUTOFF = 1.5  # casts stop at this multiple of range_max


@pytree_dataclass
class LidarSensor:
    """RPLidar A2 model. noise: 1-sigma range noise as a fraction of range (datasheet ~1%).

    Every number given as a plain number is checked (ValueError naming the field): ranges
    within MAX_RANGE and min < max, noise and dropout in [0, 1], 1 to MAX_BEAMS beams, and
    a scan every whole number of physics steps."""

    range_min: float = PAPER.range_min
    range_max: float = PAPER.range_max
    noise: float = 0.01
    dropout: float = 0.02  # probability that a beam reads 0
    n_beams: int = static_field(PAPER.lidar_beams)
    rate_hz: float = static_field(PAPER.lidar_hz)

    def __post_init__(self):
        from jaxheading.sim.world import TIMESTEP

        for name, lo, hi, lo_ok in (("range_min", 0.0, MAX_RANGE, True),
                                    ("range_max", 0.0, MAX_RANGE, False),
                                    ("noise", 0.0, 1.0, True), ("dropout", 0.0, 1.0, True),
                                    ("rate_hz", 0.0, 1.0 / TIMESTEP, False)):
            check_in_range("LidarSensor", name, getattr(self, name), lo, hi, lo_ok)
        if (is_plain_number(self.range_min) and is_plain_number(self.range_max)
                and not self.range_min < self.range_max):
            raise ValueError(f"LidarSensor.range_min must be below range_max "
                             f"({self.range_max!r}), got {self.range_min!r}")
        steps = 1.0 / (self.rate_hz * TIMESTEP) if is_plain_number(self.rate_hz) else 1.0
        if abs(steps - round(steps)) > 1e-6:  # the sim would tick at another rate
            raise ValueError(f"LidarSensor.rate_hz must be a divisor of the {1 / TIMESTEP:g} Hz "
                             f"physics rate (a scan every whole number of steps), got "
                             f"{self.rate_hz!r}")
        if not (isinstance(self.n_beams, numbers.Integral) and not isinstance(self.n_beams, bool)
                and 1 <= self.n_beams <= MAX_BEAMS):
            raise ValueError(f"LidarSensor.n_beams must be a whole number in [1, {MAX_BEAMS}], "
                             f"got {self.n_beams!r}")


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
    return qpos[:3] + jnp.matmul(rot, jnp.asarray(offset, jnp.float32), precision=EXACT), rot


def lidar_scan_scene(scene, sensor: LidarSensor, qpos, key):
    """One scan of a `sim.rays.Scene` from the MAV pose `qpos`: ranges (n_beams,) as the
    device reports them (0 = invalid), and the truth (inf: no echo within the cut-off).

    `key` drives the noise and the dropouts; pass `noise=0, dropout=0` for exact ranges.
    """
    from jaxheading.sim.world import LIDAR_OFFSET

    origin, rot = sensor_pose(qpos, LIDAR_OFFSET)
    angles = beam_angles(sensor.n_beams)
    body_dirs = jnp.stack([jnp.cos(angles), jnp.sin(angles), jnp.zeros_like(angles)], -1)
    # a return past 1.5 x range_max reads in range only with a -33% range error (33 sigma
    # at the default 1% noise): the cast stops there
    rng, _, hit = trace_scene(scene, origin, narrow_matmul(body_dirs, rot.T),
                              _CUTOFF * sensor.range_max)
    truth = jnp.where(hit, rng, jnp.inf)
    k_noise, k_drop = jax.random.split(key)
    finite = jnp.where(hit, rng, 0.0)
    noisy = finite * (1.0 + sensor.noise * jax.random.normal(k_noise, truth.shape))
    dropped = jax.random.uniform(k_drop, truth.shape) < sensor.dropout
    invalid = (~hit | (noisy > sensor.range_max) | (noisy < sensor.range_min)
               | dropped)
    return jnp.where(invalid, 0.0, noisy), truth


def lidar_scan(world, sensor: LidarSensor, d: mjx.Data, qpos, key):
    """`lidar_scan_scene` on the world's tunnel (`d` unused: the tunnel is static)."""
    return lidar_scan_scene(scene_of(world), sensor, qpos, key)
