"""Runs that resume lose nothing and mix nothing: the CNN's training and the sweep.

- `train-cnn` interrupted at a random step (KeyboardInterrupt, as Ctrl-C) or killed
  (SIGKILL, slow) and run again ends with the same weights, bit for bit, as an
  uninterrupted run on the same device.
- A non-finite loss stops training with a clear error, and nothing is exported.
- A sweep killed at random moments and run again writes exactly the uninterrupted chunks;
  a re-run with other settings, or after the tunnel file's content changed, is refused
  before anything in OUT is written.
"""

import json
import os
import signal
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest

from jaxheading.app import cli
from jaxheading.cnn import Architecture
from jaxheading.train import cnn_train
from jaxheading.train.cnn_data import FIELDS, DataSettings, save_shards

TINY = Architecture(widths=(2, 4), dense=4)  # 128 px in: the size frames are rendered at
SETTINGS = cnn_train.TrainSettings(
    epochs=3, steps=4, batch=4, images=0, eval_images=2, arch=TINY,
    data=DataSettings(width=32, height=24), train_seeds=(100,), test_seeds=(900,))


@pytest.fixture(scope="module")
def shards(tmp_path_factory):
    """A fixed pool on disk (so the tests render only the tiny held-out set)."""
    rng = np.random.default_rng(0)
    n = 24
    data = {"x": rng.random((n, TINY.size, TINY.size, 1), np.float32),
            "label": rng.uniform(0.2, 0.8, n).astype(np.float32),
            "truth": rng.uniform(0.2, 0.8, n).astype(np.float32),
            "truth_ok": np.ones(n, bool),
            "pursuit": rng.uniform(0.2, 0.8, n).astype(np.float32)}
    assert set(data) == set(FIELDS)
    path = tmp_path_factory.mktemp("pool")
    save_shards(path, data, shard=10)
    return path


def _weights(out):
    with np.load(out / "weights.npz") as z:
        return {k: z[k] for k in z.files}


@pytest.fixture(scope="module")
def uninterrupted(shards, tmp_path_factory):
    out = tmp_path_factory.mktemp("whole")
    cnn_train.train(SETTINGS, out, log=lambda *_: None, data_dir=shards)
    return out


# steps: inside epochs 1 and 3 (the later one takes the same path: slow)
@pytest.mark.parametrize("stop_at", [3, pytest.param(9, marks=pytest.mark.slow)])
def test_train_cnn_interrupted_and_resumed_gives_the_same_weights(shards, uninterrupted,
                                                                  tmp_path, stop_at):
    out = tmp_path / "cut"
    steps = []

    def progress(kind, n):
        if kind == "step":
            steps.append(n)
            if len(steps) == stop_at:
                raise KeyboardInterrupt  # what Ctrl-C raises, between two steps

    with pytest.raises(KeyboardInterrupt):
        cnn_train.train(SETTINGS, out, progress, log=lambda *_: None, data_dir=shards)
    assert not (out / "weights.npz").exists()
    cnn_train.train(SETTINGS, out, log=lambda *_: None, data_dir=shards)  # the same command
    mine, theirs = _weights(out), _weights(uninterrupted)
    assert mine.keys() == theirs.keys()
    for k in mine:
        np.testing.assert_array_equal(mine[k], theirs[k], err_msg=k)
    assert (out / "history.csv").read_text() == (uninterrupted / "history.csv").read_text()


def test_a_diverged_run_stops_and_exports_nothing(shards, tmp_path, monkeypatch, capsys):
    out = tmp_path / "nan"
    diverging = cnn_train.TrainSettings(**{**SETTINGS.__dict__, "lr": 1e30})
    with pytest.raises(cnn_train.TrainingDiverged, match="diverged in epoch 1.*lower --lr"):
        cnn_train.train(diverging, out, log=lambda *_: None, data_dir=shards)
    assert not (out / "weights.npz").exists() and not (out / "bundle").exists()
    assert not (out / "checkpoints").exists() or not any((out / "checkpoints").iterdir())
    # the command line: one line, exit code 1, no bundle
    def diverge(*args, **kwargs):
        raise cnn_train.TrainingDiverged("training diverged in epoch 1 (mean loss nan)")

    monkeypatch.setattr(cnn_train, "train", diverge)
    assert cli.main(["train-cnn", "--out", str(tmp_path / "cli"), "--lr", "1e30"]) == 1
    err = capsys.readouterr().err
    assert "Traceback" not in err
    assert [line for line in err.splitlines() if line.startswith("jaxheading: train-cnn")
            and "diverged" in line]
    assert not (tmp_path / "cli" / "bundle").exists()


_TRAIN = textwrap.dedent("""
    import sys
    from jaxheading.train import cnn_train
    settings = cnn_train.TrainSettings.from_dict(__import__("json").loads(sys.argv[3]))
    cnn_train.train(settings, sys.argv[1], log=lambda *_: None, data_dir=sys.argv[2])
""")


@pytest.mark.slow
def test_train_cnn_killed_at_random_moments_resumes_bit_for_bit(shards, uninterrupted,
                                                                tmp_path):
    out = tmp_path / "killed"
    argv = [sys.executable, "-c", _TRAIN, str(out), str(shards),
            json.dumps({**SETTINGS.to_dict(), "data": SETTINGS.data.__dict__})]
    rng = np.random.default_rng(1)
    for _ in range(3):  # SIGKILL at a random moment after the first checkpoint appears
        proc = subprocess.Popen(argv)
        while proc.poll() is None and not (out / "checkpoints").exists():
            time.sleep(0.1)
        time.sleep(rng.uniform(0.0, 3.0))
        if proc.poll() is None:
            proc.send_signal(signal.SIGKILL)
        proc.wait()
    assert subprocess.run(argv).returncode == 0
    mine, theirs = _weights(out), _weights(uninterrupted)
    for k in theirs:
        np.testing.assert_array_equal(mine[k], theirs[k], err_msg=k)


# ---------------------------------------------------------------- sweep

TUNNEL = {"length": 6.0, "s_amplitude": 0.3, "s_wavelength": 12.0}


def _sweep_argv(tunnel, out):
    return ["sweep", "--tunnel", str(tunnel), "--cells", "2x2", "--episodes", "2",
            "--chunk", "2", "--duration", "2", "--median-window", "1", "--out", str(out)]


def _chunks(out):
    return {p.name: p.read_bytes() for p in sorted((out / "chunks").glob("chunk_*.csv"))}


def test_a_mismatched_sweep_is_refused_before_anything_is_written(tmp_path, capsys):
    tunnel = tmp_path / "t.json"
    tunnel.write_text(json.dumps(TUNNEL))
    out = tmp_path / "sweep"
    out.mkdir()
    from jaxheading.train.sweep import SweepSettings, check_sweep

    claimed = SweepSettings(method="lidar", tunnel=str(tunnel), cells=(2, 2), episodes=2,
                            chunk=2, duration=2.0, estimator={"median_window": 1},
                            tunnel_spec={**TUNNEL, "note": "another tunnel's content"})
    check_sweep(out, claimed)
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    # the same flags, but the tunnel file now holds other content: another sweep
    assert cli.main(_sweep_argv(tunnel, out)) == 1
    assert "holds a different sweep" in capsys.readouterr().err
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before  # config.json too


_SWEEP = "import sys; from jaxheading.app import cli; sys.exit(cli.main(sys.argv[1:]))"


# SIGKILL mid-sweep; an interrupted sweep's resume is also test_sweep_report_and_resume's: slow
@pytest.mark.slow
def test_a_sweep_killed_and_resumed_writes_the_uninterrupted_chunks(tmp_path):
    tunnel = tmp_path / "t.json"
    tunnel.write_text(json.dumps(TUNNEL))
    whole, cut = tmp_path / "whole", tmp_path / "cut"
    assert cli.main(_sweep_argv(tunnel, whole)) == 0
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    proc = subprocess.Popen([sys.executable, "-c", _SWEEP, *_sweep_argv(tunnel, cut)], env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    while proc.poll() is None and not list((cut / "chunks").glob("chunk_*.csv")):
        time.sleep(0.05)  # killed right after its first chunk landed, mid-flight
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    first = _chunks(cut)
    assert 1 <= len(first) < 4 or proc.returncode == 0
    for name, data in first.items():  # what a kill leaves is whole, or absent
        assert data == _chunks(whole)[name]
    assert cli.main(_sweep_argv(tunnel, cut)) == 0
    assert _chunks(cut) == _chunks(whole)
    assert (cut / "sweep.csv").read_text() == (whole / "sweep.csv").read_text()
