"""Centroid -> yaw-rate mapping (paper section 2.2.4) and the paper's presets.

The paper writes the map as psi_dot = (sx / alpha - 0.5) / beta. We keep its magnitudes
and use REP-103 signs: open space on the right of the image (sx / alpha > 0.5) must turn
the MAV right, which is a NEGATIVE (clockwise) yaw rate. So

    psi_dot = clip(-(sx / alpha - 0.5) / beta, -max_yaw_rate, max_yaw_rate)

With beta = 1.25 the command spans +-0.4 rad/s (the limits of the paper's Fig. 8), with
beta = 2.5 it spans +-0.2 rad/s.
"""

from __future__ import annotations

import math

import jax.numpy as jnp

# Paper presets (section 4 and Table 1); estimators default to these.
IMAGE_WIDTH = 640  # alpha: the PlayStation Eye's image width, px
IMAGE_HEIGHT = 480
BETA_DEPTH = 1.25  # method a
BETA_CONTOUR = 2.5  # method b
BETA_CNN = 2.5  # method c
THETA_GEOM = math.pi / 3  # method d
CENTRE_SECTOR = (-math.pi / 4, math.pi / 4)
LEFT_SECTOR = (math.pi / 4, math.pi / 2)
RIGHT_SECTOR = (-math.pi / 2, -math.pi / 4)
RANGE_MIN = 0.15  # RPLidar A2, m
RANGE_MAX = 12.0
MAX_YAW_RATE = 1.0  # rad/s; section 2.3 bounds the lidar command to [-1, 1]

_TINY = 1e-12


def centroid_to_yaw_rate(sx, alpha=IMAGE_WIDTH, beta=BETA_CONTOUR, max_yaw_rate=MAX_YAW_RATE):
    """Yaw-rate command (rad/s, REP-103: + turns left) from a centroid's image x.

    Args:
      sx: centroid x in pixels (continuous coordinates, image centre at alpha / 2); any shape.
      alpha: normalisation, the image width in pixels (paper: 640).
      beta: gain divisor, > 0; the command spans +-0.5 / beta before clipping.
      max_yaw_rate: symmetric clip, rad/s.
    Returns:
      psi_dot with the broadcast shape of the inputs, float32.
    """
    sx = jnp.asarray(sx, jnp.float32)
    s = sx / jnp.maximum(jnp.asarray(alpha, jnp.float32), _TINY)
    rate = -(s - 0.5) / jnp.maximum(jnp.asarray(beta, jnp.float32), _TINY)
    return jnp.clip(rate, -max_yaw_rate, max_yaw_rate)
