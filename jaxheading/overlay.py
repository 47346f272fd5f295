"""Overlay figures like the paper's Figs 7 and 9, and a top-down view of a lidar scan.

Host-side NumPy + matplotlib (Agg); results come in as NumPy-converted estimator results.
"""

from __future__ import annotations

import numpy as np

from jaxheading.output import save_figure
from jaxheading.runtime.moore import moore_boundary

__all__ = ["save_contour_overlay", "save_depth_overlay", "save_lidar_overlay"]


def _figure(ncols: int, aspect: float):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, ncols, figsize=(5 * ncols, 5 * aspect), squeeze=False)
    return plt, fig, axes[0]


def _mark(ax, sx, sy, rate):
    ax.plot([sx], [sy], "o", ms=10, mfc="none", mec="red", mew=2.5)
    ax.set_title(f"sx = {sx:.1f} px   yaw rate = {rate:+.3f} rad/s", fontsize=10)
    ax.set_axis_off()


def _save(plt, fig, path):
    fig.tight_layout()
    path = save_figure(fig, path, 100)
    plt.close(fig)
    return path


def save_contour_overlay(path, image, result):
    """The frame with the dark region's outer boundary and box centre in red (cf. Fig. 9)."""
    h, w = image.shape[:2]
    plt, fig, (ax,) = _figure(1, h / w)
    ax.imshow(image, extent=(0, w, h, 0))  # continuous coordinates: centres at i + 0.5
    boundary = moore_boundary(np.asarray(result.mask))
    if len(boundary):
        closed = np.vstack([boundary, boundary[:1]]) + 0.5  # pixel centres
        ax.plot(closed[:, 0], closed[:, 1], "-", color="red", lw=1.2)
    _mark(ax, float(result.sx), float(result.sy), float(result.yaw_rate))
    return _save(plt, fig, path)


def save_depth_overlay(path, image, result):
    """The frame with the far-cluster centroid, beside the DCP depth map (cf. Fig. 7)."""
    h, w = image.shape[:2]
    plt, fig, (ax, ax_depth) = _figure(2, h / w)
    ax.imshow(image, extent=(0, w, h, 0))
    _mark(ax, float(result.sx), float(result.sy), float(result.yaw_rate))
    ax_depth.imshow(np.asarray(result.depth), cmap="gray", extent=(0, w, h, 0))
    _mark(ax_depth, float(result.sx), float(result.sy), float(result.yaw_rate))
    ax_depth.set_title("dark channel depth (far = dark)", fontsize=10)
    return _save(plt, fig, path)


def save_lidar_overlay(path, ranges, angles, result, range_max: float):
    """Top-down scan (x forward = up, y left = left) with the sector vectors and their sum."""
    plt, fig, (ax,) = _figure(1, 1.0)
    r = np.asarray(ranges, dtype=np.float64)
    a = np.asarray(angles, dtype=np.float64)
    finite = np.isfinite(r) & (r > 0)
    # Plot with forward up: screen x = -y_body, screen y = x_body.
    ax.scatter(-r[finite] * np.sin(a[finite]), r[finite] * np.cos(a[finite]), s=3, c="0.3")
    d = {k: np.asarray(getattr(result, k)) for k in ("d_centre", "d_left", "d_right")}
    total = sum(d.values())
    scale = range_max / max(np.linalg.norm(total), 1e-9)
    for (name, vec), colour in zip(d.items(), ("tab:green", "tab:blue", "tab:orange"), strict=True):
        ax.arrow(0, 0, -vec[1] * scale, vec[0] * scale, color=colour, width=0.05,
                 length_includes_head=True, label=name)
    ax.arrow(0, 0, -total[1] * scale, total[0] * scale, color="red", width=0.1,
             length_includes_head=True, label="d_sum")
    ax.plot([0], [0], "k^", ms=10)
    ax.set_aspect("equal")
    ax.set_xlim(-range_max, range_max)
    ax.set_ylim(-range_max / 2, range_max)
    ax.legend(loc="lower right", fontsize=8)
    ax.set_title(f"yaw rate = {float(result.yaw_rate):+.3f} rad/s  (+ = left)", fontsize=10)
    return _save(plt, fig, path)
