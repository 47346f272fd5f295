"""Centroid -> yaw-rate mapping (paper section 2.2.4) and the paper's presets.

The paper writes the map as psi_dot = (sx / alpha - 0.5) / beta. We keep its magnitudes
and use REP-103 signs: open space on the right of the image (sx / alpha > 0.5) must turn
the MAV right, which is a NEGATIVE (clockwise) yaw rate. So

    psi_dot = clip(-(sx / alpha - 0.5) / beta, -max_yaw_rate, max_yaw_rate)

With beta = 1.25 the command spans +-0.4 rad/s (the limits of the paper's Fig. 8), with
beta = 2.5 it spans +-0.2 rad/s.
"""

from __future__ import annotations

import jax.numpy as jnp

from jaxheading.params import settings_hold
from jaxheading.runtime import conventions, schema

# The paper's presets live in the settings schema; these names are kept for callers.
_LIDAR = schema.METHODS["lidar"]
IMAGE_WIDTH, IMAGE_HEIGHT = schema.PAPER.image_width, schema.PAPER.image_height
BETA_DEPTH = schema.METHODS["depth"].setting("beta").default  # method a
BETA_CONTOUR = schema.METHODS["contour"].setting("beta").default  # method b
BETA_CNN = schema.METHODS["cnn"].setting("beta").default  # method c
THETA_GEOM = _LIDAR.setting("theta_geom").default  # method d
CENTRE_SECTOR = _LIDAR.setting("centre_sector").default
LEFT_SECTOR = _LIDAR.setting("left_sector").default
RIGHT_SECTOR = _LIDAR.setting("right_sector").default
RANGE_MIN, RANGE_MAX = schema.PAPER.range_min, schema.PAPER.range_max
MAX_YAW_RATE = _LIDAR.setting("max_yaw_rate").default  # rad/s; section 2.3's [-1, 1]

_TINY = conventions.TINY


def centroid_to_yaw_rate(sx, alpha=IMAGE_WIDTH, beta=BETA_CONTOUR, max_yaw_rate=MAX_YAW_RATE):
    """Yaw-rate command (rad/s, REP-103: + turns left) from a centroid's image x.

    Args:
      sx: centroid x in pixels (continuous coordinates, image centre at alpha / 2); any shape.
      alpha: normalisation, the image width in pixels (paper: 640).
      beta: gain divisor, > 0; the command spans +-0.5 / beta before clipping.
      max_yaw_rate: symmetric clip, rad/s.
    Returns:
      psi_dot with the broadcast shape of the inputs, float32; 0 (no command) where `sx` is
      not finite or a setting given as an array or tracer is out of its range (a NaN or
      negative beta, a negative max_yaw_rate), which as plain numbers are a SettingError.
      The map has no valid flag: the estimators' `valid` says whether a centroid was found.
    """
    schema.check_rate(alpha, beta, max_yaw_rate)
    if isinstance(sx, (str, bytes, bool)) or jnp.asarray(sx).dtype == bool:
        raise TypeError(f"sx must be a number or an array of numbers, got {sx!r}"[:200])
    sx = jnp.asarray(sx, jnp.float32)
    rules = schema.METHODS["contour"]
    holds = jnp.isfinite(sx)
    for name, value in (("alpha", alpha), ("beta", beta), ("max_yaw_rate", max_yaw_rate)):
        holds = holds & rules.setting(name).holds(value, jnp)
    s = sx / jnp.maximum(jnp.asarray(alpha, jnp.float32), _TINY)
    rate = -(s - 0.5) / jnp.maximum(jnp.asarray(beta, jnp.float32), _TINY)
    return jnp.where(holds, jnp.clip(rate, -max_yaw_rate, max_yaw_rate), 0.0)


def gate(rate, valid, params):
    """(yaw_rate, valid) as every estimator returns them: the rate where valid, else 0.

    A rate that is not finite, or `params` with a traced setting out of its range, is no
    command either: gains given as arrays (traced, vmapped) cannot be refused when the
    params are made, and a NaN beta, a theta_geom <= 0 or an inf max_yaw_rate would
    otherwise come out as a valid NaN or a constant full turn (`params.settings_hold`).
    """
    valid = valid & jnp.isfinite(rate) & settings_hold(params)
    return jnp.where(valid, rate, 0.0), valid
