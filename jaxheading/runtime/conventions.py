"""Numbers and rules the JAX estimators and their NumPy twins must share to decide alike.

NumPy-free: imported by both sides (the JAX modules sit above the runtime); a rule takes
its array namespace `xp` (numpy or jax.numpy).
"""

import math

GREY_WEIGHTS = (9798, 19235, 3735)  # BT.601 luma in 15-bit fixed point, as OpenCV >= 5
GREY_SHIFT = 15
TINY = 1e-12  # keeps divisors (alpha, beta, theta_geom) positive
EDGE_TOL = 1e-5  # rad: a beam this close to a sector edge is on it, whatever the rounding
BIG = 1e9  # sorts excluded beams to the end of a median window; finite, so no inf * 0
# The lidar sum vector d points nowhere, and the scan is not valid, unless
# |d_x| + |d_y| > MIN_VECTOR + CANCEL * (sum of the ranges it adds up). Exactly 0 is not
# enough: beams that cancel (one at +90 deg, one at -90) leave float32 rounding of cos(pi/2)
# (4e-8 per metre), which pointed d backwards and gave a full-rate turn; and XLA's CPU
# flushes subnormal products to 0 where NumPy keeps them.
MIN_VECTOR = 1e-6  # m
CANCEL = 1e-4
# float32's smallest normal number. XLA's CPU reads smaller (subnormal) values as 0 in some
# ops and not in others, NumPy never: both sides flush ranges and limits below it to 0.
FLT_MIN = 2.0**-126  # 1.18e-38
# Input limits, checked before anything is allocated for an input: the Otsu sums stay
# exact in int32 up to 255 * 8.4e6 pixels, and no 2D lidar sends more beams per scan.
MAX_PIXELS = 8_000_000
MAX_BEAMS = 65_536
# m: a range limit a message sends is not a 2D lidar's beyond this (and float32 sums of
# MAX_BEAMS such ranges stay finite, so JAX and NumPy still agree).
MAX_RANGE = 1e4
# A float frame holds [0, 1]. One with a pixel beyond that by more than half a grey level
# (a frame of 0..255 floats, an HDR render, a sign error) is no measurement: clipped to
# [0, 1] it read as a white frame, and still gave a valid heading.
PIXEL_SLACK = 0.5 / 255


def is_float(dtype) -> bool:
    """A float dtype, bfloat16 (ml_dtypes', which NumPy files under kind 'V') included:
    both sides compute any float input in float32."""
    return dtype.kind == "f" or dtype.name == "bfloat16"


def refuse_masked(values, name: str) -> None:
    """TypeError for a NumPy masked array: converted, its mask was dropped without a word
    and the masked values were read as measurements."""
    if type(values).__name__ == "MaskedArray":
        raise TypeError(f"{name} is a masked array: fill it first (NaN for a beam or pixel "
                        f"that is no measurement)")


def usable_pixels(image, xp):
    """Per pixel of a float frame, judged in float32: finite and in [0, 1] up to
    PIXEL_SLACK."""
    x = xp.asarray(image, xp.float32)  # no copy of a float32 frame
    return xp.isfinite(x) & (x >= -PIXEL_SLACK) & (x <= 1 + PIXEL_SLACK)


# rad: a scan's beam angles lie within one turn of 0 and span at most one turn (its last beam
# may repeat its first), as `ros.check_sweep` asks of a LaserScan's fields. Angles past that
# are no 2D lidar's (degrees, most often: -180..180 read as radians wrap onto beams they are
# not and still gave a valid, wrong rate).
TURN = 2 * math.pi
TURN_SLACK = 1e-5


def sweep_angles_ok(angles, aimed, xp):
    """Whether the `aimed` (finite) angles of a scan `(N,)` make a 2D lidar's sweep:
    each within TURN of 0 and all within one TURN of each other (+ TURN_SLACK)."""
    big = xp.asarray(1e30, angles.dtype)
    lo = xp.min(xp.where(aimed, angles, big))
    hi = xp.max(xp.where(aimed, angles, -big))
    near = xp.all(xp.where(aimed, xp.abs(angles) <= TURN + TURN_SLACK, True))
    return near & ((hi - lo <= TURN + TURN_SLACK) | ~xp.any(aimed))


def flush_subnormal(x, xp):
    """x with |x| < FLT_MIN set to 0 (NaN and inf pass)."""
    return xp.where(xp.abs(x) < FLT_MIN, xp.zeros((), x.dtype), x)


def _huge_as_inf(v):
    """A Python int beyond float64 (10**400) as inf, untrusted like any inf, where the
    conversion to float32 would raise OverflowError; anything else as it is."""
    if isinstance(v, int) and not isinstance(v, bool) and abs(v) >= 2**1024:
        return float("inf") if v > 0 else float("-inf")
    return v


def scan_limits(range_min, range_max, fallback_min, fallback_max, xp):
    """The (range_min, range_max) a scan is judged by, as float32 `xp` scalars.

    A message's limit (a LaserScan's, or one passed with a scan) is used only if it is
    finite and in [0, MAX_RANGE]; a missing (None) or untrustworthy one is replaced by the
    fallback's
    (the bundle's or the params'). If the pair is then not min < max, both limits come from
    the fallback. Subnormal values count as 0 (`flush_subnormal`). So a message can narrow
    or widen the limits but never turn them into nonsense (a negative range_max would make
    every return "open space" behind the MAV).
    """
    f32 = lambda v: flush_subnormal(xp.asarray(_huge_as_inf(v), xp.float32), xp)
    lo_f, hi_f = f32(fallback_min), f32(fallback_max)
    lo = lo_f if range_min is None else f32(range_min)
    hi = hi_f if range_max is None else f32(range_max)
    trusted = lambda v: xp.isfinite(v) & (v >= 0) & (v <= MAX_RANGE)
    lo = xp.where(trusted(lo), lo, lo_f)
    hi = xp.where(trusted(hi), hi, hi_f)
    ordered = lo < hi
    return xp.where(ordered, lo, lo_f), xp.where(ordered, hi, hi_f)
