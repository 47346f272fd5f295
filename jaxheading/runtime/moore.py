"""Moore-neighbour tracing of a region's outer boundary (paper section 2.2.2, eqs. 5-6).

NumPy only: it runs on the host for overlays and in the onboard runtime.
"""

from __future__ import annotations

import numpy as np

__all__ = ["moore_boundary"]

# The 8 Moore neighbours clockwise on screen (y down), starting west: (dx, dy).
_RING = ((-1, 0), (-1, -1), (0, -1), (1, -1), (1, 0), (1, 1), (0, 1), (-1, 1))


def moore_boundary(mask) -> np.ndarray:
    """Ordered outer boundary of the 8-connected region holding the first set pixel.

    Args:
      mask: `(H, W)` bool array; the region to trace is the component of its first pixel in
        raster order (pass a mask of one component, e.g. `ContourResult.mask`).
    Returns:
      `(N, 2)` int array of (x, y) pixel indices, clockwise on screen, each boundary pixel
      once per visit (a one-pixel-wide part is walked on both sides). Empty mask -> (0, 2).

    The walk starts at the first pixel in raster order, entered from the west, and stops
    when it re-enters the start pixel from the same side (Jacob's stopping criterion).
    """
    mask = np.asarray(mask, dtype=bool)
    if mask.ndim != 2:
        raise ValueError(f"mask must be (H, W), got shape {mask.shape}")
    ys, xs = np.nonzero(mask)
    if ys.size == 0:
        return np.zeros((0, 2), dtype=np.int64)
    padded = np.pad(mask, 1)
    start = (int(xs[0]) + 1, int(ys[0]) + 1)  # first pixel in raster order, padded coords
    points = [start]
    current, back = start, 0  # we came from its west neighbour (ring index 0), background
    first_exit = None
    while True:
        for step in range(1, 9):
            k = (back + step) % 8
            dx, dy = _RING[k]
            nxt = (current[0] + dx, current[1] + dy)
            if padded[nxt[1], nxt[0]]:
                break
        else:  # an isolated pixel
            break
        # The background cell checked just before `nxt`, seen from `nxt`, is the new backtrack.
        pdx, pdy = _RING[(k - 1) % 8]
        prev_bg = (current[0] + pdx, current[1] + pdy)
        back = _RING.index((prev_bg[0] - nxt[0], prev_bg[1] - nxt[1]))
        if current == start:
            if first_exit is None:
                first_exit = nxt
            elif nxt == first_exit:
                break  # the walk repeats from here
        current = nxt
        points.append(current)
    if len(points) > 1 and points[-1] == start:
        points.pop()
    return np.asarray(points, dtype=np.int64) - 1
