"""The paper's statements as statistics of a trace (sim.paper_stats), on synthetic traces."""

import math

import numpy as np
import pytest
from scipy import stats as sps

from jaxheading.sim import paper_stats as ps

DT = 0.05  # s, the camera's 20 Hz tick


def _trace(rates, alive_ticks, s=None, lateral=None):
    """A one-drone trace dict as `sim.frames.trace_arrays` gives, alive for `alive_ticks`."""
    rates = np.asarray(rates, np.float32)[None]
    n = rates.shape[1]
    return {"yaw_rate": rates, "alive": (np.arange(n) < alive_ticks)[None],
            "s": np.zeros((1, n)) if s is None else np.asarray(s)[None],
            "lateral": np.zeros((1, n)) if lateral is None else np.asarray(lateral)[None]}


def test_a_synthetic_trace_gives_its_known_flip_rate_and_share_within_0_2():
    # 10 s alive: the sign alternates every 20 ticks (1 s), so 9 flips; zeros inside a
    # block neither flip nor reset; 3 ticks in 4 are at 0.1 rad/s, 1 in 4 at 0.3 rad/s.
    block = np.array([0.1, 0.1, 0.0, 0.3] * 5)
    rates = np.concatenate([block * (-1) ** k for k in range(10)])
    dead = np.array([0.39, -0.39, 0.39] * 10)  # after the crash: must not count
    st = ps.drone_stats(_trace(np.concatenate([rates, dead]), len(rates)), 0, DT, span=0.4)
    assert st["ticks"] == 200 and st["seconds"] == pytest.approx(10.0)
    assert st["sign_flips_per_s"] == pytest.approx(9 / 10.0)
    assert st["share_within_inner"] == pytest.approx(0.75)
    assert st["share_at_limit"] == 0.0 and st["max_abs"] == pytest.approx(0.3)
    assert st["share_zero"] == pytest.approx(0.25)
    assert st["median_abs"] == pytest.approx(0.1)
    assert ps.share_at_limit([0.39, 0.37, -0.4], 0.4) == pytest.approx(2 / 3)  # >= 0.38


def test_flips_count_like_the_rollout_metric():
    # the rollout: flip = rate * last non-zero rate < 0, over the alive ticks
    rng = np.random.default_rng(0)
    rates = rng.choice([-0.1, 0.0, 0.05, 0.2], size=500)
    last, flips = 0.0, 0
    for r in rates:
        flips += r * last < 0
        last = r if r != 0 else last
    assert ps.sign_flips_per_s(rates, 0.1) == pytest.approx(flips / 50.0)
    assert math.isnan(ps.sign_flips_per_s([], 0.1))


def test_spearman_matches_scipy_with_ties_and_peaks_go_with_the_wall():
    rng = np.random.default_rng(1)
    x, y = rng.integers(0, 5, 200), rng.normal(size=200)
    assert ps.spearman(x, y) == pytest.approx(sps.spearmanr(x, y).statistic, abs=1e-12)
    np.testing.assert_allclose(ps.ranks(x), sps.rankdata(x))
    assert math.isnan(ps.spearman(np.ones(10), y[:10]))
    # the command grows as the wall comes closer: rho = -1, the peaks nearest the wall
    wall = np.linspace(0.3, 1.7, 100)
    out = ps.peaks_vs_wall(0.05 / wall, wall)
    assert out["spearman"] == pytest.approx(-1.0)
    assert out["wall_at_peaks"] < out["wall_elsewhere"]
    # the wall distance: half width at s minus |lateral|
    np.testing.assert_allclose(ps.wall_distance([0.5, 1.5], [0.25, -0.5], [0, 1, 2],
                                                [1.0, 1.0, 2.0]), [0.75, 1.0])


def test_open_side_from_a_scan_and_the_share_of_corrections_toward_it():
    angles = -np.pi + 2 * np.pi * np.arange(360) / 360
    left_far = np.where(angles > 0, 3.0, 1.0)
    assert ps.open_side(left_far, angles, 12.0) == pytest.approx((9 - 1) / (9 + 1))
    # no return counts as the range limit; the back half never counts
    nothing_left = np.where(angles > 0, np.inf, np.where(np.abs(angles) > 2, 0.2, 5.0))
    assert ps.open_side(nothing_left, angles, 12.0) == pytest.approx((144 - 25) / (144 + 25))
    assert ps.open_side(np.full(360, 2.0), angles, 12.0) == pytest.approx(0.0, abs=1e-12)
    # 3 of 4 corrections toward the open side; the tiny command and the tie are left out
    rates = np.array([0.1, 0.2, -0.1, 0.3, 0.005, 0.2])
    side = np.array([0.5, 0.1, -0.2, -0.4, 0.9, 0.0])
    assert ps.toward_open_share(rates, side) == {"share": 0.75, "count": 4}


def test_statements_set_the_measured_numbers_against_fixed_criteria():
    stats = {"depth": dict(share_within_inner=0.9, share_at_limit=0.0, max_abs=0.3,
                           sign_flips_per_s=0.5, mean=0.001, rms=0.05),
             "contour": dict(median_abs=0.01, share_zero=0.1, wall_spearman=-0.3,
                             wall_at_peaks=0.8, wall_elsewhere=1.2, wall_peak_threshold=0.1,
                             sign_flips_per_s=0.2),
             "lidar": dict(toward_open=0.4, toward_open_count=100)}
    rows = ps.statements(stats, {"depth": 0.4, "contour": 0.2}, {"d1": "because"})
    verdict = {r["id"]: r["verdict"] for r in rows}
    assert verdict == {"a1": "agrees", "a2": "agrees", "a3": "agrees", "b1": "agrees",
                       "b2": "agrees", "c1": "not measured", "c2": "not measured",
                       "d1": "disagrees"}
    d1 = rows[-1]
    assert d1["cause"] == "because" and d1["measured"] == "0.400" and d1["figure"] == 13
    assert all(r["cause"] == "" for r in rows if r["verdict"] != "disagrees")
