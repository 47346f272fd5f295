"""`jaxheading tune` and `sweep` end to end on a tiny tunnel: reports, re-runs, resumes."""

import json

import pytest

from jaxheading.app import cli
from jaxheading.runtime import read_bundle

TINY = {"length": 6.0, "s_amplitude": 0.3, "s_wavelength": 12.0}


@pytest.fixture(scope="module")
def tunnel(tmp_path_factory):
    path = tmp_path_factory.mktemp("tunnel") / "tiny.json"
    path.write_text(json.dumps(TINY))
    return str(path)


def _tune(tunnel, out, *extra):
    return cli.main(["tune", "--tunnel", tunnel, "--budget", "8", "--population", "4",
                     "--episodes", "2", "--eval-episodes", "2", "--duration", "3",
                     "--out", str(out), *extra])


def test_tune_writes_a_report_and_config_reruns_it(tunnel, tmp_path, capsys):
    first = tmp_path / "first"
    assert _tune(tunnel, first) == 0
    printed = capsys.readouterr().out
    assert "paper gains" in printed and "tuned gains" in printed and "sign flips" in printed
    for name in ("config.json", "summary.json", "history.csv", "convergence.png",
                 "bundle/manifest.json"):
        assert (first / name).is_file(), name
    summary = json.loads((first / "summary.json").read_text())
    assert summary["search_rollouts"] == 8 and summary["provenance"]["tunnel"] == tunnel
    assert {"jax", "mujoco", "evosax"} <= set(summary["provenance"]["versions"])
    bundle = read_bundle(first / "bundle")  # the runtime's own reader checks it
    assert bundle.schema_version == 1 and bundle.method == "lidar"
    assert bundle.provenance["gains"] == summary["tuned_gains"]
    tuned = summary["tuned_gains"]
    assert bundle.estimator["theta_geom"] == tuned["theta_geom"]
    assert bundle.estimator["max_yaw_rate"] == tuned["max_yaw_rate"]
    # the report's own config re-runs the same experiment to the same numbers
    again = tmp_path / "again"
    assert cli.main(["tune", "--config", str(first / "config.json"), "--out", str(again)]) == 0
    rerun = json.loads((again / "summary.json").read_text())
    assert rerun["tuned_gains"] == summary["tuned_gains"]
    assert rerun["after"] == summary["after"] and rerun["before"] == summary["before"]


def test_sweep_report_and_resume(tunnel, tmp_path, capsys):
    out = tmp_path / "sweep"
    argv = ["sweep", "--tunnel", tunnel, "--cells", "2x2", "--episodes", "2", "--chunk", "4",
            "--duration", "3", "--out", str(out)]
    assert cli.main(argv) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["rollouts"] == 8 and summary["chunks_flown_now"] == 2
    for name in ("sweep.csv", "heatmap_cost.png", "heatmap_success_rate.png",
                 "bundle/manifest.json"):
        assert (out / name).is_file(), name
    table = (out / "sweep.csv").read_text()
    assert cli.main(argv) == 0  # a second run finds every chunk on disk
    assert json.loads((out / "summary.json").read_text())["chunks_flown_now"] == 0
    assert (out / "sweep.csv").read_text() == table
    assert "best cell" in capsys.readouterr().out


@pytest.mark.parametrize("argv, message", [
    (["tune", "--budget", "0"], "budget must be"),
    (["tune", "--method", "sonar"], "unknown method 'sonar'"),
    (["tune", "--population", "2"], "population"),
    (["sweep", "--cells", "3by3"], "cells must look like"),
    (["tune", "--tunnel", "nowhere"], "unknown tunnel"),
])
def test_bad_settings_fail_before_compiling(argv, message, capsys):
    assert cli.main(argv) == 2
    assert message in capsys.readouterr().err


def test_config_with_unknown_keys_is_refused(tmp_path, capsys):
    config = tmp_path / "config.json"
    config.write_text(json.dumps({"command": "tune", "budgett": 5}))
    assert cli.main(["tune", "--config", str(config)]) == 2
    assert "unknown settings" in capsys.readouterr().err


def test_fly_prints_metrics_and_writes_plots_and_video(tunnel, tmp_path, capsys):
    import imageio.v3 as iio

    out = tmp_path / "fly"
    video = tmp_path / "fly.mp4"
    assert cli.main(["fly", "--tunnel", tunnel, "--method", "lidar", "--drones", "2",
                     "--duration", "3", "--json", "--out", str(out), "--video", str(video)]) == 0
    record = json.loads(capsys.readouterr().out)
    for key in ("success_rate", "crash_rate", "mean_progress", "rms_lateral", "rms_yaw_rate",
                "sign_flips_per_s"):
        assert key in record
    assert len(record["per_drone"]) == 2 and record["tunnel"] == tunnel
    for name in ("topdown.png", "yaw_rate.png", "frames.png"):
        assert (out / name).stat().st_size > 1000, name
    frames = iio.imread(video, plugin="pyav") if False else iio.imread(video)
    assert frames.shape[0] == 30  # 3 s of 10 Hz lidar ticks, one frame each


def test_sweep_chunk_auto_is_printed_bounded_by_memory_and_kept_on_resume(tunnel, tmp_path,
                                                                          capsys,
                                                                          monkeypatch):
    out = tmp_path / "auto"
    argv = ["sweep", "--tunnel", tunnel, "--cells", "2x2", "--episodes", "2", "--duration",
            "3", "--out", str(out)]
    import jaxheading.memory

    free = {"bytes": 10**12}
    monkeypatch.setattr(jaxheading.memory, "free_bytes", lambda device: free["bytes"])
    assert cli.main(argv) == 0  # 8 episodes: one batch of all of them
    assert "chunk auto: 8 episodes per batch" in capsys.readouterr().out
    assert json.loads((out / "sweep.json").read_text())["chunk"] == 8
    free["bytes"] = 0  # a resume keeps the sweep's chunk, whatever is free now
    assert cli.main(argv) == 0
    assert "chunk auto: 8 episodes per batch (the sweep being resumed)" in \
        capsys.readouterr().out
    from jaxheading.params import default_params
    from jaxheading.sim.rollout import FlightConfig
    from jaxheading.sim.tunnel import parse_tunnel
    from jaxheading.sim.world import make_world
    from jaxheading.train.sweep import AUTO_CHUNK_SHARE, auto_chunk

    world = make_world(parse_tunnel(tunnel))
    free["bytes"] = 10**12
    per, _ = auto_chunk(world, FlightConfig(duration=3.0), default_params("lidar"), 10**6)
    assert per == 10**6 // 8  # plenty free: a million episodes in 8 chunks
    need = {"bytes": 64 * 1e6}  # 1 MB per episode in the 64-episode probe
    monkeypatch.setattr(jaxheading.memory, "needed_bytes", lambda compiled: need["bytes"])
    free["bytes"] = 100e6
    per, why = auto_chunk(world, FlightConfig(duration=3.0), default_params("lidar"), 10**6)
    assert per == int(AUTO_CHUNK_SHARE * 100) and "1.00 MB per episode" in why


def test_a_value_error_from_the_run_is_one_line(monkeypatch, tmp_path, capsys):
    from jaxheading.train import tune

    def refuse(settings, say=print):
        raise ValueError("a problem only the run sees")

    monkeypatch.setattr(tune, "run_tune", refuse)
    argv = ["tune", "--tunnels", "straight", "--out", str(tmp_path / "t")]
    assert cli.main(argv) == 1
    err = capsys.readouterr().err
    assert err == "jaxheading: tune: a problem only the run sees\n"


def test_an_interrupted_tune_leaves_the_folders_report_whole(tunnel, tmp_path, monkeypatch):
    # config.json is written with the report at the end: a re-run stopped midway leaves the
    # old report as it was, not the new config over the old results
    out = tmp_path / "tune"
    assert _tune(tunnel, out) == 0
    before = {name: (out / name).read_bytes() for name in ("config.json", "summary.json")}
    from jaxheading.train import evaluation

    def stopped(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(evaluation, "evaluate_bank", stopped)
    assert _tune(tunnel, out, "--seed", "5") == 130  # "tune: interrupted"
    assert {name: (out / name).read_bytes() for name in before} == before
