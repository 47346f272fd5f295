"""The onboard video of a flight: the camera beside a top-down view of the path, mp4.

    write_video(path, world, config, params, trace, drone, fps, progress)

Frames are drawn in NumPy (a small raster library: polylines, discs, glyphs) and encoded
with imageio's ffmpeg plugin (H.264).
"""

from __future__ import annotations

import math
import warnings
from pathlib import Path

import numpy as np

from jaxheading.runtime.moore import moore_boundary
from jaxheading.sim.frames import (
    MARK_TEXT,
    alive_ticks,
    drone_params,
    frames,
    lidar_line_x,
    tick_dt,
    trace_arrays,
    tunnel_name,
)
from jaxheading.sim.plots import draw_plan, new_figure, plan_span

__all__ = ["write_video"]

_VIDEO_HEIGHT = 360  # px: the camera panel is upscaled by an integer factor towards this
_QUALITY = 5  # imageio-ffmpeg's 0-10 scale; for libx264 it sets -crf int((1 - q / 10) * 51)
_RED = np.array([230, 30, 30], np.uint8)
_PATH = np.array([255, 150, 20], np.uint8)
_MAV = np.array([20, 60, 200], np.uint8)



def _stamp(img, xs, ys, colour, thickness):
    """Set square blobs of side `thickness` at integer pixel (xs, ys), clipped to `img`."""
    lo = -(thickness // 2)
    offs = np.arange(lo, lo + thickness)
    xs = np.asarray(xs, int).reshape(-1)[:, None, None] + offs[None, None, :]
    ys = np.asarray(ys, int).reshape(-1)[:, None, None] + offs[None, :, None]
    xs, ys = (a.ravel() for a in np.broadcast_arrays(xs, ys))
    h, w = img.shape[:2]
    keep = (xs >= 0) & (xs < w) & (ys >= 0) & (ys < h)
    img[ys[keep], xs[keep]] = colour


def _draw_polyline(img, points, colour, thickness=2, closed=False):
    """Straight segments through continuous pixel coordinates `points` (N, 2) as (x, y)."""
    p = np.asarray(points, float).reshape(-1, 2)
    if closed and len(p) > 1:
        p = np.vstack([p, p[:1]])
    if len(p) == 1:
        _stamp(img, np.floor(p[:, 0]), np.floor(p[:, 1]), colour, thickness)
        return
    if len(p) < 2:
        return
    a, b = p[:-1], p[1:]
    counts = (np.ceil(np.abs(b - a).max(1)) + 1).astype(int)
    seg = np.repeat(np.arange(len(a)), counts)
    local = np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts)
    u = local / np.maximum(counts - 1, 1)[seg]
    q = a[seg] + u[:, None] * (b - a)[seg]
    _stamp(img, np.floor(q[:, 0]), np.floor(q[:, 1]), colour, thickness)


def _draw_disc(img, cx, cy, radius, colour, ring=None):
    """A filled disc, or a ring `ring` px wide, centred at continuous (cx, cy)."""
    h, w = img.shape[:2]
    x0, x1 = max(int(cx - radius - 1), 0), min(int(cx + radius + 2), w)
    y0, y1 = max(int(cy - radius - 1), 0), min(int(cy + radius + 2), h)
    if x0 >= x1 or y0 >= y1:
        return
    yy, xx = np.mgrid[y0:y1, x0:x1]
    r = np.hypot(xx + 0.5 - cx, yy + 0.5 - cy)
    inside = r <= radius
    if ring is not None:
        inside &= r >= radius - ring
    img[y0:y1, x0:x1][inside] = colour


class _Glyphs:
    """Monospace text blitted from glyphs rendered once with matplotlib (fast per frame)."""

    def __init__(self, size_px: int = 15):
        self.h = size_px + 5
        self.w = int(math.ceil(0.62 * size_px))
        self.size_pt = size_px * 72 / 100
        self.cache = {}

    def glyph(self, ch):
        if ch not in self.cache:
            fig = new_figure(self.w / 100, self.h / 100, facecolor="black")
            fig.text(0.5, 4.5 / self.h, ch, ha="center", va="baseline", color="white",
                     family="DejaVu Sans Mono", fontsize=self.size_pt)
            fig.canvas.draw()
            buf = np.asarray(fig.canvas.buffer_rgba())[..., 0]
            self.cache[ch] = buf[: self.h, : self.w].astype(np.float32) / 255.0
        return self.cache[ch]

    def draw(self, img, x, y, text, colour=(255, 255, 255)):
        colour = np.asarray(colour, np.float32)
        x = max(int(x), 0)
        for ch in text:
            if x + self.w > img.shape[1]:
                break
            if ch != " " and 32 < ord(ch) < 127:
                a = self.glyph(ch)[: img.shape[0] - y, :, None]
                region = img[y:y + a.shape[0], x:x + self.w].astype(np.float32)
                img[y:y + a.shape[0], x:x + self.w] = (region * (1 - a)
                                                       + colour * a).astype(np.uint8)
            x += self.w
        return x


def _topdown_background(world, height: int):
    """(RGB uint8 (height, W, 3), world (x, y) -> pixel (x, y) function) of the tunnel plan."""
    span_x, span_y = plan_span(world)
    left, bottom, right, top = 46, 36, 12, 10  # px of margin for the tick labels
    axes_w = (height - bottom - top) * span_x / span_y
    width = int(np.clip(axes_w + left + right, height, 2.5 * height))
    width += width % 2
    fig = new_figure(width / 100, height / 100, facecolor="white")
    ax = fig.add_axes([left / width, bottom / height, 1 - (left + right) / width,
                       1 - (bottom + top) / height])
    draw_plan(ax, world, lw=1.2)
    ax.tick_params(labelsize=7)
    ax.set_xlabel("x [m]", fontsize=8, labelpad=1)
    ax.set_ylabel("y [m]", fontsize=8, labelpad=1)
    fig.canvas.draw()
    rgb = np.array(fig.canvas.buffer_rgba())[..., :3]
    transform = ax.transData.frozen()
    rows = rgb.shape[0]

    def to_px(xy):
        disp = transform.transform(np.asarray(xy, float).reshape(-1, 2))
        return np.stack([disp[:, 0], rows - disp[:, 1]], -1)

    return rgb, to_px


def _draw_estimate(panel, method, est, scale, width, fov):
    """The estimator's result in red on the upscaled camera panel (continuous px * scale)."""
    if method == "lidar":
        x = lidar_line_x(float(est["heading"]), width, fov) * scale
        x = int(np.clip(np.floor(x), 1, panel.shape[1] - 2))
        panel[:, x - 1:x + 1] = _RED
        return
    if "mask" in est:
        boundary = moore_boundary(est["mask"])
        if len(boundary):
            _draw_polyline(panel, (boundary + 0.5) * scale, _RED, max(1, scale // 2 + 1),
                           closed=True)
    radius = max(5.0, 0.05 * width * scale)
    _draw_disc(panel, float(est["sx"]) * scale, float(est["sy"]) * scale, radius, _RED,
               ring=max(2.0, radius / 4))


def _rate_gauge(img, y, x0, x1, rate, limit):
    """A horizontal bar from the centre: left for positive (left-turn) rates, to +-limit."""
    img[y:y + 8, x0:x1] = 40
    mid = (x0 + x1) // 2
    img[y - 2:y + 10, mid] = 200
    half = (x1 - x0) // 2 - 2
    reach = int(round(np.clip(rate / limit, -1, 1) * half))
    lo, hi = sorted((mid, mid - reach))
    img[y + 1:y + 7, lo:hi + 1] = _PATH


def write_video(path, world, config, params, trace, drone=0, fps=None, progress=None) -> Path:
    """mp4 (H.264) of drone `drone`'s onboard camera at every alive tick, estimator drawn in
    red, beside a top-down view of its path so far; `progress(n)` after each batch of n."""
    import imageio.v2 as iio2

    from jaxheading.sim.rollout import camera_params

    tr = trace_arrays(trace)
    cam = camera_params(config)
    dt = tick_dt(world, config)
    fps = 1.0 / dt if fps is None else float(fps)
    n_alive = alive_ticks(tr["alive"][drone])
    scale = max(1, _VIDEO_HEIGHT // cam.height)
    cam_w, cam_h = cam.width * scale, cam.height * scale
    background, to_px = _topdown_background(world, cam_h)
    path_px = to_px(tr["pos"][drone, :, :2])
    yaw = tr["yaw"][drone]
    nose = to_px(tr["pos"][drone, :, :2] + 0.7 * np.stack([np.cos(yaw), np.sin(yaw)], -1))
    glyphs = _Glyphs(15)
    bar = glyphs.h + 8  # text rows above and below the panels
    width = cam_w + background.shape[1]
    height = bar + cam_h + bar
    height += height % 2  # libx264 with yuv420p needs even sizes
    width += width % 2
    limit = float(drone_params(params, drone).max_yaw_rate) or 1.0

    grey = (190, 190, 190)
    base = np.zeros((height, width, 3), np.uint8)
    label = f"drone {drone} | method {config.method} | {tunnel_name(world.spec)}"
    glyphs.draw(base, width - len(label) * glyphs.w - 8, 4, label, grey)
    glyphs.draw(base, cam_w + 8, bar + cam_h + 4, MARK_TEXT[config.method], grey)
    glyphs.draw(base, 6, bar + cam_h + 4, "L", grey)
    glyphs.draw(base, cam_w - 6 - glyphs.w, bar + cam_h + 4, "R", grey)
    plan = background.copy()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    # JAX warns on every fork; imageio-ffmpeg's fork is followed at once by exec (ffmpeg).
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=r"os\.fork\(\) was called")
        writer = iio2.get_writer(path, format="FFMPEG", mode="I", fps=fps, codec="libx264",
                                 pixelformat="yuv420p", macro_block_size=1, quality=_QUALITY,
                                 ffmpeg_log_level="error")
        try:
            for tick, image, est in frames(world, config, params, tr, drone,
                                            np.arange(n_alive), 0, progress):
                frame = base.copy()
                panel = np.repeat(np.repeat(image, scale, 0), scale, 1)
                _draw_estimate(panel, config.method, est, scale, cam.width, cam.fov)
                frame[bar:bar + cam_h, :cam_w] = panel
                _draw_polyline(plan, path_px[max(tick - 1, 0):tick + 1], _PATH, 3)
                view = plan.copy()
                _draw_polyline(view, np.stack([path_px[tick], nose[tick]]), _MAV, 2)
                _draw_disc(view, *path_px[tick], 5.0, _MAV)
                frame[bar:bar + cam_h, cam_w:cam_w + view.shape[1]] = view
                rate = float(tr["yaw_rate"][drone, tick])
                glyphs.draw(frame, 8, 4, f"t = {tick * dt:.2f} s".ljust(14)
                            + f"yaw rate {rate:+.3f} rad/s")
                _rate_gauge(frame, bar + cam_h + bar // 2 - 4, 12 + glyphs.w,
                            cam_w - 12 - glyphs.w, rate, limit)
                writer.append_data(frame)
        finally:
            writer.close()
    return path

