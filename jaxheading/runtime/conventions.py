"""Numbers the JAX estimators and their NumPy twins must share to decide alike.

NumPy-free constants, imported by both sides (the JAX modules sit above the runtime).
"""

GREY_WEIGHTS = (9798, 19235, 3735)  # BT.601 luma in 15-bit fixed point, as OpenCV >= 5
GREY_SHIFT = 15
TINY = 1e-12  # keeps divisors (alpha, beta, theta_geom) positive
EDGE_TOL = 1e-5  # rad: a beam this close to a sector edge is on it, whatever the rounding
BIG = 1e9  # sorts excluded beams to the end of a median window; finite, so no inf * 0
# Input limits, checked before anything is allocated for an input: the Otsu sums stay
# exact in int32 up to 255 * 8.4e6 pixels, and no 2D lidar sends more beams per scan.
MAX_PIXELS = 8_000_000
MAX_BEAMS = 65_536
