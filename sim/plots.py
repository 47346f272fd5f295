"""Figures of flights: what `jaxheading fly` writes next to its JSON.

    save_topdown(path, world, trace, metrics)        every drone's path over the tunnel plan
    save_yaw_rates(path, trace, tick_dt, method)     commanded yaw rate vs time (paper Figs 8-13)
    save_camera_strip(path, world, config, params, trace, drone, n_frames, seed)
                                                     onboard frames with the estimator's result
    save_rate_panels(path, panels, duration)         the paper's Figs 8/10/12/13, one panel each
    save_paper_frames(path, world, config, ...)      the paper's Figs 7/9/11 from a flight

Host side: NumPy + matplotlib (Agg, through `Figure`, no pyplot state). `trace` is a
`sim.rollout.Trace` with leaves `(drones, ticks, ...)`; `metrics` a `sim.rollout.Metrics`
with leaves `(drones,)`. The red marks: method b the outline of the chosen dark region
(Moore boundary) and its box centre; method a the far cluster's centroid; method d the
direction of the lidar's sum vector d_sum projected into the image,
x = W / 2 - f tan(heading), f = (W / 2) / tan(fov / 2).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from jaxheading.output import save_figure, write_atomic
from jaxheading.runtime.moore import moore_boundary
from jaxheading.sim.frames import (
    MARK_TEXT,
    alive_ticks,
    frames,
    lidar_line_x,
    tick_dt,
    trace_arrays,
    tunnel_name,
)
from jaxheading.sim.metrics import metrics_arrays
from jaxheading.sim.tunnel import CRATE_RGBA, PIPE_RGBA

__all__ = ["save_topdown", "save_yaw_rates", "save_camera_strip", "new_figure", "draw_plan",
           "plan_span", "save_rate_panels", "save_paper_frames"]

_OUTCOME_COLOURS = {"success": "tab:green", "crash": "#d62728", "timeout": "0.55"}


def new_figure(width_in, height_in, **kwargs):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width_in, height_in), dpi=100, **kwargs)
    FigureCanvasAgg(fig)
    return fig


def _save(fig, path, palette: bool = False) -> Path:
    """Write `fig` as PNG; `palette` quantises it to 256 colours (an octree: the marks keep
    their colours), which makes frames of a noisy sensor 5x smaller."""
    if not palette:
        return save_figure(fig, path, 100)
    import io

    from PIL import Image  # matplotlib's own dependency

    buffer = io.BytesIO()
    fig.savefig(buffer, dpi=100, format="png")
    image = Image.open(buffer).convert("RGB")
    quantised = io.BytesIO()
    image.quantize(colors=256, method=Image.Quantize.FASTOCTREE).save(
        quantised, format="png", optimize=True)
    return write_atomic(path, quantised.getvalue())


def _outcomes(metrics, n) -> list[str]:
    if metrics is None:
        return ["timeout"] * n
    v = metrics_arrays(metrics)
    return ["success" if v["success"][i] else "crash" if v["crashed"][i] else "timeout"
            for i in range(n)]


# ------------------------------------------------------------------ top-down plan


def _hull(points):
    """Convex hull (counter-clockwise) of (N, 2) points: Andrew's monotone chain."""
    pts = sorted({(float(x), float(y)) for x, y in points})
    if len(pts) < 3:
        return np.asarray(pts)

    def half(seq):
        out = []
        for p in seq:
            while len(out) >= 2 and ((out[-1][0] - out[-2][0]) * (p[1] - out[-2][1])
                                     - (out[-1][1] - out[-2][1]) * (p[0] - out[-2][0])) <= 0:
                out.pop()
            out.append(p)
        return out[:-1]

    return np.asarray(half(pts) + half(pts[::-1]))


def _capsule_outline(ends, radius, n=12):
    """Footprint of a capsule in the (x, y) plane: its segment's hull swept by `radius`."""
    a, b = ends[0, :2], ends[1, :2]
    ring = np.stack([np.cos(np.linspace(0, 2 * np.pi, n, endpoint=False)),
                     np.sin(np.linspace(0, 2 * np.pi, n, endpoint=False))], -1) * radius
    return _hull(np.concatenate([a + ring, b + ring]))


def _box_outline(centre, rot, half):
    signs = np.array([[i, j, k] for i in (-1, 1) for j in (-1, 1) for k in (-1, 1)], float)
    corners = centre + (signs * half) @ rot.T
    return _hull(corners[:, :2])


def draw_plan(ax, world, lw=1.6):
    """Tunnel floor, walls, back wall, finish line and clutter footprints on `ax`."""
    from matplotlib.patches import Polygon

    from jaxheading.sim.rollout import FINISH_MARGIN

    meta = world.meta
    c, n, hw = meta.centre[:, :2], meta.normal[:, :2], meta.half_width[:, None]
    left, right = c + hw * n, c - hw * n
    ax.add_patch(Polygon(np.concatenate([left, right[::-1]]), closed=True, fc="0.93",
                         ec="none", zorder=0))
    for wall in (left, right):
        ax.plot(wall[:, 0], wall[:, 1], "-", color="0.15", lw=lw, zorder=2)
    ax.plot([left[0, 0], right[0, 0]], [left[0, 1], right[0, 1]], "-", color="0.15", lw=lw,
            zorder=2)
    i = int(np.searchsorted(meta.s, meta.length - FINISH_MARGIN))
    i = min(i, len(meta.s) - 1)
    ax.plot([left[i, 0], right[i, 0]], [left[i, 1], right[i, 1]], "--", color="0.4", lw=1.0,
            zorder=2)
    for ends, radius in zip(meta.capsule_ends, meta.capsule_radius, strict=True):
        ax.add_patch(Polygon(_capsule_outline(ends, float(radius)), closed=True,
                             fc=PIPE_RGBA[:3], ec="0.1", lw=0.6, zorder=3))
    for centre, rot, half in zip(meta.box_centre, meta.box_rot, meta.box_half, strict=True):
        ax.add_patch(Polygon(_box_outline(centre, rot, half), closed=True, fc=CRATE_RGBA[:3],
                             ec="0.1", lw=0.6, zorder=3))
    pad = 0.5
    xs, ys = np.concatenate([left[:, 0], right[:, 0]]), np.concatenate([left[:, 1], right[:, 1]])
    ax.set_xlim(xs.min() - pad, xs.max() + pad)
    ax.set_ylim(ys.min() - pad, ys.max() + pad)
    ax.set_aspect("equal", adjustable="box")


def plan_span(world):
    """(x, y) extent in m of what `draw_plan` shows."""
    meta = world.meta
    c, n, hw = meta.centre[:, :2], meta.normal[:, :2], meta.half_width[:, None]
    walls = np.concatenate([c + hw * n, c - hw * n])
    return tuple(float(v) + 1.0 for v in np.ptp(walls, axis=0))


def save_topdown(path, world, trace, metrics) -> Path:
    """Top-down plan (x right, y up, equal aspect) with every drone's path by outcome.

    Paths cover the alive ticks plus the first dead one (the crash or finish point); green
    = success, red with an x at the end = crash, grey = timeout (or no metrics). The title
    gives the tunnel's name and the success rate.
    """
    from matplotlib.lines import Line2D

    tr = trace_arrays(trace)
    pos = tr["pos"]
    n = pos.shape[0]
    outcome = _outcomes(metrics, n)
    span_x, span_y = plan_span(world)
    width = 12.0
    height = float(np.clip(width * span_y / span_x + 1.0, 3.0, 9.0))
    fig = new_figure(width, height, layout="constrained")
    ax = fig.add_subplot()
    draw_plan(ax, world)
    thin = 1.4 if n <= 16 else 0.8
    for i in range(n):
        end = min(alive_ticks(tr["alive"][i]) + 1, pos.shape[1])
        xy = pos[i, :end, :2]
        colour = _OUTCOME_COLOURS[outcome[i]]
        ax.plot(xy[:, 0], xy[:, 1], "-", color=colour, lw=thin, alpha=0.9, zorder=4)
        if outcome[i] == "crash":
            ax.plot(xy[-1, 0], xy[-1, 1], "x", color=colour, ms=9, mew=2.2, zorder=5)
    counts = {k: outcome.count(k) for k in _OUTCOME_COLOURS}
    handles = [Line2D([], [], color=_OUTCOME_COLOURS[k], lw=2,
                      marker="x" if k == "crash" else None, ms=8, mew=2,
                      label=f"{k} ({counts[k]})") for k in _OUTCOME_COLOURS if counts[k]]
    handles.append(Line2D([], [], color="0.4", ls="--", lw=1, label="finish"))
    ax.legend(handles=handles, loc="upper left", fontsize=9, framealpha=0.9)
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    rate = counts["success"] / max(n, 1)
    ax.set_title(f"{tunnel_name(world.spec)}: success {rate:.0%} "
                 f"({counts['success']}/{n} drones)", fontsize=12)
    return _save(fig, path)


# ------------------------------------------------------------------ yaw-rate commands


def save_yaw_rates(path, trace, tick_dt, method) -> Path:
    """Commanded yaw rate [rad/s] vs time [s] (cf. the paper's Figs 8, 10, 12, 13).

    Drone 0 bold, up to 7 more thin and transparent; only ticks where the drone is alive.
    """
    tr = trace_arrays(trace)
    rates, alive = tr["yaw_rate"], tr["alive"]
    n, ticks = rates.shape[:2]
    t = np.arange(ticks) * float(tick_dt)
    fig = new_figure(8.0, 3.4, layout="constrained")
    ax = fig.add_subplot()
    ax.axhline(0.0, color="0.5", lw=0.8, zorder=1)
    handles = []
    for i in range(min(n, 8)):
        k = alive_ticks(alive[i])
        if i == 0:
            handles += ax.plot(t[:k], rates[i, :k], "-", color="tab:blue", lw=1.8, zorder=3,
                               label="drone 0")
        else:
            line = ax.plot(t[:k], rates[i, :k], "-", color="0.35", lw=0.8, alpha=0.45,
                           zorder=2, label=f"drones 1-{min(n, 8) - 1}")
            handles += line if i == 1 else []
    ax.set_xlim(0.0, max(ticks * float(tick_dt), 1e-6))
    ax.set_xlabel("time [s]")
    ax.set_ylabel(r"$\dot\psi_d$ [rad/s]")
    ax.set_title(f"heading rate commands, method {method}", fontsize=11)
    ax.grid(alpha=0.3)
    if n > 1:
        ax.legend(handles=handles, loc="upper right", fontsize=8)
    return _save(fig, path)


def _outline(ax, mask, lw):
    """The region's outer boundary (Moore tracing) in red, through the pixel centres."""
    boundary = moore_boundary(mask)
    if len(boundary):
        closed = np.vstack([boundary, boundary[:1]]) + 0.5
        ax.plot(closed[:, 0], closed[:, 1], "-", color="red", lw=lw)


def save_camera_strip(path, world, config, params, trace, drone=0, n_frames=6, seed=0) -> Path:
    """`n_frames` onboard frames evenly spaced over drone `drone`'s alive ticks, with the
    estimator's result in red and each frame's time and commanded yaw rate."""
    from jaxheading.sim.rollout import camera_params

    tr = trace_arrays(trace)
    cam = camera_params(config)
    w, h = cam.width, cam.height
    n_alive = alive_ticks(tr["alive"][drone])
    ticks = np.unique(np.round(np.linspace(0, n_alive - 1, max(1, int(n_frames)))).astype(int))
    dt = tick_dt(world, config)
    shots = list(frames(world, config, params, tr, drone, ticks, seed))
    ncols = min(len(shots), 3)
    nrows = math.ceil(len(shots) / ncols)
    panel = 3.4
    fig = new_figure(max(ncols * panel, 5.0), nrows * (panel * h / w + 0.35) + 0.6,
                      layout="constrained")
    axes = np.atleast_1d(fig.subplots(nrows, ncols, squeeze=False)).ravel()
    for ax in axes:
        ax.set_axis_off()
    for ax, (tick, image, est) in zip(axes, shots, strict=False):
        ax.imshow(image, extent=(0, w, h, 0), interpolation="nearest")
        if config.method == "lidar":
            heading = float(est["heading"])
            x = float(np.clip(lidar_line_x(heading, w, cam.fov), 0.5, w - 0.5))
            inside = abs(heading) < cam.fov / 2  # dashed: d_sum points out of the view
            ax.plot([x, x], [0, h], "-" if inside else "--", color="red", lw=2.0)
        else:
            if "mask" in est:
                _outline(ax, est["mask"], lw=1.2)
            ax.plot([float(est["sx"])], [float(est["sy"])], "o", ms=10, mfc="none", mec="red",
                    mew=2.2)
        ax.set_xlim(0, w)
        ax.set_ylim(h, 0)
        note = "" if bool(est["valid"]) else "  (no estimate)"
        ax.set_title(f"t = {tick * dt:.1f} s   yaw rate {tr['yaw_rate'][drone, tick]:+.2f} "
                     f"rad/s{note}", fontsize=9)
    fig.suptitle(f"{tunnel_name(world.spec)}, drone {drone}, method {config.method}\n"
                 f"{MARK_TEXT[config.method]}", fontsize=10)
    return _save(fig, path)



# ------------------------------------------------------------------ the paper's figures


def save_rate_panels(path, panels, duration: float) -> Path:
    """The yaw-rate command against time, one panel per flight (the paper's Figs 8-13).

    `panels`: dicts with `title`, `dt` (s per tick), `rates` (a list of per-drone alive
    series, rad/s), `axis` (the panel's +- limit, rad/s) and optional `guides` (dashed
    levels, rad/s). Time runs 0..max(`duration`, the longest series); drone 0 bold, up to
    7 more thin; commands beyond the axis are drawn at its edge and counted in the title.
    """
    longest = max((len(r) * p["dt"] for p in panels for r in p["rates"]), default=0.0)
    span = max(float(duration), longest)
    fig = new_figure(7.0, 1.55 * len(panels) + 0.5, layout="constrained")
    axes = np.atleast_1d(fig.subplots(len(panels), 1, sharex=True, squeeze=False)).ravel()
    for ax, panel in zip(axes, panels, strict=True):
        axis = float(panel["axis"])
        beyond = 0
        for i, rates in enumerate(panel["rates"][:8]):
            rates = np.asarray(rates, np.float64)
            beyond += int(np.count_nonzero(np.abs(rates) > axis))
            t = np.arange(len(rates)) * panel["dt"]
            bold = i == 0
            ax.plot(t, np.clip(rates, -axis, axis), "-", color="tab:blue" if bold else "0.4",
                    lw=1.0 if bold else 0.6, alpha=1.0 if bold else 0.4, zorder=3 if bold else 2)
        for level in panel.get("guides", ()):
            for sign in (-1, 1):
                ax.axhline(sign * level, color="tab:orange", ls="--", lw=0.8, zorder=1)
        ax.axhline(0.0, color="0.5", lw=0.6, zorder=1)
        ax.set_ylim(-1.1 * axis, 1.1 * axis)
        ax.set_yticks([-axis, 0.0, axis])
        ax.set_xlim(0.0, span)
        ax.grid(alpha=0.3)
        note = f"   ({beyond} ticks beyond the axis, drawn at its edge)" if beyond else ""
        ax.set_title(panel["title"] + note, fontsize=9, loc="left")
        ax.set_ylabel(r"$\dot\psi_d$ [rad/s]", fontsize=8)
        ax.tick_params(labelsize=8)
    axes[-1].set_xlabel("time [s]", fontsize=9)
    return _save(fig, path, palette=True)


def _circle(ax, x, y, colour):
    ax.plot([x], [y], "o", ms=9, mfc="none", mec=colour, mew=2.0)


def save_paper_frames(path, world, config, params, trace, title: str, drone: int = 0,
                      n_frames: int = 4, seed: int = 0, compare=None) -> tuple[Path, list]:
    """Onboard frames of one flight, marked as the paper's Figs 7, 9 and 11; returns the
    path and one record per frame (tick, t, sx, sy, yaw rate; the figure's numbers).
    The frames are evenly spaced over 10-80% of the drone's alive ticks (clear of the
    start and of the tunnel's black open end).

    Method depth: the frame with the red far-cluster centroid beside the depth map (Fig. 7);
    contour: the dark region's outline and box centre in red (Fig. 9); cnn: the CNN's sx
    as a blue circle beside the centroid method's in red, both at the centroid's height
    (Fig. 11; `compare` is that method's (params, name), run on the same frame).
    """
    import jax

    from jaxheading import methods
    from jaxheading.sim.rollout import camera_params

    tr = trace_arrays(trace)
    cam = camera_params(config)
    w, h = cam.width, cam.height
    n_alive = alive_ticks(tr["alive"][drone])
    ticks = np.unique(np.round(np.linspace(0.1, 0.8, max(1, n_frames)) * (n_alive - 1)
                               ).astype(int))
    dt = tick_dt(world, config)
    shots = list(frames(world, config, params, tr, drone, ticks, seed))
    ref = None
    if compare is not None:
        ref_params, ref_name = compare
        est = methods.get(ref_name)
        run = jax.jit(lambda p, im: est.run(p, im))
        ref = jax.device_get(run(ref_params, np.stack([image for _, image, _ in shots])))
    depth = config.method == "depth"
    ncols = 2 if depth else min(len(shots), 2)
    nrows = len(shots) if depth else math.ceil(len(shots) / ncols)
    panel = 2.6
    fig = new_figure(ncols * panel, nrows * (panel * h / w + 0.45) + 0.45, layout="constrained")
    axes = np.atleast_1d(fig.subplots(nrows, ncols, squeeze=False))
    for ax in axes.ravel():
        ax.set_axis_off()
    records = []
    for j, (tick, image, est) in enumerate(shots):
        ax = axes[j, 0] if depth else axes.ravel()[j]
        ax.imshow(image, extent=(0, w, h, 0), interpolation="nearest")
        sx, sy = float(est["sx"]), float(est["sy"])
        rate = float(tr["yaw_rate"][drone, tick])
        record = dict(tick=int(tick), t=round(tick * dt, 3), sx=round(sx, 2),
                      yaw_rate=round(rate, 5), valid=bool(est["valid"]))
        if ref is not None:
            ref_sx, ref_sy = float(ref.sx[j]), float(ref.sy[j])
            _circle(ax, ref_sx, ref_sy, "red")
            _circle(ax, sx, ref_sy, "tab:blue")
            record.update(sy=round(ref_sy, 2), centroid_sx=round(ref_sx, 2))
            label = f"CNN {sx:.0f} px, centroid {ref_sx:.0f} px"
        else:
            if "mask" in est:
                _outline(ax, est["mask"], lw=1.0)
            _circle(ax, sx, sy, "red")
            record["sy"] = round(sy, 2)
            label = f"sx {sx:.0f} px"
        if depth:
            axes[j, 1].imshow(est["depth"], cmap="gray", extent=(0, w, h, 0))
            _circle(axes[j, 1], sx, sy, "red")
            axes[j, 1].set_title("depth map (far = dark)\n", fontsize=8)
        for a in axes[j] if depth else (ax,):
            a.set_xlim(0, w)
            a.set_ylim(h, 0)
        ax.set_title(f"t = {tick * dt:.1f} s, {rate:+.3f} rad/s\n{label}", fontsize=8)
        records.append(record)
    fig.suptitle(title, fontsize=9)
    return _save(fig, path, palette=True), records
