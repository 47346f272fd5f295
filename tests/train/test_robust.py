"""Tuning across tunnel families: per-episode tunnels, the robust objective, and the held-out
evaluation that `tune`, `evaluate` and `fly --bundle` share."""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxheading.app import cli
from jaxheading.params import default_params
from jaxheading.sim import families
from jaxheading.sim.bank import bank_of, make_bank, pick, with_sensors
from jaxheading.sim.rollout import FlightConfig, rollout
from jaxheading.sim.tunnel import TunnelSpec
from jaxheading.train.cost import hard_cost, objective, worst_count

# short tunnels (8 m) so a tune or an evaluation is a few compiled seconds
TINY = {"name": "tiny", "ranges": {"length": 8.0, "width": [2.5, 4.0], "height": 3.0,
                                   "s_wavelength": [16.0, 24.0], "curvature": [0.0, 0.15],
                                   "segment_length": 1.0, "lidar_noise": [0.005, 0.02]},
        "train_seeds": [0, 100], "heldout_seeds": [100, 200]}


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    path = tmp_path_factory.mktemp("family") / "tiny.json"
    path.write_text(json.dumps(TINY))
    return str(path)


def test_same_family_and_seed_give_the_same_tunnel(tiny):
    family = families.load_family(tiny)
    a, b = (make_bank(family, [100, 101]) for _ in range(2))
    for x, y in zip(jax.tree.leaves(a.tunnels), jax.tree.leaves(b.tunnels), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    assert a.draws[0].spec != a.draws[1].spec  # and two seeds are two tunnels


def test_each_episode_flies_its_own_tunnel_as_if_alone(tiny):
    family = families.load_family(tiny)
    bank = make_bank(family, [0, 1])
    config = FlightConfig(method="lidar", duration=3.0)
    params = default_params("lidar")
    key = jax.random.key(7)
    batch = jax.jit(jax.vmap(lambda i: rollout(bank.world, config, params, key,
                                               pick(bank.tunnels, i))[0]))(jnp.arange(2))
    lateral = np.asarray(batch.rms_lateral)
    assert lateral[0] != lateral[1]  # one key, two tunnels: two flights
    for i, world in enumerate(bank.worlds):
        # the same as that tunnel as a jit constant, with its drawn lidar noise
        own = with_sensors(config, bank.draws[i].sensors)
        alone = jax.jit(lambda k, w=world, c=own: rollout(w, c, params, k)[0])(key)
        np.testing.assert_allclose(float(alone.rms_lateral), lateral[i], rtol=1e-5)


def test_cvar10_is_the_mean_of_the_worst_tenth():
    costs = np.array([[0.0] * 18 + [5.0, 9.0], [1.0] * 20])
    assert worst_count(20) == 2
    np.testing.assert_allclose(np.asarray(objective(costs, "cvar10")), [7.0, 1.0])
    np.testing.assert_allclose(np.asarray(objective(costs, "mean")), [0.7, 1.0])
    with pytest.raises(ValueError, match="unknown objective"):
        objective(costs, "median")


def test_a_gain_best_on_one_tunnel_loses_to_a_robust_one_on_the_family():
    """Gentle turning (large theta_geom) is at least as good in a straight tunnel, and
    crashes in a tight S; the paper's pi/3 gets through both: the family's objective must
    rank them the other way round from the easy tunnel's."""
    easy = TunnelSpec(length=12.0, width=3.0, s_amplitude=0.0, segment_length=1.0)
    tight = TunnelSpec(length=12.0, width=2.2, s_amplitude=1.2, s_wavelength=10.0,
                       segment_length=1.0)
    bank = bank_of([families.Draw(easy, {}), families.Draw(tight, {})], seeds=[0, 1])
    config = FlightConfig(method="lidar", duration=30.0)
    gentle = default_params("lidar").replace(theta_geom=3.0)
    robust = default_params("lidar")  # theta_geom pi/3
    keys = jax.random.split(jax.random.key(3), 4)
    fly = jax.jit(jax.vmap(lambda p, k, i: rollout(bank.world, config, p, k,
                                                   pick(bank.tunnels, i))[0],
                           in_axes=(None, 0, 0)))

    def costs(params, tunnel_index):
        return np.asarray(hard_cost(fly(params, keys, jnp.full(4, tunnel_index))))

    on_easy = {n: costs(p, 0) for n, p in (("gentle", gentle), ("robust", robust))}
    on_tight = {n: costs(p, 1) for n, p in (("gentle", gentle), ("robust", robust))}
    assert on_easy["gentle"].mean() <= on_easy["robust"].mean() + 0.05
    family_cost = {n: np.concatenate([on_easy[n], on_tight[n]]) for n in on_easy}
    for name in ("mean", "cvar10"):
        assert float(objective(family_cost["robust"], name)) < \
            float(objective(family_cost["gentle"], name)), name


def _tune(tunnels, out, *extra):
    return cli.main(["tune", "--tunnels", tunnels, "--budget", "8", "--population", "4",
                     "--episodes", "2", "--eval-episodes", "4", "--eval-tunnels", "2",
                     "--train-tunnels", "2", "--duration", "4", "--out", str(out), *extra])


def test_tune_on_a_family_and_evaluate_reproduces_its_held_out_figures(tiny, tmp_path,
                                                                         capsys):
    out = tmp_path / "tune"
    assert _tune(tiny, out) == 0
    printed = capsys.readouterr().out
    assert "held-out tunnels of" in printed and "worst held-out tunnels" in printed
    summary = json.loads((out / "summary.json").read_text())
    assert summary["provenance"]["family"]["name"] == "tiny"
    for name in ("robustness.png", "heldout_paper.csv", "heldout_tuned.csv"):
        assert (out / name).is_file(), name
    seeds = {r["seed"] for r in summary["worst_tunnels"]}
    assert seeds <= {100, 101}  # judged on held-out seeds only
    assert cli.main(["evaluate", str(out / "bundle"), "--episodes", "4", "--eval-tunnels",
                     "2", "--duration", "4", "--json"]) == 0
    record = json.loads(capsys.readouterr().out)
    assert record["tunnels"] == tiny and record["seed"] == 1  # from the bundle's provenance
    for key in ("cost", "success_rate", "rms_lateral", "sign_flips_per_s"):
        assert record["bundle"]["overall"][key] == pytest.approx(summary["after"][key],
                                                                  rel=1e-6), key
        assert record["paper"]["overall"][key] == pytest.approx(summary["before"][key],
                                                                 rel=1e-6), key


# the family version, test_tune_on_a_family_and_evaluate_reproduces_..., stays fast: slow
@pytest.mark.slow
def test_fly_bundle_reproduces_a_one_tunnel_tune(tmp_path, capsys):
    tunnel = tmp_path / "t.json"
    tunnel.write_text(json.dumps({"length": 6.0, "s_amplitude": 0.3, "s_wavelength": 12.0}))
    out = tmp_path / "tune"
    assert _tune(str(tunnel), out, "--objective", "cvar10") == 0
    summary = json.loads((out / "summary.json").read_text())
    capsys.readouterr()
    # tune judges on episodes of seed + 1 = 1; `fly` drone j flies episode j
    assert cli.main(["fly", "--bundle", str(out / "bundle"), "--tunnel", str(tunnel),
                     "--drones", "4", "--seed", "1", "--duration", "4", "--json"]) == 0
    flown = json.loads(capsys.readouterr().out)
    for key in ("success_rate", "rms_lateral", "sign_flips_per_s", "mean_progress_frac"):
        assert flown[key] == pytest.approx(summary["after"][key], rel=1e-6), key
    assert flown["theta_geom"] == pytest.approx(summary["tuned_gains"]["theta_geom"])


@pytest.mark.parametrize("ranges, message", [
    ({"lenght": 8.0}, "unknown key 'lenght'"),
    ({"width": [4.0, 3.0]}, "width min 4 > max 3"),
    ({"width": [0.5, 3.0]}, "no room for the MAV"),
    ({"width": [float("nan"), 3.0]}, "must be finite"),
])
def test_a_bad_family_file_is_one_line(ranges, message, tmp_path, capsys):
    path = tmp_path / "bad.json"
    path.write_text(json.dumps({"ranges": ranges}))
    assert _tune(str(path), tmp_path / "out") == 2
    err = capsys.readouterr().err
    assert err.startswith("jaxheading: ") and message in err
    assert len(err.strip().splitlines()) == 1


def test_overlapping_seed_ranges_are_one_line(tmp_path, capsys):
    path = tmp_path / "overlap.json"
    path.write_text(json.dumps({**TINY, "heldout_seeds": [50, 150]}))
    assert _tune(str(path), tmp_path / "out") == 2
    err = capsys.readouterr().err
    assert "overlap" in err and len(err.strip().splitlines()) == 1


def test_fly_bundle_refuses_flags_that_change_it(tmp_path, capsys):
    from jaxheading.export import export_bundle

    bundle = export_bundle(tmp_path / "b", default_params("lidar"))
    assert cli.main(["fly", "--bundle", str(bundle), "--theta-geom", "1.0",
                     "--duration", "1"]) == 2
    assert "flies the bundle's own settings" in capsys.readouterr().err
    assert cli.main(["fly", "--bundle", str(bundle), "--method", "depth",
                     "--duration", "1"]) == 2
    assert "is a lidar bundle" in capsys.readouterr().err


@pytest.mark.parametrize("method", ["cnn"])  # its network comes from the bundle too
def test_fly_bundle_flies_camera_and_cnn_bundles_with_their_settings(method, tmp_path,
                                                                      capsys):
    from flax import nnx

    from jaxheading.cnn import Architecture, HeadingCNN
    from jaxheading.export import export_bundle

    model = None
    params = default_params(method).replace(beta=3.0)
    if method == "cnn":
        model = HeadingCNN(Architecture(widths=(4, 8), dense=8, size=32), rngs=nnx.Rngs(0))
        params = params.replace(size=32)
    bundle = export_bundle(tmp_path / "b", params, model=model)
    assert cli.main(["fly", "--bundle", str(bundle), "--tunnel", "straight", "--drones", "1",
                     "--duration", "0.5", "--json"]) == 0
    flown = json.loads(capsys.readouterr().out)
    assert flown["method"] == method and flown["beta"] == pytest.approx(3.0)


def test_evaluate_flies_the_potential_field_when_asked(tmp_path, capsys):
    bundle = tmp_path / "lidar"
    assert cli.main(["export", "--method", "lidar", "--out", str(bundle)]) == 0
    capsys.readouterr()
    assert cli.main(["evaluate", str(bundle), "--field-gain", "2", "--tunnels", "straight"]) == 2
    assert "--field-gain: needs --avoid-walls" in capsys.readouterr().err
    assert cli.main(["evaluate", str(bundle), "--tunnels", "straight", "--episodes", "2",
                     "--duration", "1", "--no-paper", "--avoid-walls", "--field-gain", "2",
                     "--json"]) == 0
    record = json.loads(capsys.readouterr().out)
    assert record["avoid_walls"] is True and record["field_gain"] == 2.0
    assert record["field_law"] == "balance"  # the default law takes --field-gain
    assert cli.main(["evaluate", str(bundle), "--tunnels", "straight", "--episodes", "2",
                     "--duration", "1", "--no-paper", "--avoid-walls", "--field-law",
                     "inverse_square", "--field-gain", "0.7", "--json"]) == 0
    record = json.loads(capsys.readouterr().out)
    assert record["field_law"] == "inverse_square" and record["field_gain"] == 0.7
    assert cli.main(["evaluate", str(bundle), "--field-law", "balance"]) == 2
    assert "--field-law: needs --avoid-walls" in capsys.readouterr().err


def test_report_json_is_strict(tmp_path):
    """Before: write_json used json.dumps(default=float): tune's summary.json `bins` and
    evaluate's evaluation.json held `"curvature_max": Infinity`, which no JSON reader takes."""
    from jaxheading.runtime import jsonio
    from jaxheading.train import report

    path = report.write_json(tmp_path / "summary.json", {
        "bins": [{"curvature_min": np.float64(0.2), "curvature_max": float("inf")}],
        "cost": np.float32("nan"), "seeds": np.arange(2)})
    assert jsonio.loads(path.read_text()) == {
        "bins": [{"curvature_min": 0.2, "curvature_max": None}], "cost": None, "seeds": [0, 1]}


def test_a_numpy_integer_is_refused_with_a_message_that_says_why():
    """np.int64(4) is an integer in [1, 4096], but not one a settings file holds: the
    refusal names the NumPy type and the fix instead of contradicting itself. Python
    numbers in range pass; out of range they keep the plain message."""
    import re

    import numpy as np

    from jaxheading.train.limits import check_number

    assert check_number("episodes", 4) == 4
    for value in (np.int64(4), np.float32(0.5)):
        with pytest.raises(ValueError, match=re.escape(
                f"got {value!r} (a NumPy {type(value).__name__}: settings hold Python numbers")):
            check_number("episodes", value)
    with pytest.raises(ValueError, match=r"episodes must be an integer in \[1, 4096\], got 5000$"):
        check_number("episodes", 5000)
