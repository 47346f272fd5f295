"""`jaxheading paper`: the statistics on synthetic traces, the one-line errors, and one tiny
run of the command end to end."""

import json
import math
import types

import numpy as np
import pytest
from scipy import stats as sps

from jaxheading.app import cli
from jaxheading.app import paper as paper_app
from jaxheading.runtime.schema import PAPER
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


def _args(**kw):
    base = dict(methods=None, weights=None)
    return types.SimpleNamespace(**{**base, **kw})


def test_the_plan_skips_c_without_a_bundle_and_says_how_to_get_one():
    methods, model, notes = paper_app._plan(_args())
    assert methods == ["depth", "contour", "lidar"] and model is None
    assert len(notes) == 1 and "jaxheading train-cnn" in notes[0]
    assert paper_app._plan(_args(methods="d,b"))[0] == ["contour", "lidar"]  # paper order
    assert [k for k, *_ in paper_app._flights(["depth", "cnn", "lidar"])] == [
        "depth", "cnn", "cnn@mjolkudd", "lidar"]
    assert [t.site for t in PAPER.trials] == ["mjolkudd", "mjolkudd", "mine790", "mjolkudd"]
    assert paper_app._span("depth") == pytest.approx(0.4)
    assert paper_app._span("cnn") == paper_app._span("contour") == pytest.approx(0.2)


@pytest.mark.parametrize("argv, code, text", [
    (["--methods", "depth,sonar"], 2, "unknown method 'sonar'"),
    (["--methods", "cnn"], 2, "jaxheading train-cnn"),
    (["--methods", "lidar", "--weights", "x"], 2, "not in --methods"),
    (["--methods", "cnn", "--weights", "{missing}"], 1, "nope: no such file"),
    (["--methods", "c", "--weights", "{corrupt}"], 1, "manifest.json"),
])
def test_bad_arguments_are_one_line_errors(tmp_path, capsys, argv, code, text):
    corrupt = tmp_path / "corrupt"
    corrupt.mkdir()
    (corrupt / "manifest.json").write_text("{not json")
    argv = [a.format(missing=tmp_path / "nope", corrupt=corrupt) for a in argv]
    assert cli.main(["paper", "--out", str(tmp_path / "out"), *argv]) == code
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("jaxheading: paper: ") and text in err[0]
    assert not (tmp_path / "out").exists()


# three flights' compiles, the suite's longest case (150 s on 2 cores): slow
@pytest.mark.slow
def test_a_tiny_run_writes_the_figures_paper_json_and_the_table(tmp_path, capsys):
    from flax import nnx

    from jaxheading.cnn import Architecture, CnnParams, HeadingCNN
    from jaxheading.export import export_bundle

    bundle = tmp_path / "cnn"
    model = HeadingCNN(Architecture(widths=(2, 4), dense=4, size=32), rngs=nnx.Rngs(0))
    export_bundle(bundle, CnnParams(size=32), model=model,
                  provenance={"created": "2026-01-01T00:00:00+00:00",
                              "jaxheading_version": "0", "metrics": {"val_mape": 9.5},
                              "settings": {"images": 100, "epochs": 2, "steps": 3,
                                           "batch": 4, "data": {"width": 64, "height": 48,
                                                                "label_size": 512}}})
    out = tmp_path / "paper"
    assert cli.main(["paper", "--out", str(out), "--methods", "b,c", "--weights", str(bundle),
                     "--duration", "0.5", "--camera", "32x24", "--drones", "1"]) == 0
    text = capsys.readouterr().out
    assert "32x24" in text and "640x480" in text  # says it flew smaller than the paper
    for name in ("yaw_rates.png", "fig09_contour.png", "fig11_cnn.png", "report.md"):
        assert (out / name).stat().st_size > 1000, name
    record = json.loads((out / "paper.json").read_text())
    assert {"settings", "statements", "cnn", "figures", "flights"} <= set(record)
    assert {"fig10", "fig12", "cnn_mjolkudd_rates", "fig09", "fig11"} <= set(record["figures"])
    assert set(record["flights"]) == {"contour", "cnn", "cnn@mjolkudd"}
    assert [r["id"] for r in record["statements"]] == ["a1", "a2", "a3", "b1", "b2", "c1",
                                                      "c2", "d1"]
    assert len(record["figures"]["fig12"]["yaw_rate"][0]) == 10  # 0.5 s at 20 Hz
    assert len(record["figures"]["fig11"]["frames"]) == 4
    assert record["cnn"]["mape_validation"] == 9.5 and record["cnn"]["images"] == 100
    for key, flight in record["flights"].items():  # the statistic is the rollout's metric
        assert flight["stats"]["sign_flips_per_s"] == pytest.approx(
            flight["metrics"]["sign_flips_per_s"], abs=1e-5), key
        assert flight["stats"]["ticks"] == 10 and "toward_open" in flight["stats"]
    assert "a1  a) depth in mjolkudd" in text and "-> NOT MEASURED" in text  # a, d not flown
