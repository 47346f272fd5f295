"""Method d: 2D-lidar vector geometry (paper section 2.3).

    d_c = sum_{theta_i in centre} r_i [cos theta_i, sin theta_i]   (likewise d_l, d_r)
    psi_dot = angle(d_l + d_c + d_r) / theta_geom, clipped to +-max_yaw_rate

Angles are body-frame, counter-clockwise from +x (REP-103), so the left sector holds
positive angles and a scan that is open on the left gives a positive (left) yaw rate.
A beam on a shared sector edge (within 1e-5 rad, so float rounding of 90 degrees or of
a [0, 2 pi) scan cannot move it) counts once: centre first, then left, then right.

Invalid-return policy (one rule for every input path):
  - "no return": +inf, exactly 0 (the RPLidar's own code for no echo) or r > range_max
    counts as open space at range_max;
  - excluded: NaN, negative values (-inf included), 0 < r < range_min, and any beam whose
    angle is NaN or +-inf (it has no direction); they add nothing and do not vote in the
    median. Subnormal ranges and limits (below 1.2e-38) count as 0.
A scan with no usable beam in the three sectors, or whose beams cancel (|d| within
`conventions.MIN_VECTOR` + `CANCEL` x the sum of their ranges: no direction, only
rounding), or whose finite angles are no 2D lidar's sweep (one beyond one turn of 0, or
all spanning more than one turn: degrees, most often; `conventions.sweep_angles_ok`),
gives yaw_rate 0 and valid=False.
Limits that come with a message (`lidar_heading_laserscan`) pass through
`conventions.scan_limits` first, as in the NumPy runtime: a limit that is not finite and in
[0, 1e4] m is replaced by the params', and a pair that is not min < max by the params'.

The optional median filter (paper section 4.4) runs over `median_window` neighbouring
beams in index order (wrapping around, as a 360-degree scan does); excluded beams do not
vote, and a beam whose whole window is excluded stays excluded.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from jaxheading import rate as _rate
from jaxheading._image import as_float32
from jaxheading.params import check_params, params_class
from jaxheading.pytree import pytree_dataclass
from jaxheading.runtime import conventions, ros

__all__ = ["LidarParams", "LidarResult", "lidar_heading", "lidar_heading_laserscan"]

_EDGE_TOL, _BIG, _MIN_VECTOR = conventions.EDGE_TOL, conventions.BIG, conventions.MIN_VECTOR


LidarParams = params_class("lidar")  # every field, default and check: the schema's


@pytree_dataclass
class LidarResult:
    """Per scan: yaw_rate (rad/s), valid, the sector vectors (m, body frame) and their sum.

    `sx, sy` are the components of d_sum (x forward, y left) and `heading` its angle, so
    the lidar result has the same leading fields as the camera ones.
    """

    sx: jax.Array
    sy: jax.Array
    yaw_rate: jax.Array
    valid: jax.Array
    heading: jax.Array
    d_centre: jax.Array  # (2,)
    d_left: jax.Array
    d_right: jax.Array
    n_beams: jax.Array  # usable beams inside the three sectors


def _wrap_angle(a):
    """Angle to [-pi, pi)."""
    return a - 2.0 * jnp.pi * jnp.floor((a + jnp.pi) / (2.0 * jnp.pi))


def _apply_policy(params, ranges, aimed):
    """(effective range, usable mask) under the module's invalid-return policy; `aimed`
    marks the beams with a finite angle."""
    flush = lambda x: conventions.flush_subnormal(jnp.asarray(x, ranges.dtype), jnp)
    ranges, lo, hi = flush(ranges), flush(params.range_min), flush(params.range_max)
    no_return = (ranges == jnp.inf) | (ranges == 0.0) | (ranges > hi)
    usable = (no_return | ((ranges >= lo) & (ranges <= hi))) & aimed
    # Sanitise before any arithmetic so NaN/inf never reach a product (gradient safety).
    r = jnp.where(usable, jnp.where(no_return, hi, ranges), 0.0)
    return r, usable


_RANKED_WINDOW = 15  # windows up to this many beams pick their median by ranks, wider by a sort


def _masked_median(values, mask, window: int):
    """Median over a circular index window of `window` beams; excluded beams do not vote.

    The window's slots are the scan rolled by -half..half beams, excluded beams valued _BIG
    (after every voter). Up to `_RANKED_WINDOW` beams the two middle order statistics are
    picked by rank, not by a sort: a slot's rank is how many slots come before it (a
    smaller value, or an equal one in an earlier slot), window^2 elementwise comparisons
    that fuse with the rest of the scan. On an H100 this ran the lidar closed loop at
    50.8 M drone-steps/s, against 24 M with XLA's GPU sort of 5-value rows and 38.8 M with
    the same ranks over a gathered (beams, window, window) array (BENCHMARKS.md, "the
    lidar's median by ranks")."""
    half = window // 2
    slots = range(-half, half + 1)
    voting = [jnp.roll(mask, -k, axis=-1) for k in slots]
    v = [jnp.where(m, jnp.roll(values, -k, axis=-1), _BIG)
         for m, k in zip(voting, slots, strict=True)]
    count = sum(m.astype(jnp.int32) for m in voting)
    lo = jnp.clip((count - 1) // 2, 0, window - 1)
    hi = jnp.clip(count // 2, 0, window - 1)
    if window <= _RANKED_WINDOW:
        rank = [sum(((v[j] <= v[i]) if j < i else (v[j] < v[i])).astype(jnp.int32)
                    for j in range(window) if j != i) for i in range(window)]
        take = lambda k: sum(jnp.where(r == k, x, 0.0) for r, x in zip(rank, v, strict=True))
    else:
        ordered = jnp.sort(jnp.stack(v, axis=-1), axis=-1)
        take = lambda k: jnp.take_along_axis(ordered, k[..., None], axis=-1)[..., 0]
    med = 0.5 * (take(lo) + take(hi))
    keep = count > 0
    return jnp.where(keep, med, 0.0), keep


def _lidar_core(params: LidarParams, ranges, angles) -> LidarResult:
    aimed = jnp.isfinite(angles)
    r, usable = _apply_policy(params, ranges, aimed)
    if params.median_window > 1:
        r, usable = _masked_median(r, usable, params.median_window)
        usable &= aimed  # the median fills a range, never a direction
    # 0 * cos(NaN) would be NaN and spoil its whole sector sum: no NaN angle goes further.
    theta = _wrap_angle(jnp.where(aimed, angles, 0.0))

    def inside(sector):
        lo, hi = sector
        return (theta >= lo - _EDGE_TOL) & (theta <= hi + _EDGE_TOL)

    in_c = inside(params.centre_sector)
    in_l = inside(params.left_sector) & ~in_c
    in_r = inside(params.right_sector) & ~in_c & ~in_l
    xy = jnp.stack([r * jnp.cos(theta), r * jnp.sin(theta)], axis=-1)  # (N, 2)

    def sector_sum(member):
        w = (member & usable).astype(xy.dtype)
        return (w[:, None] * xy).sum(0)

    d_c, d_l, d_r = sector_sum(in_c), sector_sum(in_l), sector_sum(in_r)
    d = d_c + d_l + d_r
    counted = (in_c | in_l | in_r) & usable
    n_beams = counted.sum()
    noise = _MIN_VECTOR + conventions.CANCEL * jnp.where(counted, r, 0.0).sum()
    nonzero = (jnp.abs(d[0]) + jnp.abs(d[1])) > noise  # else d is rounding, not a direction
    valid = (n_beams > 0) & nonzero & conventions.sweep_angles_ok(angles, aimed, jnp)
    # atan2 has no gradient at (0, 0): swap in (1, 0) before calling it, not after.
    heading = jnp.arctan2(jnp.where(nonzero, d[1], 0.0), jnp.where(nonzero, d[0], 1.0))
    theta_geom = jnp.maximum(jnp.asarray(params.theta_geom, jnp.float32), conventions.TINY)
    rate, valid = _rate.gate(
        jnp.clip(heading / theta_geom, -params.max_yaw_rate, params.max_yaw_rate), valid, params)
    return LidarResult(
        sx=d[0], sy=d[1], yaw_rate=rate, valid=valid, heading=heading,
        d_centre=d_c, d_left=d_l, d_right=d_r, n_beams=n_beams,
    )


def _broadcasts_to(shape, target) -> bool:
    try:
        return np.broadcast_shapes(shape, target) == tuple(target)
    except ValueError:
        return False


def lidar_heading(params: LidarParams, ranges, angles) -> LidarResult:
    """Yaw-rate command from a 2D scan (method d); jittable, differentiable in `ranges`.

    Args:
      params: `LidarParams` (paper presets by default).
      ranges: `(..., N)` float ranges in metres (integers are cast to float32; bools and
        complex numbers raise TypeError, as in the runtime); leading dims are a batch.
      angles: `(N,)` or `(..., N)` body-frame CCW beam angles in radians, likewise.
    Returns:
      `LidarResult` whose fields carry the leading batch dims of `ranges`.
    """
    check_params(params, "lidar")
    for name, values in (("ranges", ranges), ("angles", angles)):
        conventions.refuse_masked(values, name)
        if isinstance(values, np.ndarray):  # before JAX's own conversion error
            ros.check_numbers(values.dtype, name)
    ranges, angles = as_float32(ranges), as_float32(angles)
    for name, values in (("ranges", ranges), ("angles", angles)):
        if not jnp.issubdtype(values.dtype, jnp.floating):  # bfloat16 is a float here
            ros.check_numbers(values.dtype, name)  # the runtime's rule: no bools, no complex
    # float32 whatever came (float16 and bfloat16 too): the runtime computes in float32,
    # and a float16 scan's sums were 1.6e-4 rad/s off its
    ranges = ranges.astype(jnp.float32)
    if ranges.ndim < 1 or ranges.shape[-1] < 1:
        raise ValueError(f"ranges must be (..., N) with N >= 1, got shape {ranges.shape}")
    if angles.ndim < 1 or not _broadcasts_to(angles.shape, ranges.shape):
        raise ValueError(f"angles must be (N,) or (..., N) matching ranges {ranges.shape}, "
                         f"got shape {angles.shape}")
    if params.median_window > ranges.shape[-1]:
        raise ValueError(f"median_window {params.median_window} exceeds the "
                         f"{ranges.shape[-1]} beams of the scan")
    lead = ranges.shape[:-1]
    angles = jnp.broadcast_to(angles.astype(jnp.float32), ranges.shape)
    n = ranges.shape[-1]
    out = jax.vmap(lambda r, a: _lidar_core(params, r, a))(
        ranges.reshape(-1, n), angles.reshape(-1, n))
    return jax.tree.map(lambda a: a.reshape(lead + a.shape[1:]), out)


def lidar_heading_laserscan(params: LidarParams, ranges, angle_min, angle_increment,
                            range_min=None, range_max=None) -> LidarResult:
    """`lidar_heading` from `sensor_msgs/LaserScan` fields.

    The beam angles are angle_min + i * angle_increment (CCW, REP-103: a clockwise RPLidar
    must be converted by its adapter first). Given as Python numbers they must make a 2D
    lidar's sweep, as the NumPy adapter requires (`ros.check_sweep`: ValueError otherwise);
    traced ones that are not finite leave every beam without a direction, so valid=False.
    `range_min`/`range_max`, when given, replace the params' limits, as the message's own
    limits describe its sensor, under `conventions.scan_limits`: a limit that is not finite
    and in [0, 1e4] m is ignored, and a pair that is not min < max gives way to the params'.
    They may be traced (a batch of messages under vmap).
    """
    ranges = as_float32(ranges)
    if ranges.ndim < 1:
        raise ValueError(f"ranges must be (..., N), got shape {ranges.shape}")
    n = ranges.shape[-1]
    # the runtime's rule for every value known now (NumPy and JAX scalars and arrays);
    # traced ones are unchecked
    if not any(isinstance(v, jax.core.Tracer) for v in (angle_min, angle_increment)):
        for start, step in np.broadcast(np.asarray(angle_min), np.asarray(angle_increment)):
            ros.check_sweep(float(start), float(step), n)
    angles = angle_min + angle_increment * jnp.arange(n, dtype=jnp.float32)
    if range_min is not None or range_max is not None:
        lo, hi = conventions.scan_limits(range_min, range_max, params.range_min,
                                         params.range_max, jnp)
        params = params.replace(range_min=lo, range_max=hi)
    return lidar_heading(params, ranges, angles)


def beam_angles(n: int = 360, start: float = -math.pi) -> np.ndarray:
    """`n` evenly spaced CCW beam angles covering a full turn from `start` (radians)."""
    return (start + 2 * math.pi * np.arange(n) / n).astype(np.float32)
