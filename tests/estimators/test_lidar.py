"""Method d against the paper's worked cases and an independent NumPy reference."""

import math
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxheading as jh
from jaxheading.lidar import beam_angles
from jaxheading.synthetic import tunnel_scan

ANGLES = beam_angles(360)  # 1 degree steps from -pi, as a 360-beam RPLidar A2
PAPER = jh.LidarParams(median_window=1)  # the bare geometry: the references have no filter
# float32 atan2 and division: a few ulps around 1.0
F32 = 1e-6

lidar = jax.jit(jh.lidar_heading)


def _beam(angle):
    return int(np.argmin(np.abs(ANGLES - angle)))


def _scan(**sectors):
    """NaN (excluded) everywhere except the named sectors, filled with 5 m returns."""
    r = np.full(360, np.nan, np.float32)
    wrapped = ANGLES
    bounds = {"centre": PAPER.centre_sector, "left": PAPER.left_sector,
              "right": PAPER.right_sector}
    for name, value in sectors.items():
        lo, hi = bounds[name]
        r[(wrapped >= lo) & (wrapped <= hi)] = value
    return r


def _reference(ranges, angles, params=PAPER):
    """Paper eqs. 7-8 in NumPy float64, with the documented invalid-return policy."""
    r = np.asarray(ranges, np.float64)
    a = np.asarray(angles, np.float64)
    a = a - 2 * np.pi * np.floor((a + np.pi) / (2 * np.pi))
    with np.errstate(invalid="ignore"):
        no_return = (r == np.inf) | (r == 0) | (r > params.range_max)
        usable = no_return | ((r >= params.range_min) & (r <= params.range_max))
    r = np.where(no_return, params.range_max, np.where(usable, r, 0.0))
    # sector edges compared in float32, like the inputs: beams sit exactly on +-pi/2
    tol = 1e-5  # the documented edge tolerance
    a32 = a.astype(np.float32)
    lo, hi = np.float32(params.right_sector[0] - tol), np.float32(params.left_sector[1] + tol)
    in_sectors = (a32 >= lo) & (a32 <= hi) & usable
    d = np.array([(r * np.cos(a))[in_sectors].sum(), (r * np.sin(a))[in_sectors].sum()])
    if not in_sectors.any():
        return 0.0, False
    rate = math.atan2(d[1], d[0]) / params.theta_geom
    return float(np.clip(rate, -params.max_yaw_rate, params.max_yaw_rate)), True


def test_paper_cases():
    # Section 2.3: dc only -> 0; dr only -> -1; dl only -> +1 (after the [-1, 1] bound).
    assert float(lidar(PAPER, _scan(centre=5.0), ANGLES).yaw_rate) == pytest.approx(0, abs=F32)
    assert float(lidar(PAPER, _scan(right=5.0), ANGLES).yaw_rate) == pytest.approx(-1, abs=F32)
    assert float(lidar(PAPER, _scan(left=5.0), ANGLES).yaw_rate) == pytest.approx(1, abs=F32)


@pytest.mark.parametrize("sign", [1, -1])
def test_single_beam_at_theta_geom_gives_unit_rate(sign):
    r = np.full(360, np.nan, np.float32)
    r[_beam(sign * math.pi / 3)] = 3.0
    assert abs(ANGLES[_beam(sign * math.pi / 3)] - sign * math.pi / 3) < 1e-6
    out = lidar(PAPER, r, ANGLES)
    assert float(out.yaw_rate) == pytest.approx(sign * 1.0, abs=F32)
    assert bool(out.valid)


def test_matches_numpy_reference_on_random_and_tunnel_scans():
    rng = np.random.default_rng(0)
    params = PAPER.replace(max_yaw_rate=10.0)  # compare unclipped as well
    for i in range(40):
        if i % 2:
            r, _ = tunnel_scan(yaw=rng.uniform(-0.6, 0.6), offset=rng.uniform(-1, 1),
                               noise=0.02, seed=i)
        else:
            r = rng.uniform(0.2, 11.0, 360).astype(np.float32)
        for p in (PAPER, params):
            want, valid = _reference(r, ANGLES, p)
            got = lidar(p, r, ANGLES)
            # float32 sums of 180 beams vs float64: ~1e-6 relative on the angle
            assert float(got.yaw_rate) == pytest.approx(want, abs=1e-5)
            assert bool(got.valid) == valid


def test_mirrored_scan_negates_rate():
    rng = np.random.default_rng(1)
    for _ in range(10):
        r = rng.uniform(0.5, 11.0, 360).astype(np.float32)
        mirrored = np.empty_like(r)
        # beam at angle a goes to -a: index i (a = -pi + i deg) -> (360 - i) % 360
        mirrored[(360 - np.arange(360)) % 360] = r
        a = float(lidar(PAPER, r, ANGLES).yaw_rate)
        b = float(lidar(PAPER, mirrored, ANGLES).yaw_rate)
        assert b == pytest.approx(-a, abs=F32)


def test_turns_toward_the_open_side_of_a_tunnel():
    # MAV yawed left (CCW) -> the tunnel continues to its right -> negative (right) turn.
    for yaw in (0.2, 0.5):
        r, a = tunnel_scan(yaw=yaw)
        assert float(lidar(PAPER, r, a).yaw_rate) < 0
        r, a = tunnel_scan(yaw=-yaw)
        assert float(lidar(PAPER, r, a).yaw_rate) > 0


def test_invalid_return_policy():
    base = _scan(centre=5.0)
    ref = lidar(PAPER, base, ANGLES)
    # NaN, negatives and -inf in a sector are excluded: same as an absent beam.
    for bad in (np.nan, -1.0, -np.inf, 0.05):
        r = _scan(centre=5.0)
        r[_beam(math.radians(70))] = bad  # left sector, otherwise empty
        out = lidar(PAPER, r, ANGLES)
        assert float(out.yaw_rate) == pytest.approx(float(ref.yaw_rate), abs=F32), bad
        assert int(out.n_beams) == int(ref.n_beams)
    # +inf, 0 (RPLidar's "no echo") and beyond range_max all mean open space at range_max.
    results = []
    for no_return in (np.inf, 0.0, 50.0, 12.0):
        r = _scan(centre=5.0)
        r[_beam(math.radians(70))] = no_return
        results.append(float(lidar(PAPER, r, ANGLES).yaw_rate))
    assert results[0] > 0
    np.testing.assert_allclose(results, results[0], atol=F32)


def test_empty_scan_is_invalid_with_zero_rate():
    for fill in (np.nan, -1.0):
        r = np.full(360, fill, np.float32)
        out = lidar(PAPER, r, ANGLES)
        assert not bool(out.valid)
        assert float(out.yaw_rate) == 0.0
        assert np.isfinite(np.asarray(out.heading))
    # returns only behind the MAV: nothing in the sectors
    r = np.full(360, np.nan, np.float32)
    r[_beam(math.pi * 0.9)] = 4.0
    assert not bool(lidar(PAPER, r, ANGLES).valid)


def test_median_filter_removes_a_spike_and_fills_a_dropout():
    r, a = tunnel_scan(yaw=0.1)
    params = PAPER.replace(median_window=5)
    clean = float(lidar(params, r, a).yaw_rate)
    spiky = r.copy()
    spiky[_beam(math.radians(80))] = 11.9  # a lone far return through a wall gap
    spiky[_beam(math.radians(-60))] = np.nan  # a dropout on the right
    assert float(lidar(params, spiky, a).yaw_rate) == pytest.approx(clean, abs=1e-4)
    assert abs(float(lidar(PAPER, spiky, a).yaw_rate) - clean) > 1e-3


@pytest.mark.parametrize("window, levels", [(3, None), (5, None), (5, 3), (9, 4), (15, 5), (17, 5),
                                           (99, 7)])  # by ranks up to 15 beams, then a sort
def test_median_matches_numpy_nanmedian(window, levels):
    # levels: ranges drawn from so few values that most windows hold ties
    rng = np.random.default_rng(window)
    from jaxheading.lidar import _masked_median

    n = 3 * window + 64
    v = rng.uniform(0.2, 10, n).astype(np.float32)
    if levels is not None:
        v = rng.integers(1, levels + 1, n).astype(np.float32)
    m = rng.random(n) > 0.3
    m[40:40 + window] = False  # one window with no voter at all
    got, keep = jax.jit(lambda v, m: _masked_median(v, m, window))(v, m)
    half = window // 2
    idx = (np.arange(n)[:, None] + np.arange(-half, half + 1)[None]) % n
    window_values = np.where(m[idx], v[idx], np.nan)
    with warnings.catch_warnings():  # all-NaN windows warn; they are compared via `keep`
        warnings.simplefilter("ignore", RuntimeWarning)
        want = np.nanmedian(window_values, axis=1)
    assert np.array_equal(np.asarray(keep), ~np.isnan(want)) and not np.asarray(keep).all()
    np.testing.assert_allclose(np.asarray(got)[np.asarray(keep)], want[np.asarray(keep)],
                               rtol=1e-6)  # float32 mean of two middles
    assert np.all(np.asarray(got)[~np.asarray(keep)] == 0.0)


def test_gradient_finite_and_matches_finite_differences():
    r, a = tunnel_scan(yaw=0.15, noise=0.02)
    r[[10, 200]] = np.nan  # excluded beams must not poison the gradient
    r[_beam(0.0)] = np.inf  # nor a clamped no-return
    params = PAPER.replace(max_yaw_rate=10.0, median_window=3)
    f = jax.jit(lambda r: jh.lidar_heading(params, r, a).yaw_rate)
    g = np.asarray(jax.grad(f)(jnp.asarray(r)))
    assert np.all(np.isfinite(g))
    i = _beam(math.radians(30))
    eps = 1e-2
    r_hi, r_lo = r.copy(), r.copy()
    r_hi[i] += eps
    r_lo[i] -= eps
    fd = (float(f(r_hi)) - float(f(r_lo))) / (2 * eps)
    assert g[i] == pytest.approx(fd, rel=0.05, abs=1e-5)  # float32 central differences
    # and a degenerate all-invalid scan gives a zero, finite gradient
    g0 = jax.grad(f)(jnp.full(360, jnp.nan))
    assert np.all(np.isfinite(np.asarray(g0)))
    # gradient wrt theta_geom too (what tuning differentiates)
    gt = jax.grad(lambda t: jh.lidar_heading(params.replace(theta_geom=t), r, a).yaw_rate)(1.0)
    assert np.isfinite(float(gt))


def test_batch_equals_loop_and_no_retrace():
    rng = np.random.default_rng(4)
    batch = rng.uniform(0.2, 11.0, (3, 5, 360)).astype(np.float32)
    traces = []

    @jax.jit
    def f(r):
        traces.append(1)
        return jh.lidar_heading(PAPER, r, ANGLES)

    out = f(batch)
    assert out.yaw_rate.shape == (3, 5)
    assert out.d_centre.shape == (3, 5, 2)
    for i in range(3):
        for j in range(5):
            single = jh.lidar_heading(PAPER, batch[i, j], ANGLES)
            assert float(out.yaw_rate[i, j]) == pytest.approx(float(single.yaw_rate), abs=F32)
    f(batch + 0.5)
    assert len(traces) == 1
    # vmapping over a population of gains is the tuning use
    thetas = jnp.linspace(0.5, 2.0, 7)
    rates = jax.vmap(lambda t: jh.lidar_heading(PAPER.replace(theta_geom=t), batch[0, 0],
                                                ANGLES).yaw_rate)(thetas)
    assert rates.shape == (7,)


def test_laserscan_fields_and_wrapped_angles():
    r, a = tunnel_scan(yaw=0.3)
    want = float(lidar(PAPER, r, a).yaw_rate)
    got = jh.lidar_heading_laserscan(PAPER, r, angle_min=-math.pi,
                                     angle_increment=2 * math.pi / 360)
    assert float(got.yaw_rate) == pytest.approx(want, abs=F32)
    # the same scan reported over [0, 2 pi): rolled ranges, angles shifted by 2 pi
    rolled = np.roll(r, -180)
    got = jh.lidar_heading_laserscan(PAPER, rolled, angle_min=0.0,
                                     angle_increment=2 * math.pi / 360, range_max=12.0)
    assert float(got.yaw_rate) == pytest.approx(want, abs=1e-5)


def test_bad_input_raises():
    with pytest.raises(ValueError, match="theta_geom"):
        jh.LidarParams(theta_geom=0.0)
    with pytest.raises(ValueError, match="median_window"):
        jh.LidarParams(median_window=4)
    with pytest.raises(ValueError, match="angles"):
        jh.lidar_heading(PAPER, np.ones(360, np.float32), np.ones(10, np.float32))
    with pytest.raises(ValueError, match="ranges"):
        jh.lidar_heading(PAPER, np.float32(1.0), np.ones(1, np.float32))
    with pytest.raises(ValueError, match="median_window"):
        jh.lidar_heading(PAPER.replace(median_window=7), np.ones(5, np.float32),
                         np.zeros(5, np.float32))
    with pytest.raises(ValueError, match="angle_increment"):
        jh.lidar_heading_laserscan(PAPER, np.ones(5, np.float32), 0.0, 0.0)


_TURN_OPEN_LEFT = np.linspace(-math.pi, math.pi, 360, endpoint=False).astype(np.float32)


@pytest.mark.parametrize("angles, valid", [
    (_TURN_OPEN_LEFT, True),
    (_TURN_OPEN_LEFT + np.float32(math.pi), True),                       # [0, 2 pi)
    (np.linspace(-math.pi, math.pi, 360).astype(np.float32), True),      # last beam on the first
    (_TURN_OPEN_LEFT - np.float32(math.pi), True),                       # [-2 pi, 0)
    (np.rad2deg(_TURN_OPEN_LEFT), False),                                # degrees
    (_TURN_OPEN_LEFT + np.float32(1e6), False),                          # far from 0
    (np.linspace(-2 * math.pi, 2 * math.pi, 360, endpoint=False).astype(np.float32), False),
    (np.where(np.arange(360) == 7, np.float32(7.0), _TURN_OPEN_LEFT), False),  # one beam
])
def test_angles_that_are_no_2d_lidars_sweep_make_the_scan_invalid(angles, valid):
    """A scan's finite angles within one turn of 0, spanning at most one turn, as a
    LaserScan's fields must be; else rate 0 and valid=False in JAX and in the NumPy runtime
    alike (degrees read as radians wrapped onto other beams and gave a valid, wrong rate)."""
    from jaxheading.runtime import HeadingRuntime
    from jaxheading.runtime.bundle import default_estimator

    ranges = np.full(360, 3.0, np.float32)
    ranges[(_TURN_OPEN_LEFT > 0.3) & (_TURN_OPEN_LEFT < 1.2)] = 10.0  # open on the left
    jax_out = jh.lidar_heading(jh.LidarParams(), ranges, angles)
    numpy_out = HeadingRuntime("lidar", default_estimator("lidar")).step_scan(ranges, angles)
    assert bool(jax_out.valid) == numpy_out.valid == valid
    if valid:
        assert float(jax_out.yaw_rate) == pytest.approx(numpy_out.yaw_rate, abs=1e-6)
    else:
        assert float(jax_out.yaw_rate) == numpy_out.yaw_rate == 0.0
    # per scan under vmap: a good scan beside the bad one keeps its command
    both = jh.lidar_heading(jh.LidarParams(), np.stack([ranges, ranges]),
                            np.stack([_TURN_OPEN_LEFT, angles]))
    assert np.asarray(both.valid).tolist() == [True, valid]
    assert float(both.yaw_rate[0]) > 0.3  # open on the left: turn left
