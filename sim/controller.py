"""Velocity + altitude + yaw-rate tracking for the MAV, in JAX: the stand-in for the NMPC.

Cascaded, like the paper's stack (section 4): the outer loop turns velocity and altitude
errors into a tilt and a collective thrust, both saturated; the inner loop turns attitude
and yaw-rate errors into body torques, saturated by the actuators' ctrlrange. The
actuators add a first-order lag (`sim.world.ACTUATOR_LAG`).

References follow the paper: vx = 0.5 m/s, vy = 0 (plus an optional potential-field push
away from the walls), z = 1 m above the floor, and the estimator's yaw rate.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp

from jaxheading.pytree import check_in_range, pytree_dataclass
from jaxheading.sim import world as _world

__all__ = ["ControllerParams", "Command", "control", "euler_zyx"]

G = 9.81


@pytree_dataclass
class ControllerParams:
    """Gains (SI); the defaults fly the 1.5 kg MAV stably at 100 Hz. Each given as a plain
    number must be finite and > 0 (ValueError naming it): a zero or negative gain or limit
    does not fly, it falls or diverges. The tilt stays below 90 degrees."""

    k_vel: float = 1.5  # 1/s, velocity error -> acceleration
    accel_max: float = 2.0  # m/s^2, horizontal acceleration limit
    tilt_max: float = 0.35  # rad (20 deg) tilt saturation
    k_z: float = 9.0  # 1/s^2 altitude stiffness
    d_z: float = 4.5  # 1/s altitude damping
    k_att: float = 1.2  # N m / rad
    d_att: float = 0.22  # N m s / rad
    k_yaw: float = 0.4  # N m s / rad, yaw-rate tracking

    def __post_init__(self):
        for f in dataclasses.fields(self):
            hi = math.pi / 2 if f.name == "tilt_max" else math.inf
            check_in_range("ControllerParams", f.name, getattr(self, f.name), 0.0, hi, False)


@pytree_dataclass
class Command:
    """References for one control step: body-frame velocity, altitude above floor, yaw rate."""

    vx: jax.Array
    vy: jax.Array
    altitude: jax.Array
    yaw_rate: jax.Array


def euler_zyx(quat):
    """(roll, pitch, yaw) of a MuJoCo (w, x, y, z) quaternion, ZYX convention."""
    w, x, y, z = quat[0], quat[1], quat[2], quat[3]
    roll = jnp.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = jnp.arcsin(jnp.clip(2 * (w * y - z * x), -1.0, 1.0))
    yaw = jnp.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return roll, pitch, yaw


def control(params: ControllerParams, qpos, qvel, floor_z, cmd: Command):
    """Actuator controls (thrust, roll, pitch, yaw torques), shape (4,).

    qpos/qvel are the MAV's free-joint coordinates: position and quaternion, world linear
    velocity and body angular velocity (MuJoCo's convention).
    """
    roll, pitch, yaw = euler_zyx(qpos[3:7])
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    v_world = qvel[0:3]
    # Velocity in the yaw-aligned frame (the optical-flow frame of the real MAV).
    vx = c * v_world[0] + s * v_world[1]
    vy = -s * v_world[0] + c * v_world[1]
    ax = jnp.clip(params.k_vel * (cmd.vx - vx), -params.accel_max, params.accel_max)
    ay = jnp.clip(params.k_vel * (cmd.vy - vy), -params.accel_max, params.accel_max)
    # Positive pitch tips the nose down (x toward -z): thrust then pushes +x.
    pitch_ref = jnp.clip(jnp.arctan2(ax, G), -params.tilt_max, params.tilt_max)
    roll_ref = jnp.clip(-jnp.arctan2(ay, G), -params.tilt_max, params.tilt_max)
    z_err = floor_z + cmd.altitude - qpos[2]
    az = params.k_z * z_err - params.d_z * v_world[2]
    tilt = jnp.maximum(jnp.cos(roll) * jnp.cos(pitch), 0.5)  # never divide by ~0
    thrust = jnp.clip(_world.MAV_MASS * (G + az) / tilt, 0.0, _world.THRUST_MAX)
    omega = qvel[3:6]
    tau_x = params.k_att * (roll_ref - roll) - params.d_att * omega[0]
    tau_y = params.k_att * (pitch_ref - pitch) - params.d_att * omega[1]
    tau_z = params.k_yaw * (cmd.yaw_rate - omega[2])
    tmax = jnp.asarray(_world.TORQUE_MAX)
    torque = jnp.clip(jnp.stack([tau_x, tau_y, tau_z]), -tmax, tmax)
    return jnp.concatenate([thrust[None], torque])
