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
import shutil
import signal
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest

from jaxheading.app import cli
from jaxheading.cnn import Architecture
from jaxheading.runtime import jsonio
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
    for name in ("summary.json", "arch.json"):  # strict JSON: a metric the data lacks is null
        jsonio.loads((out / name).read_text())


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


@pytest.mark.slow  # the cheap variant: test_train.py, test_a_chunk_that_is_not_its_own_items_...
def test_a_chunk_copied_onto_another_index_is_flown_again(tmp_path, capsys):
    argv = ["sweep", "--tunnels", "straight", "--cells", "2x1", "--episodes", "1", "--chunk",
            "1", "--duration", "1", "--out", str(tmp_path / "sw")]
    assert cli.main(argv) == 0
    whole = (tmp_path / "sw" / "sweep.csv").read_text()
    chunks = tmp_path / "sw" / "chunks"
    (chunks / "chunk_00001.csv").write_bytes((chunks / "chunk_00000.csv").read_bytes())
    assert cli.main(argv) == 0  # cell 1's chunk held cell 0's episode: flown again
    assert "1 chunks flown now" in capsys.readouterr().out
    assert (tmp_path / "sw" / "sweep.csv").read_text() == whole  # both cells, each once


def test_a_changed_family_file_is_refused_before_anything_is_written(tmp_path, monkeypatch):
    from jaxheading.sim import families

    family = tmp_path / "fam.json"
    content = families.family_to_dict(families.FAMILIES["mixed"])
    family.write_text(json.dumps(content))
    settings = cnn_train.TrainSettings(**{**SETTINGS.__dict__, "family": str(family)})

    def past_the_check(*args, **kwargs):
        raise RuntimeError("past the settings check")

    monkeypatch.setattr(cnn_train, "_datasets", past_the_check)
    out = tmp_path / "run"
    with pytest.raises(RuntimeError, match="past the settings check"):
        cnn_train.train(settings, out)
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    # the same path, other content: another run (settings.json holds only the path)
    wider = {**content["ranges"], "width": [content["ranges"]["width"][0], 19.0]}
    family.write_text(json.dumps({**content, "ranges": wider}))
    with pytest.raises(ValueError, match="other settings"):
        cnn_train.train(settings, out)
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
    family.write_text(json.dumps(content))  # back as it was: the same run again
    with pytest.raises(RuntimeError, match="past the settings check"):
        cnn_train.train(settings, out)


def test_evaluation_rows_have_the_same_columns_whatever_the_data_holds(tmp_path):
    n = 6
    pred = np.linspace(0.2, 0.8, n)
    full = {"label": np.full(n, 0.5), "truth": np.full(n, 0.4), "truth_ok": np.ones(n, bool),
            "pursuit": np.full(n, 0.6)}
    bare = {"label": np.full(n, 0.5), "truth": np.zeros(n), "truth_ok": np.zeros(n, bool)}
    rich, poor = cnn_train.evaluate(pred, full), cnn_train.evaluate(pred, bare)
    assert rich.keys() == poor.keys()
    assert np.isnan(poor["truth_mae"]) and np.isnan(poor["pursuit_mae"])
    np.testing.assert_allclose(rich["truth_mae"], np.mean(np.abs(pred - 0.4)))
    # a history with such rows reads back (NaN cells too), to the epoch asked for
    rows = [{"epoch": e, **{f"test_{k}": v for k, v in (rich if e % 2 else poor).items()}}
            for e in (1, 2, 3)]
    cnn_train._write_history(tmp_path, rows)
    back = cnn_train._read_history(tmp_path, 2)
    assert [r["epoch"] for r in back] == [1, 2]
    np.testing.assert_equal(back, rows[:2])
    (tmp_path / "history.csv").write_text("epoch,test_mae\n1,\n")  # a blank cell
    with pytest.raises(ValueError, match="history.csv: not a history"):
        cnn_train._read_history(tmp_path, 1)


def _truncate_checkpoint(out, epoch):
    files = [p for p in (out / "checkpoints" / str(epoch)).rglob("ocdbt.process_0/d/*")
             if p.is_file()]
    assert files
    for path in files:
        path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])


def test_a_truncated_checkpoint_falls_back_to_the_older_one(shards, uninterrupted, tmp_path,
                                                            monkeypatch, capsys):
    out = tmp_path / "cut"
    shutil.copytree(uninterrupted, out)
    (out / "weights.npz").unlink()
    _truncate_checkpoint(out, 3)  # the newest of the two kept
    said = []
    cnn_train.train(SETTINGS, out, log=said.append, data_dir=shards)
    assert any("does not restore" in line and "resuming from epoch 2" in line for line in said)
    mine, theirs = _weights(out), _weights(uninterrupted)
    for k in theirs:  # epoch 3 trained again from epoch 2's checkpoint: the same weights
        np.testing.assert_array_equal(mine[k], theirs[k], err_msg=k)
    assert (out / "history.csv").read_text() == (uninterrupted / "history.csv").read_text()
    # neither kept checkpoint restores: one error naming the newest
    for epoch in (2, 3):
        _truncate_checkpoint(out, epoch)
    with pytest.raises(cnn_train.CheckpointUnreadable,
                       match=r"checkpoints/3: the checkpoint does not restore"):
        cnn_train.train(SETTINGS, out, log=lambda *_: None, data_dir=shards)
    # the command line: one line, exit code 1
    def unreadable(*args, **kwargs):
        raise cnn_train.CheckpointUnreadable(f"{out}/checkpoints/3: the checkpoint does not "
                                             f"restore")

    monkeypatch.setattr(cnn_train, "train", unreadable)
    assert cli.main(["train-cnn", "--out", str(tmp_path / "cli")]) == 1
    err = capsys.readouterr().err
    assert err.startswith("jaxheading: ") and err.count("\n") == 1 and "checkpoints/3" in err
