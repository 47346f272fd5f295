"""The paper's statements about its field trials (section 4), as numbers of a flight trace.

Pure NumPy functions of one drone's series (the ticks before its first dead one,
`alive_ticks`) and `drone_stats` of a whole trace. `jaxheading paper` applies them to the
traces of `sim.rollout.fly_chunked`, and `statements` sets each of the paper's sentences
against what was measured.

Definitions (rates in rad/s, + = left; `dt` is the sensor tick, s):

    share_within(r, b)        fraction of ticks with |r| <= b
    share_at_limit(r, l)      fraction of ticks with |r| >= (1 - LIMIT_TOLERANCE) l
    sign_flips_per_s(r, dt)   sign changes between consecutive non-zero commands per second
                              of flight: `sim.rollout.Metrics.sign_flips_per_s` exactly;
                              `_deadband` the same ignoring commands |r| <= DEADBAND
    wall_distance             distance from the MAV to the nearer side wall, m: the tunnel's
                              half width at the MAV's arc length minus |lateral offset|
                              (walls only; floor, ceiling and clutter left out)
    peaks_vs_wall             Spearman correlation of |r| with the wall distance over the
                              ticks, and the mean wall distance at the peaks (the ticks in
                              the top PEAK_QUANTILE of |r|) against the other ticks
    open_side(ranges, ...)    which side has more open space, from a noise-free scan at the
                              MAV's pose: (A_l - A_r) / (A_l + A_r), A = the free floor area
                              a quadrant's beams sweep, 1/2 sum r^2 dtheta, left quadrant
                              0 < theta <= pi/2, right -pi/2 <= theta < 0, no return = the
                              range limit; > 0: more open space on the left
    toward_open_share         of the corrections (|r| > DEADBAND), the fraction whose sign
                              is the open side's (ticks with open side exactly 0 left out)
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["INNER_SPAN", "LIMIT_TOLERANCE", "PEAK_QUANTILE", "DEADBAND", "alive_ticks",
           "share_within", "share_at_limit", "sign_flips_per_s", "median_abs", "ranks",
           "spearman", "wall_distance", "peaks_vs_wall", "open_side", "toward_open_share",
           "series_stats", "drone_stats", "mean_stats", "statements", "VERDICTS", "CAUSES"]

INNER_SPAN = 0.2  # rad/s; 4.1: "the rate command was mainly between -0.2 and 0.2"
LIMIT_TOLERANCE = 0.05  # a command within 5% of its limit counts as at the limit
PEAK_QUANTILE = 0.9  # peaks: the ticks in the top 10% of |rate|
DEADBAND = 0.01  # rad/s: smaller commands are no correction (toward_open_share, flips)
VERDICTS = ("agrees", "disagrees", "not measured")


def alive_ticks(alive_row) -> int:
    """Ticks before the first dead one (alive is True from tick 0 until a crash or finish)."""
    dead = np.flatnonzero(~np.asarray(alive_row, bool))
    return int(dead[0]) if dead.size else len(alive_row)


def share_within(rates, bound: float) -> float:
    rates = np.abs(np.asarray(rates, np.float64))
    return float(np.mean(rates <= bound)) if rates.size else math.nan


def share_at_limit(rates, limit: float, tolerance: float = LIMIT_TOLERANCE) -> float:
    rates = np.abs(np.asarray(rates, np.float64))
    return float(np.mean(rates >= (1.0 - tolerance) * limit)) if rates.size else math.nan


def sign_flips_per_s(rates, dt: float, deadband: float = 0.0) -> float:
    """Sign changes of the command per second: a flip is a command of the opposite sign to
    the last non-zero one (zeros neither flip nor reset), over len(rates) * dt seconds.
    With a `deadband`, commands with |rate| <= deadband count as zeros."""
    rates = np.asarray(rates, np.float64)
    if not rates.size:
        return math.nan
    signs = np.sign(rates[np.abs(rates) > deadband])
    return float(np.count_nonzero(signs[1:] != signs[:-1]) / (rates.size * dt))


def median_abs(rates) -> float:
    rates = np.asarray(rates, np.float64)
    return float(np.median(np.abs(rates))) if rates.size else math.nan


def ranks(x):
    """Ranks 1..n of `x`, ties given their mean rank (as scipy.stats.rankdata)."""
    x = np.asarray(x, np.float64)
    order = np.argsort(x, kind="stable")
    sorted_x = x[order]
    starts = np.flatnonzero(np.r_[True, sorted_x[1:] != sorted_x[:-1]])
    ends = np.r_[starts[1:], x.size]
    mean_rank = (starts + ends + 1) / 2.0  # ranks starts+1 .. ends, averaged
    out = np.empty(x.size)
    out[order] = np.repeat(mean_rank, ends - starts)
    return out


def spearman(x, y) -> float:
    """Spearman's rank correlation; nan when either series is constant or too short."""
    if len(x) < 3:
        return math.nan
    rx, ry = ranks(x), ranks(y)
    rx, ry = rx - rx.mean(), ry - ry.mean()
    den = math.sqrt(float((rx * rx).sum() * (ry * ry).sum()))
    return float((rx * ry).sum() / den) if den > 0 else math.nan


def wall_distance(s, lateral, centre_s, half_width):
    """m from the MAV to the nearer side wall: half width at arc length `s` - |lateral|."""
    return np.interp(np.asarray(s, np.float64), centre_s, half_width) - np.abs(lateral)


def peaks_vs_wall(rates, wall, quantile: float = PEAK_QUANTILE) -> dict:
    """How the command's peaks go with the distance to the wall (see the module doc)."""
    mag = np.abs(np.asarray(rates, np.float64))
    wall = np.asarray(wall, np.float64)
    if mag.size < 3:
        return dict(spearman=math.nan, peak_threshold=math.nan, wall_at_peaks=math.nan,
                    wall_elsewhere=math.nan)
    threshold = float(np.quantile(mag, quantile))
    peak = mag >= threshold
    if peak.all():  # constant |rate|: no peaks to speak of
        peak = np.zeros_like(peak)
    return dict(spearman=spearman(mag, wall), peak_threshold=threshold,
                wall_at_peaks=float(wall[peak].mean()) if peak.any() else math.nan,
                wall_elsewhere=float(wall[~peak].mean()) if (~peak).any() else math.nan)


def open_side(ranges, angles, range_max: float):
    """(..., beams) ranges -> (...,) (A_l - A_r) / (A_l + A_r): > 0 more open on the left.

    `ranges` are true distances (inf, 0 or beyond `range_max`: no return, counted at
    `range_max`); `angles` body-frame CCW, evenly spaced (the free areas share dtheta)."""
    r = np.asarray(ranges, np.float64)
    r = np.where(np.isfinite(r) & (r > 0) & (r < range_max), r, range_max)
    a = np.asarray(angles, np.float64)
    quarter = math.pi / 2 + 1e-6
    area_left = (r * r * ((a > 0) & (a <= quarter))).sum(-1)
    area_right = (r * r * ((a < 0) & (a >= -quarter))).sum(-1)
    return (area_left - area_right) / np.maximum(area_left + area_right, 1e-12)


def toward_open_share(rates, side, deadband: float = DEADBAND) -> dict:
    """Of the ticks with |rate| > deadband and a definite open side, the share that turn
    toward it; `count` is how many ticks that is."""
    rates, side = np.asarray(rates, np.float64), np.asarray(side, np.float64)
    used = (np.abs(rates) > deadband) & (side != 0)
    n = int(used.sum())
    share = float(np.mean(np.sign(rates[used]) == np.sign(side[used]))) if n else math.nan
    return dict(share=share, count=n)


def series_stats(rates, dt: float, span: float, wall=None, side=None) -> dict:
    """Every statistic of one drone's alive series; `span` is the method's command limit
    (0.5 / beta, or the lidar's axis). `wall` and `side` per tick where known."""
    rates = np.asarray(rates, np.float64)
    out = dict(ticks=int(rates.size), seconds=float(rates.size * dt),
               share_within_inner=share_within(rates, INNER_SPAN),
               share_at_limit=share_at_limit(rates, span),
               max_abs=float(np.abs(rates).max()) if rates.size else math.nan,
               mean=float(rates.mean()) if rates.size else math.nan,
               rms=float(np.sqrt(np.mean(rates * rates))) if rates.size else math.nan,
               share_zero=float(np.mean(rates == 0)) if rates.size else math.nan,
               median_abs=median_abs(rates), sign_flips_per_s=sign_flips_per_s(rates, dt),
               sign_flips_deadband_per_s=sign_flips_per_s(rates, dt, DEADBAND),
               beyond_axis=int(np.count_nonzero(np.abs(rates) > span)))
    if wall is not None:
        peaks = peaks_vs_wall(rates, wall)
        out.update(wall_spearman=peaks["spearman"], wall_peak_threshold=peaks["peak_threshold"],
                   wall_at_peaks=peaks["wall_at_peaks"], wall_elsewhere=peaks["wall_elsewhere"])
    if side is not None:
        toward = toward_open_share(rates, side)
        out.update(toward_open=toward["share"], toward_open_count=toward["count"])
    return out


def drone_stats(trace: dict, drone: int, dt: float, span: float, half_width=None,
                side=None) -> dict:
    """`series_stats` of one drone's alive ticks in `trace` (arrays `(drones, ticks)` named
    as `sim.rollout.Trace`: yaw_rate, alive, s, lateral). `half_width` = (centreline arc
    lengths, half widths) gives the wall distance; `side` the open side per alive tick."""
    n = alive_ticks(trace["alive"][drone])
    wall = None
    if half_width is not None:
        wall = wall_distance(trace["s"][drone, :n], trace["lateral"][drone, :n], *half_width)
    return series_stats(trace["yaw_rate"][drone, :n], dt, span, wall,
                        None if side is None else np.asarray(side)[:n])


def mean_stats(per_drone: list[dict]) -> dict:
    """The drones' mean of every statistic (counts summed), nan-aware."""
    keys = per_drone[0].keys()
    out = {}
    for k in keys:
        values = np.array([d[k] for d in per_drone], np.float64)
        if k in ("ticks", "toward_open_count", "beyond_axis"):
            out[k] = int(values.sum())
        else:
            finite = values[np.isfinite(values)]
            out[k] = float(finite.mean()) if finite.size else math.nan
    return out


# ------------------------------------------------------------------ the statements

# The likely cause printed where the simulator does not bear a statement out; written from
# the CPU-default run (README, "Reproducing the paper"). A statement without one says
# "not established".
CAUSES = {
    "a2": "the far end never leaves the central half of the image in the sim (|sx/alpha - "
          "0.5| < 0.25, i.e. |rate| < 0.2 at beta 1.25): the simulated MAV follows its yaw-"
          "rate command exactly, with no drafts, drift or potential-field pushes, and "
          "mjolkudd's S bends gently, so the largest commands come at the start from the "
          "random initial yaw error (<= 0.3 rad). In the field the heading was disturbed and "
          "real depth maps are noisier (wet, reflective walls, LED hot spots), which moves "
          "the far cluster's centroid farther from the centre.",
    "c1": "this CNN reproduces method a's centroid closely on clean sim frames (its "
          "validation MAPE is in the CNN table; the paper's was 12.9% on real frames), so "
          "its command is smooth, while method b as published jumps whenever its dark "
          "region joins the unlit ceiling and the box centre moves. A network with the "
          "paper's error on real frames adds noise that flips a near-zero command's sign.",
    "c2": "in the sim the raw flip rate follows how near zero the command sits rather than "
          "the width: mine790's bends are six times gentler than mjolkudd's (curvature "
          "A (2 pi / lambda)^2 = 0.011 against 0.066 1/m), so there the CNN's command "
          "mostly stays within 0.01 rad/s of zero and tiny wobbles flip its sign, while "
          "mjolkudd's S holds it on one side for seconds. Compare the counts beyond the "
          "+-0.01 deadband, which leave such wobbles out.",
}


def _fmt(value, spec=".3f") -> str:
    return "n/a" if value is None or not math.isfinite(value) else format(value, spec)


def _row(sid, flight, figure, paper, measure, measured, numbers, criterion, ok, cause):
    verdict = "not measured" if ok is None else "agrees" if ok else "disagrees"
    return dict(id=sid, flight=flight, figure=figure, paper=paper, measure=measure,
                measured=measured, numbers=numbers, criterion=criterion, verdict=verdict,
                cause=cause if verdict == "disagrees" else "")


def _finite(*values) -> bool:
    return all(v is not None and math.isfinite(v) for v in values)


def statements(stats: dict, spans: dict, causes: dict | None = None) -> list[dict]:
    """The paper's section-4 sentences against the measured statistics.

    `stats` maps a flight ("depth", "contour", "cnn", "cnn@mjolkudd", "lidar") to its
    `mean_stats`; missing flights give "not measured". `spans` maps the method to its
    command limit. Each criterion is fixed here, before any flight, and nothing is tuned
    to meet it; `causes[id]` is the likely cause printed where the sim disagrees.
    """
    causes = CAUSES if causes is None else causes
    get = lambda flight, key: stats.get(flight, {}).get(key, math.nan)
    rows = []

    within, flips_a = get("depth", "share_within_inner"), get("depth", "sign_flips_per_s")
    rows.append(_row(
        "a1", "depth", 8, "the rate command was mainly between -0.2 and 0.2 (rad/s)",
        "share of commands within +-0.2", _fmt(within), {"share_within": within},
        "share > 0.5", within > 0.5 if _finite(within) else None, causes.get("a1", "")))
    outside = 1.0 - within if _finite(within) else math.nan
    limit, at_limit = spans.get("depth", math.nan), get("depth", "share_at_limit")
    rows.append(_row(
        "a2", "depth", 8, "there were times that it exceeded these values (+-0.2), within "
        f"the +-{_fmt(limit, '.1f')} limits", "share beyond +-0.2; share at the limit "
        f"(|rate| >= {1 - LIMIT_TOLERANCE:.2f} x {_fmt(limit, '.1f')})",
        f"{_fmt(outside)}; {_fmt(at_limit)}",
        {"share_beyond": outside, "share_at_limit": at_limit,
         "max_abs": get("depth", "max_abs")},
        "share beyond > 0", outside > 0 if _finite(outside) else None, causes.get("a2", "")))
    mean_a, rms_a = get("depth", "mean"), get("depth", "rms")
    bias = mean_a / rms_a if _finite(mean_a, rms_a) and rms_a > 0 else math.nan
    band_a = get("depth", "sign_flips_deadband_per_s")
    rows.append(_row(
        "a3", "depth", 8, "it also shows an oscillation around 0 rad/s",
        f"zero crossings per s (beyond +-{DEADBAND:g}); mean / rms of the command",
        f"{_fmt(flips_a, '.2f')} ({_fmt(band_a, '.2f')}) /s; {_fmt(bias, '+.2f')}",
        {"sign_flips_per_s": flips_a, "sign_flips_deadband_per_s": band_a, "mean": mean_a,
         "rms": rms_a},
        ">= 0.1 crossings/s and |mean| < 0.5 rms",
        (flips_a >= 0.1 and abs(mean_a) < 0.5 * rms_a) if _finite(flips_a, mean_a, rms_a)
        else None, causes.get("a3", "")))

    med_b, span_b = get("contour", "median_abs"), spans.get("contour", math.nan)
    rows.append(_row(
        "b1", "contour", 10, "the yaw rate commands are mainly around 0 rad/s",
        "median |rate| (rad/s)", _fmt(med_b), {"median_abs": med_b, "span": span_b,
                                                "share_zero": get("contour", "share_zero")},
        f"median |rate| < span / 4 = {_fmt(span_b / 4, '.3f')}",
        med_b < span_b / 4 if _finite(med_b, span_b) else None, causes.get("b1", "")))
    rho = get("contour", "wall_spearman")
    at_peaks, elsewhere = get("contour", "wall_at_peaks"), get("contour", "wall_elsewhere")
    rows.append(_row(
        "b2", "contour", 10, "with some peaks that happen when for example the MAV is closer "
        "to the wall", "Spearman(|rate|, wall distance); wall distance at the peaks vs the "
        "rest (m)", f"{_fmt(rho, '+.2f')}; {_fmt(at_peaks, '.2f')} vs {_fmt(elsewhere, '.2f')}",
        {"spearman": rho, "wall_at_peaks": at_peaks, "wall_elsewhere": elsewhere,
         "peak_threshold": get("contour", "wall_peak_threshold")},
        "Spearman < -0.1 and peaks nearer the wall than the rest",
        (rho < -0.1 and at_peaks < elsewhere) if _finite(rho, at_peaks, elsewhere) else None,
        causes.get("b2", "")))

    flips = {k: (get(k, "sign_flips_per_s"), get(k, "sign_flips_deadband_per_s"))
             for k in ("cnn", "cnn@mjolkudd", "contour")}
    (flips_c, band_c), (flips_cm, band_cm), (flips_b, band_b) = flips.values()
    pair = lambda x, y, bx, by: (f"{_fmt(x, '.2f')} vs {_fmt(y, '.2f')} (beyond +-{DEADBAND:g}"
                                 f": {_fmt(bx, '.2f')} vs {_fmt(by, '.2f')})")
    rows.append(_row(
        "c1", "cnn", 12, "the heading rate commands are generated in different signs "
        "frequently", "sign flips per s: c in mine790 vs b (same beta) in mjolkudd",
        pair(flips_c, flips_b, band_c, band_b),
        {"cnn_mine790": flips_c, "contour_mjolkudd": flips_b, "cnn_mine790_deadband": band_c,
         "contour_mjolkudd_deadband": band_b},
        "c flips more often than b", flips_c > flips_b if _finite(flips_c, flips_b) else None,
        causes.get("c1", "")))
    rows.append(_row(
        "c2", "cnn", 12, "due to the narrow width of the tunnel and the corresponding camera "
        "field of view", "sign flips per s of c: mjolkudd (3.5 m wide) vs mine790 (6 m)",
        pair(flips_cm, flips_c, band_cm, band_c),
        {"cnn_mjolkudd": flips_cm, "cnn_mine790": flips_c, "cnn_mjolkudd_deadband": band_cm,
         "cnn_mine790_deadband": band_c},
        "more flips in the narrower tunnel",
        flips_cm > flips_c if _finite(flips_c, flips_cm) else None, causes.get("c2", "")))

    toward = get("lidar", "toward_open")
    rows.append(_row(
        "d1", "lidar", 13, "the platform heading was corrected towards the open area",
        "share of corrections (|rate| > 0.01) toward the side with more free area in the "
        "noise-free scan", _fmt(toward), {"toward_open": toward,
                                          "count": get("lidar", "toward_open_count")},
        "share > 0.5 (better than chance)", toward > 0.5 if _finite(toward) else None,
        causes.get("d1", "")))
    return rows
