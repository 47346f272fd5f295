"""`train-cnn` on the inputs an adversarial review probed: each was a traceback, numpy's
advice to unpickle an untrusted file, a run whose failure blocked the corrected one, or
non-finite weights written as if valid.

- A --data shard that is no .npz archive, or not one of the CNN's frames, is a data error
  (exit 1) in one line naming the shard, and it is never unpickled.
- A run refused for its inputs (a bad shard, --real without --label paper) writes nothing
  to --out, so the corrected command runs there.
- An update that makes the weights non-finite is a divergence, as a non-finite loss is: one
  line, exit 1, and no weights, checkpoint, summary or bundle.

Each fails before anything renders, or (the divergence) trains a 1-filter network for one
step on frames made here: seconds on a 2-core CPU.
"""

import io

import numpy as np
import pytest

from jaxheading.app import cli
from jaxheading.io import InputError
from jaxheading.synthetic import tunnel_frame
from jaxheading.train import cnn_train
from jaxheading.train.cnn_data import FIELDS, load_shards, save_shards

# the review's command: a 1-filter network, one step, one frame of each evaluation set
TINY = ["--epochs", "1", "--steps", "1", "--batch", "1", "--eval-images", "1",
        "--tunnels", "1", "--test-tunnels", "1", "--render", "16x16", "--widths", "1",
        "--dense", "1"]


def _pool(n=4, **fields):
    """n frames as `sample` makes them (x (n, 128, 128, 1)), with `fields` replaced."""
    rng = np.random.default_rng(0)
    pool = {"x": rng.random((n, 128, 128, 1), np.float32),
            "label": rng.uniform(0.2, 0.8, n).astype(np.float32),
            "truth": rng.uniform(0.2, 0.8, n).astype(np.float32),
            "truth_ok": np.ones(n, bool),
            "pursuit": rng.uniform(0.2, 0.8, n).astype(np.float32)}
    assert set(pool) == set(FIELDS)
    return {**pool, **fields}


def _shard_folder(path, content: bytes):
    path.mkdir()
    (path / "shard_00000.npz").write_bytes(content)
    return path


def _npz(**arrays) -> bytes:
    buffer = io.BytesIO()
    np.savez(buffer, **arrays)
    return buffer.getvalue()


def _one_line(capsys) -> str:
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if line.strip()]
    assert "Traceback" not in err and len(lines) == 1, err
    assert lines[0].startswith("jaxheading: "), err
    return lines[0]


class PastTheChecks(Exception):
    """What the patched `_datasets` raises: the run got past every check of its inputs."""


def _stop_past_the_checks(monkeypatch):
    def stop(*args, **kwargs):
        raise PastTheChecks

    monkeypatch.setattr(cnn_train, "_datasets", stop)


UNPICKLED = "load it unsafely"  # numpy's advice for a file it takes for a pickle
NO_NPZ = {"zip_header_then_junk": b"PK\x03\x04garbagegarbage",  # probe C01: BadZipFile
          "random_bytes": np.random.default_rng(1).bytes(300)}  # probe C02: the pickle advice


@pytest.mark.parametrize("content", NO_NPZ.values(), ids=NO_NPZ)
def test_a_shard_that_is_no_npz_is_a_data_error_naming_it(tmp_path, capsys, content):
    data = _shard_folder(tmp_path / "bad", content)
    out = tmp_path / "out"
    assert cli.main(["train-cnn", *TINY, "--data", str(data), "--out", str(out)]) == 1
    line = _one_line(capsys)
    assert str(data / "shard_00000.npz") in line and UNPICKLED not in line, line
    assert not out.exists()  # refused before anything was written


# what load_shards refuses, naming the shard: (content, words of the message)
NOT_FRAMES = {
    "empty_file": (b"", "no zip archive"),
    "cut_short": (_npz(**_pool())[:300], "not a readable .npz shard"),
    "a_pickle": (b"\x80\x04junk" + bytes(64), "no zip archive"),
    "object_array": (_npz(**{**_pool(), "label": np.array([None] * 4, object)}),
                     "not a readable .npz shard"),
    "field_missing": (_npz(**{f: a for f, a in _pool().items() if f != "truth"}),
                      "lacks ['truth']"),
    "frames_without_a_channel": (_npz(**_pool(x=np.zeros((4, 128, 128), np.float32))),
                                 "x is float32 of shape (4, 128, 128)"),
    "frames_of_another_size": (_npz(**_pool(x=np.zeros((4, 64, 64, 1), np.float32))),
                               "x is float32 of shape (4, 64, 64, 1)"),
    "fewer_labels_than_frames": (_npz(**_pool(label=np.zeros(3, np.float32))), "x is"),
    "text_labels": (_npz(**_pool(label=np.array(["a"] * 4))), "label is <U1"),
    "nan_frames": (_npz(**_pool(x=np.full((4, 128, 128, 1), np.nan, np.float32))),
                   "x holds NaN"),
}


@pytest.mark.parametrize("content, words", NOT_FRAMES.values(), ids=NOT_FRAMES)
def test_load_shards_names_a_shard_that_is_not_the_cnns_frames(tmp_path, content, words):
    data = _shard_folder(tmp_path / "bad", content)
    with pytest.raises(InputError) as info:
        load_shards(data)
    message = str(info.value)
    assert message.startswith(str(data / "shard_00000.npz")) and words in message, message
    assert UNPICKLED not in message and "\n" not in message
    save_shards(tmp_path / "good", _pool(), shard=3)  # and the trainer's own shards load
    assert load_shards(tmp_path / "good")["x"].shape == (4, 128, 128, 1)


@pytest.mark.parametrize("content", [NO_NPZ["zip_header_then_junk"],
                                     NOT_FRAMES["field_missing"][0]],
                         ids=["zip_header_then_junk", "field_missing"])
def test_a_run_refused_for_its_shards_does_not_block_the_corrected_one(tmp_path, capsys,
                                                                       monkeypatch, content):
    """Probe C03: the refused run had written settings.json, so the same command with good
    shards into the same --out was refused as 'a run with other settings'."""
    bad = _shard_folder(tmp_path / "bad", content)
    good = tmp_path / "good"
    save_shards(good, _pool())
    out = tmp_path / "out"
    rc = cli.main(["train-cnn", *TINY, "--data", str(bad), "--out", str(out)])
    assert not out.exists()
    assert rc == 1 and "shard_00000.npz" in _one_line(capsys)
    _stop_past_the_checks(monkeypatch)
    with pytest.raises(PastTheChecks):
        cli.main(["train-cnn", *TINY, "--data", str(good), "--out", str(out)])
    assert (out / "settings.json").exists()


def test_real_images_without_label_paper_are_refused_before_anything_is_written(
        tmp_path, capsys, monkeypatch):
    """Probe C04: the refusal came after settings.json (and the rendered pool in data/)
    were written, and the corrected command was refused as 'a run with other settings'."""
    import imageio.v3 as iio

    real = tmp_path / "real"
    real.mkdir()
    iio.imwrite(real / "a.png", tunnel_frame(64, 48, yaw=0.3))
    out = tmp_path / "out"
    argv = ["train-cnn", *TINY, "--images", "0", "--real", str(real), "--out", str(out)]
    assert cli.main(argv) == 2  # the command line is at fault
    assert "--label paper" in _one_line(capsys)
    assert not out.exists()
    _stop_past_the_checks(monkeypatch)
    with pytest.raises(PastTheChecks):  # the image is read and labelled, then the run goes on
        cli.main([*argv, "--label", "paper"])
    assert (out / "settings.json").exists() and not (out / "data").exists()


@pytest.mark.filterwarnings("ignore:overflow encountered:RuntimeWarning")  # 1e300 in float32
def test_an_update_that_makes_the_weights_non_finite_is_a_divergence(tmp_path, capsys,
                                                                     monkeypatch):
    """Probe C06: with --lr 1e300 the one step's loss (before its update) is finite and the
    update makes the weights NaN; they were written as weights.npz, a checkpoint and a
    summary, and the bundle's export failed in a traceback."""
    pool = _pool()

    def datasets(*args, **kwargs):  # the frames made here, not rendered: seconds, not minutes
        return pool, pool, pool, None

    monkeypatch.setattr(cnn_train, "_datasets", datasets)
    out = tmp_path / "out"
    assert cli.main(["train-cnn", *TINY, "--lr", "1e300", "--out", str(out)]) == 1
    line = _one_line(capsys)
    assert "training diverged in epoch 1" in line and "lower --lr" in line, line
    assert not any((out / name).exists() for name in ("weights.npz", "summary.json",
                                                      "arch.json", "bundle", "history.csv"))
    assert not (out / "checkpoints").exists() or not any((out / "checkpoints").iterdir())
