"""Hostile inputs to every entry point: one line on stderr, `jaxheading: WHERE: what`, exit 2
for a usage error (the command line or a settings file) and 1 for a data error (a file the
command reads). Each case fails before anything compiles; the batch test compiles lidar.
"""

import json
import os

import numpy as np
import pytest

from jaxheading import memory
from jaxheading.app import cli
from jaxheading.app.estimate import _overlay_names
from jaxheading.runtime.bundle import default_estimator, write_bundle
from jaxheading.synthetic import tunnel_frame, tunnel_scan

TUNNELS = {  # tunnel JSON files: name -> content
    "inf_length.json": '{"length": Infinity}',
    "neg_seed.json": '{"seed": -1}',
    "frac_seed.json": '{"seed": 1.5}',
    "inf_width.json": '{"width": Infinity}',
    "nan_height.json": '{"height": NaN}',
    "list.json": "[30, 3.5]",
    "unknown.json": '{"lenght": 30}',
    "long.json": '{"length": 1e6}',
    "many_segments.json": '{"length": 1200, "segment_length": 0.2}',
    "clutter.json": '{"clutter": 100000000}',
    "text_length.json": '{"length": "30"}',
    "bool_clutter.json": '{"clutter": true}',
    "broken.json": '{"length": 3',
    "twice.json": '{"length": 30, "length": 40}',
}


@pytest.fixture(scope="module")
def d(tmp_path_factory):
    d = tmp_path_factory.mktemp("hostile")
    for name, text in TUNNELS.items():
        (d / name).write_text(text)
    (d / "corrupt.npz").write_bytes(b"PK\x03\x04" + b"\x00" * 64)  # a zip header, then junk
    (d / "pickled.npz").write_bytes(b"\x80\x04junk")
    (d / "header.csv").write_text("angle,range\n")
    import imageio.v3 as iio

    iio.imwrite(d / "wide.png", np.zeros((16, 9000, 3), np.uint8))  # past 8192 px a side
    np.savez(d / "long_scan.npz", ranges=np.ones(70000), angles=np.zeros(70000))
    (d / "random.bag").write_bytes(np.random.default_rng(0).bytes(4096))
    (d / "empty").mkdir()
    (d / "folder.png").mkdir()
    (d / "file").write_text("x")
    (d / "config_list.json").write_text("[1, 2]")
    (d / "config_deep.json").write_text("[" * 100000 + "]" * 100000)  # past the recursion limit
    (d / "deep_scan.json").write_text('{"ranges": ' + "[" * 100000 + "]" * 100000
                                      + ', "angles": [0]}')
    (d / "run_list").mkdir()  # a train-cnn --out whose settings.json is no object
    (d / "run_list" / "settings.json").write_text("[1]")
    for name, provenance in {"tunnels_list": {"tunnels": ["mixed"]},
                             "seed_huge": {"tunnels": "straight", "seed": 10**30},
                             "seed_negative": {"tunnels": "straight", "seed": -7}}.items():
        write_bundle(d / f"bundle_{name}", "lidar", default_estimator("lidar"),
                     provenance=provenance)
    for key, value in {"seed": "x", "episodes": 2.5, "estimator": [1], "tunnel": 5,
                       "method": ["lidar"], "duration": True, "out": 3}.items():
        (d / f"config_{key}.json").write_text(json.dumps({"command": "tune", key: value}))
    (d / "config_null.json").write_text(json.dumps({"command": "sweep", "tunnels": "straight",
                                                    "seed": None, "weights": None}))
    (d / "big_field.csv").write_text("angle,range\n" + "1" * 200000 + ",2\n")
    angles = tunnel_scan(64)[1].tolist()
    (d / "dangling").symlink_to(d / "nowhere")
    (d / "both_angles.json").write_text(json.dumps({"ranges": [2.0] * 64, "angles": angles,
                                                    "angle_min": 0.0,
                                                    "angle_increment": 0.1}))
    (d / "underscore.csv").write_text("angle,range\n" + "".join(
        f"{a},{'1_0' if i == 3 else 2.0}\n" for i, a in enumerate(angles)))
    (d / "text_angles.json").write_text(json.dumps({"ranges": [2.0] * 64,
                                                    "angles": [str(a) for a in angles]}))
    for name, text in {"deep": "[" * 100000 + "]" * 100000,
                       "twice": '{"widths": [4], "dense": 8, "kernel": 3, "dropout": 0.5, '
                                '"size": 32, "size": 64}',
                       "fraction": '{"widths": [4.9], "dense": 8, "kernel": 3, "dropout": 0.5, '
                                   '"size": 32}'}.items():
        (d / f"arch_{name}").mkdir()
        (d / f"arch_{name}" / "arch.json").write_text(text)
    bad_bundle = d / "bad_bundle"
    bad_bundle.mkdir()
    (bad_bundle / "manifest.json").write_text("{not json")
    write_bundle(d / "lidar_bundle", "lidar", default_estimator("lidar"))
    return d


def _expand(argv, d):
    return [str(d / a[1:]) if a.startswith("@") else a for a in argv]


USAGE, DATA = 2, 1
CASES = [
    # estimate: a bad input is a data error named by its file
    (["estimate", "lidar", "@corrupt.npz"], DATA, "corrupt.npz: cannot read scan: not a valid"),
    (["estimate", "lidar", "@header.csv"], DATA, "header.csv: CSV has a header but no rows"),
    (["estimate", "lidar", "@empty"], DATA, "not a scan file"),
    (["estimate", "lidar", "@deep_scan.json"], DATA, "cannot read scan: nested more than 32"),
    (["estimate", "contour", "@folder.png"], DATA, "folder.png: is a folder, not a file"),
    (["estimate", "contour", "@missing.png"], DATA, "missing.png: no such file"),
    (["estimate", "contour", "@wide.png"], DATA, "9000x16 px is too large (at most 8192"),
    (["estimate", "lidar", "@long_scan.npz"], DATA,  # refused from the .npy header
     "array ranges of shape (70000,) is too large (at most 65536 values)"),
    (["estimate", "cnn", "@random.bag", "--weights", "@corrupt.npz"], DATA,
     "corrupt.npz: cannot read CNN weights: not a valid .npz"),
    (["estimate", "cnn", "x.png", "--weights", "@empty"], DATA, "weights.npz: no such file"),
    (["estimate", "contour", "x.png", "--overlay", "@file"], USAGE,
     "--overlay: ", ),
    (["estimate", "depth", "x.png", "--k", "65"], USAGE, "an integer in [2, 64]"),
    (["estimate", "lidar", "x.npz", "--median-window", "101"], USAGE, "an odd integer in [1, 99]"),
    (["estimate", "contour", "x.png", "--beta", "inf"], USAGE, "--beta: must be a finite"),
    (["estimate", "sideways", "x.png"], USAGE, "method: invalid choice"),
    (["estimate", "lidar", "x.npz", "--beta", "2"], USAGE, "--beta applies to method"),
    # export
    (["export", "--method", "lidar", "--out", "@file"], USAGE, "--out: "),
    (["export", "--method", "depth", "--set", "k=1000000000", "--out", "@new"], USAGE,
     "estimator.k must be an integer in [2, 64]"),
    (["export", "--method", "depth", "--set", "patch=101", "--out", "@new"], USAGE,
     "an odd integer in [1, 99]"),
    (["export", "--method", "cnn", "--weights", "@corrupt.npz", "--out", "@new"], DATA,
     "cannot read CNN weights: not a valid .npz"),
    (["export", "--method", "cnn", "--weights", "@pickled.npz", "--out", "@new"], DATA,
     "(pickled data)"),
    (["export", "--bundle", "@bad_bundle", "--out", "@new"], DATA, "manifest.json"),
    (["export", "--method", "lidar"], USAGE, "required: --out"),
    # tunnels, through `tunnel` and `fly` (both fail before building anything)
    *[(["tunnel", f"@{name}"], USAGE, message) for name, message in {
        "inf_length.json": "length must be finite", "neg_seed.json": "seed must be in [0, ",
        "frac_seed.json": "seed must be an integer", "inf_width.json": "width must be finite",
        "nan_height.json": "height must be finite", "list.json": "expected a JSON object",
        "unknown.json": "unknown keys ['lenght']", "long.json": "length must be in (2, 5000]",
        "many_segments.json": "more than 5000 wall segments",
        "clutter.json": "clutter must be in [0, 200]",
        "text_length.json": "length must be a number", "bool_clutter.json": "clutter must be an",
        "broken.json": "invalid JSON", "missing.json": "does not exist",
        "twice.json": "duplicate key 'length'"}.items()],
    (["fly", "--tunnel", "@inf_width.json"], USAGE, "--tunnel: bad tunnel: width must be"),
    (["fly", "--tunnel", "random:-1"], USAGE, "integer seed in [0, 2**31 - 1]"),
    (["fly", "--tunnel", "random:x"], USAGE, "random:SEED"),
    (["tunnel", "mjolkudd", "--xml", "@empty"], USAGE, "is a folder; give a file name"),
    # fly
    (["fly", "--drones", "0"], USAGE, "--drones: must be an integer in [1, 1048576]"),
    (["fly", "--drones", "100000000"], USAGE, "--drones: must be an integer in [1, 1048576]"),
    (["fly", "--duration", "inf"], USAGE, "--duration: must be a finite number > 0"),
    (["fly", "--duration", "nan"], USAGE, "--duration: must be a finite number > 0"),
    (["fly", "--duration", "1e9"], USAGE, "--duration: must be at most 14400 s"),
    (["fly", "--seed", "-1"], USAGE, "--seed: must be an integer in [0, 2147483647]"),
    (["fly", "--seed", str(2**32)], USAGE, "--seed: must be an integer in [0, 2147483647]"),
    (["fly", "--out", "@file"], USAGE, "--out: "),
    (["fly", "--out", "@file/sub"], USAGE, "is a file, so"),
    (["fly", "--video", "@empty"], USAGE, "--video: "),
    (["fly", "--method", "cnn"], USAGE, "method cnn needs --weights"),
    (["fly", "--method", "cnn", "--weights", "@corrupt.npz"], DATA, "cannot read CNN weights"),
    # sweep and tune: flags, --config and --out
    (["sweep", "--cells", "0x5"], USAGE, "cells must be in [1, 256]"),
    (["sweep", "--cells", "1000x1000"], USAGE, "cells must be in [1, 256]"),
    (["sweep", "--chunk", "0"], USAGE, "chunk must be an integer in [1, 1048576]"),
    (["sweep", "--episodes", "1000000000"], USAGE, "episodes must be an integer in [1, 4096]"),
    (["sweep", "--duration", "inf"], USAGE, "duration must be a number in [0, 14400]"),
    (["sweep", "--out", "@file"], USAGE, "--out: "),
    (["sweep", "--tunnel", "@clutter.json"], USAGE, "clutter must be in [0, 200]"),
    (["tune", "--population", "4096", "--episodes", "4096"], USAGE, "episodes per generation"),
    (["tune", "--horizon", "0"], USAGE, "horizon must be a number in (0, 14400]"),
    (["tune", "--learning-rate", "nan"], USAGE, "learning_rate must be a number"),
    (["tune", "--seed", "-5"], USAGE, "--seed: must be an integer in [0, "),
    (["tune", "--out", "@file/report"], USAGE, "is a file, so"),
    (["tune", "--method", "cnn", "--weights", "@corrupt.npz"], DATA, "cannot read CNN weights"),
    (["sweep", "--method", "cnn"], USAGE, "method cnn needs --weights"),
    (["tune", "--config", "@config_list.json"], USAGE, "expected a JSON object of settings"),
    (["tune", "--config", "@missing.json"], USAGE, "cannot read it as JSON"),
    (["tune", "--config", "@config_deep.json"], USAGE, "nested more than 32 deep"),
    (["tune", "--config", "@config_seed.json"], USAGE, "seed must be an integer in [0, "),
    (["tune", "--config", "@config_episodes.json"], USAGE, "episodes must be an integer"),
    (["tune", "--config", "@config_estimator.json"], USAGE, "estimator must be an object"),
    (["tune", "--config", "@config_tunnel.json"], USAGE, "tunnels must be a string"),
    (["tune", "--config", "@config_method.json"], USAGE, "method must be a string"),
    (["tune", "--config", "@config_duration.json"], USAGE, "duration must be a number"),
    (["tune", "--config", "@config_out.json"], USAGE, "out must be a string"),
    # train-cnn
    (["train-cnn", "--render", "10x10"], USAGE, "--render: frames must be 16 to 1280 px"),
    (["train-cnn", "--render", "100000x100000"], USAGE, "--render: frames must be 16 to 1280"),
    (["train-cnn", "--widths", "0,abc"], USAGE, "--widths: expected filters per block"),
    (["train-cnn", "--widths", "0"], USAGE, "widths[0] is an integer in [1, 1024]"),
    (["train-cnn", "--dense", "1000000"], USAGE, "dense is an integer in [1, 8192]"),
    (["train-cnn", "--batch", "100000"], USAGE, "--batch: must be an integer in [1, 1024]"),
    (["train-cnn", "--decay", "nan"], USAGE, "decay one >= 0"),
    (["train-cnn", "--out", "@file"], USAGE, "--out: "),
    (["train-cnn", "--family", "nope"], USAGE, "bad tunnel family 'nope'"),
    (["train-cnn", "--label", "centroid"], USAGE, "--label: invalid choice"),
    (["train-cnn", "--minutes", "0"], USAGE, "--minutes: "),
    (["train-cnn", "--gpu", "--paper"], USAGE, "not allowed with argument"),
    (["train-cnn", "--out", "@run_list"], USAGE, "settings.json: expected a JSON object"),
    # evaluate: a bundle's provenance is data, and checked before anything is built
    (["evaluate", "@bundle_tunnels_list", "--no-paper"], DATA,
     "provenance: tunnels must be a tunnel or family name, got ['mixed']"),
    (["evaluate", "@bundle_seed_huge", "--no-paper"], DATA,
     "provenance: seed must be an integer in [0, 2147483646]"),
    (["evaluate", "@bundle_seed_negative", "--no-paper"], DATA,
     "provenance: seed must be an integer in [0, 2147483646], got -7"),
    # replay: the bag is data
    (["replay", "@random.bag", "--bundle", "@lidar_bundle", "--out", "@new"], DATA,
     "random.bag: not a readable ROS1 .bag or ROS2 bag"),
    (["replay", "@empty", "--bundle", "@lidar_bundle", "--out", "@new"], DATA,
     "a folder without metadata.yaml is no ROS2 bag"),
    (["replay", "@random.bag", "--bundle", "@empty", "--out", "@new"], DATA,
     "no manifest.json"),
    (["replay", "@random.bag", "--bundle", "@lidar_bundle", "--out", "@file"], USAGE, "--out: "),
    # demo and the top level
    (["demo", "--out", "@file"], USAGE, "--out: "),
    (["demo", "--yaw", "nan"], USAGE, "--yaw: must be within +-89 deg"),
    (["demo", "--offset", "5"], USAGE, "--offset: must be within +-1.4 m"),
    (["fly-faster"], USAGE, "command: invalid choice"),
    # a family with fewer seeds than asked for, before anything runs
    (["tune", "--tunnels", "random:0-3", "--budget", "4", "--population", "4", "--episodes",
      "1", "--eval-episodes", "1", "--duration", "1", "--out", "@new"], USAGE,
     "tune: train_tunnels 32: tunnel family 'random:0-3': train seeds [0, 4) hold 4"),
    (["tune", "--tunnels", "random:0-3", "--train-tunnels", "4", "--out", "@new"], USAGE,
     "eval_tunnels 16: tunnel family 'random:0-3': heldout seeds [4, 8) hold 4"),
    (["sweep", "--tunnels", "random:0-3", "--episodes", "5", "--out", "@new"], USAGE,
     "episodes 5: tunnel family 'random:0-3': train seeds [0, 4) hold 4"),
    # the third round of probes: each was a traceback, a silent choice or a valid answer
    (["estimate", "lidar", "@big_field.csv"], DATA, "field larger than field limit"),
    (["estimate", "lidar", "@text_angles.json"], DATA, "angles holds the text"),
    (["estimate", "lidar", "@both_angles.json"], DATA,
     "scan holds both 'angles' and LaserScan fields"),
    (["estimate", "lidar", "@underscore.csv"], DATA, "not a number: '1_0'"),
    (["estimate", "contour", "@random.bag", "--beta", "1_0"], USAGE, "beta"),
    (["estimate", "contour", "@random.bag", "--beta", "\uff12.\uff15"], USAGE, "beta"),
    (["demo", "--yaw", "1_0"], USAGE, "not a number: '1_0'"),
    (["paper", "--methods", "d", "--out", "@dangling"], USAGE, "nowhere, which does not exist"),
    (["evaluate", "@lidar_bundle", "--out", "@lidar_bundle"], USAGE, "is a bundle; give another"),
    (["tunnel", "random:\u0663"], USAGE, "bad tunnel 'random:\u0663'"),
    (["tune", "--tunnels", "random:\u0663-\u0665", "--out", "@new"], USAGE, "bad tunnel"),
    (["estimate", "cnn", "@random.bag", "--weights", "@arch_deep"], DATA,
     "arch.json: not an architecture (nested more than 32"),
    (["estimate", "cnn", "@random.bag", "--weights", "@arch_twice"], DATA,
     "arch.json: not an architecture (duplicate key"),
    (["estimate", "cnn", "@random.bag", "--weights", "@arch_fraction"], DATA,
     "arch.json: not an architecture"),
    (["estimate", "lidar", "@corrupt.npz", "--range-min", "20", "--range-max", "5"], USAGE,
     "range_min 20.0 must be below"),
    (["export", "--method", "contour", "--beta", "2", "--set", "beta=3", "--out", "@new"],
     USAGE, "--beta 2.0 and --set beta=3 disagree"),
    (["export", "--method", "lidar", "--set", "theta_geom=1", "--set", "theta_geom=2", "--out",
      "@new"], USAGE, "--set theta_geom=1 and --set theta_geom=2 disagree"),
    (["paper", "--methods", "d", "--out", "@file"], USAGE, "--out: "),
    (["paper", "--methods", "d", "--duration", "1e9", "--out", "@new"], USAGE,
     "--duration: must be at most"),
    (["paper", "--methods", "d", "--seed", "-1", "--out", "@new"], USAGE, "--seed: must be"),
    (["fly", "--tunnel", "straight", "--video", "@new.txt"], USAGE,
     "--video: must be a .mp4 file name"),
    (["demo", "--out", ""], USAGE, "--out: an empty path"),
    (["train-cnn", "--data", "@missing", "--out", "@new"], USAGE,
     "missing: no such folder (of shard_*.npz files)"),
    (["train-cnn", "--real", "@empty", "--out", "@new"], USAGE, "empty: no PNG or JPEG images"),
    (["sweep", "--config", "@config_null.json", "--out", "@new"], USAGE,
     "seed is null; give a value"),  # a null default-less key was dropped; weights may be
]

# --out folders another command's run or a wrong kind of entry blocks: name -> (files, folders)
BLOCKED = {"sweep_report": ({"config.json": '{"command": "sweep"}', "sweep.json": "{}"}, ()),
           "tune_report": ({"config.json": '{"command": "tune"}'}, ("bundle",)),
           "cnn_run": ({"settings.json": "{}"}, ("checkpoints",)),
           "eval_report": ({"evaluation.json": "{}"}, ()),
           "chunks_file": ({"chunks": ""}, ()), "sweep_json_folder": ({}, ("sweep.json",)),
           "checkpoints_file": ({"checkpoints": ""}, ()),
           "eval_json_folder": ({}, ("evaluation.json",)),
           "paper_report": ({"paper.json": "{}"}, ()),
           "bundle_foreign": ({"bundle/notes.txt": "mine"}, ("bundle",))}
_SWEEP = ["sweep", "--tunnels", "straight", "--cells", "1x1", "--episodes", "1", "--duration",
          "1", "--out"]
_TUNE = ["tune", "--tunnels", "straight", "--budget", "4", "--population", "4", "--episodes",
         "1", "--eval-episodes", "1", "--duration", "1", "--out"]
OUT_CASES = [
    (_TUNE, "sweep_report", "holds sweep's report"),
    (_SWEEP, "tune_report", "holds tune's report"),
    (_SWEEP, "cnn_run", "holds train-cnn's report"),
    (_SWEEP, "eval_report", "holds evaluate's report"),
    (["train-cnn", "--out"], "sweep_report", "holds sweep's report"),
    (["train-cnn", "--out"], "eval_report", "holds evaluate's report"),
    (["evaluate", "@lidar_bundle", "--out"], "tune_report", "holds tune's report"),
    (["evaluate", "@lidar_bundle", "--out"], "cnn_run", "holds train-cnn's report"),
    (_SWEEP, "chunks_file", "chunks is a file where sweep writes a folder"),
    (_SWEEP, "sweep_json_folder", "sweep.json is a folder where sweep writes a file"),
    (["train-cnn", "--out"], "checkpoints_file", "checkpoints is a file where train-cnn"),
    (["evaluate", "@lidar_bundle", "--out"], "eval_json_folder",
     "evaluation.json is a folder where evaluate writes a file"),
    (["paper", "--methods", "d", "--duration", "0.1", "--out"], "tune_report",
     "holds tune's report"),
    (_SWEEP, "paper_report", "holds paper's report"),
    # a bundle/ that is not a bundle: write_bundle would refuse it only after the work
    (_SWEEP, "bundle_foreign", "exists and is not a bundle"),
    (_TUNE, "bundle_foreign", "exists and is not a bundle"),
    (["train-cnn", "--out"], "bundle_foreign", "exists and is not a bundle"),
]


@pytest.mark.parametrize("argv, folder, message", OUT_CASES,
                         ids=[f"{a[0]} into {f}" for a, f, _ in OUT_CASES])
def test_an_out_holding_another_run_is_refused_before_any_work(argv, folder, message, d,
                                                               tmp_path, capsys):
    out = tmp_path / folder
    files, folders = BLOCKED[folder]
    out.mkdir()
    for name in folders:
        (out / name).mkdir()
    for name, text in files.items():
        (out / name).write_text(text)
    before = sorted((p.relative_to(out), p.is_dir() or p.read_bytes()) for p in out.rglob("*"))
    try:
        rc = cli.main(_expand(argv, d) + [str(out)])
    except SystemExit as exit_:  # argparse's usage errors exit from parse_args
        rc = exit_.code
    err = capsys.readouterr().err
    assert rc == USAGE, err
    assert err.startswith("jaxheading: --out: ") and err.count("\n") == 1, err
    assert message in err, err
    assert sorted((p.relative_to(out), p.is_dir() or p.read_bytes())
                  for p in out.rglob("*")) == before  # nothing written, nothing replaced


@pytest.mark.parametrize("argv, code, message", CASES,
                         ids=[" ".join(a).replace("@", "") for a, _, _ in CASES])
def test_hostile_input_fails_in_one_line(argv, code, message, d, capsys):
    try:
        rc = cli.main(_expand(argv, d))
    except SystemExit as exit_:  # argparse's usage errors exit from parse_args
        rc = exit_.code
    err = capsys.readouterr().err
    assert rc == code, err
    assert err.startswith("jaxheading: ") and err.count("\n") == 1, err
    assert "Traceback" not in err and message in err, err
    assert not (d / "new").exists()  # nothing written on the way out


@pytest.mark.skipif(os.geteuid() == 0, reason="root reads and writes anything")
def test_unreadable_input_and_unwritable_out(d, tmp_path, capsys):
    locked = tmp_path / "locked"
    locked.mkdir()
    scan = tmp_path / "scan.npz"
    np.savez(scan, ranges=np.ones(8), angles=np.arange(8.0))
    scan.chmod(0)
    locked.chmod(0o500)
    assert cli.main(["estimate", "lidar", str(scan)]) == DATA
    assert "permission denied" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        cli.main(["demo", "--out", str(locked / "demo")])
    assert "is not writable" in capsys.readouterr().err


def test_estimate_batch_keeps_going_past_bad_inputs(d, tmp_path, capsys):
    """Corrupt, empty and missing scans among good ones: the good ones are all estimated,
    each bad one is one line, the exit code is 1; same-named inputs get their own overlay."""
    ranges, angles = tunnel_scan(yaw=0.25)
    for sub in ("a", "b"):
        (tmp_path / sub).mkdir()
        np.savez(tmp_path / sub / "scan.npz", ranges=ranges, angles=angles)
    inputs = [tmp_path / "a" / "scan.npz", d / "corrupt.npz", d / "header.csv",
              tmp_path / "b" / "scan.npz", d / "missing.npz"]
    out = tmp_path / "overlays"
    rc = cli.main(["estimate", "lidar", *map(str, inputs), "--json", "--overlay", str(out)])
    captured = capsys.readouterr()
    assert rc == DATA
    records = [json.loads(line) for line in captured.out.splitlines()]
    assert [r["file"] for r in records] == [str(inputs[0]), str(inputs[3])]
    assert records[0]["yaw_rate"] == records[1]["yaw_rate"] < 0
    errors = captured.err.splitlines()
    assert len(errors) == 3 and all(e.startswith("jaxheading: ") for e in errors)
    assert ["corrupt.npz" in errors[0], "header.csv" in errors[1],
            "missing.npz" in errors[2]] == [True] * 3
    assert sorted(p.name for p in out.iterdir()) == ["a_scan_lidar.png", "b_scan_lidar.png"]
    assert {r["overlay"] for r in records} == {str(p) for p in out.iterdir()}


def test_overlay_names_are_unique():
    from pathlib import Path

    paths = [Path(p) for p in ("a/x.png", "b/x.png", "x.jpg", "c/y.png", "a/x.png")]
    names = _overlay_names(paths, "depth")
    assert len(set(names)) == len(names)
    assert names[:2] == ["a_x_depth.png", "b_x_depth.png"] and names[3] == "y_depth.png"


def test_an_overlay_never_overwrites_an_input(tmp_path):
    """Before: x.png's overlay was written over the input x_contour.png, which was then
    estimated (a valid record of the overlay)."""
    frame = tunnel_frame(64, 48, yaw=0.2)
    import imageio.v3 as iio

    for name in ("x.png", "x_contour.png"):
        iio.imwrite(tmp_path / name, frame)
    before = (tmp_path / "x_contour.png").read_bytes()
    paths = [tmp_path / "x.png", tmp_path / "x_contour.png"]
    names = _overlay_names(paths, "contour", tmp_path)
    assert "x_contour.png" not in names and len(set(names)) == 2
    assert cli.main(["estimate", "contour", *map(str, paths), "--json", "--overlay",
                     str(tmp_path)]) == 0
    assert (tmp_path / "x_contour.png").read_bytes() == before


def test_images_load_as_a_viewer_shows_them(tmp_path):
    """A CMYK JPEG was read from its C, M, Y planes (an inverted frame: a valid turn the
    wrong way), the EXIF orientation was ignored, and grey + alpha was refused."""
    from PIL import Image

    from jaxheading.io import load_image

    frame = tunnel_frame(64, 48, yaw=0.3)
    rgb = Image.fromarray(frame)
    rgb.save(tmp_path / "rgb.png")
    rgb.convert("CMYK").save(tmp_path / "cmyk.jpg", quality=100)
    exif = Image.Exif()
    exif[0x0112] = 3  # rotated 180 degrees
    rgb.save(tmp_path / "turned.jpg", exif=exif, quality=100)
    rgb.save(tmp_path / "plain.jpg", quality=100)
    rgb.convert("LA").save(tmp_path / "grey_alpha.png")
    assert np.abs(load_image(tmp_path / "cmyk.jpg").astype(int) - frame).mean() < 3
    np.testing.assert_array_equal(load_image(tmp_path / "turned.jpg"),
                                  load_image(tmp_path / "plain.jpg")[::-1, ::-1])
    grey = np.asarray(rgb.convert("L"))
    np.testing.assert_array_equal(load_image(tmp_path / "grey_alpha.png"),
                                  np.repeat(grey[..., None], 3, -1))


def test_real_images_method_a_finds_nothing_in_are_left_out_and_bad_ones_named(tmp_path):
    """Before: a constant frame (method a: valid=False) was labelled 0.5 and trained on."""
    import imageio.v3 as iio

    from jaxheading.train.cnn_data import label_folder

    iio.imwrite(tmp_path / "a_frame.png", tunnel_frame(64, 48, yaw=0.2))
    iio.imwrite(tmp_path / "b_flat.png", np.full((48, 64, 3), 90, np.uint8))
    said = []
    real = label_folder(tmp_path, 64, log=said.append)
    assert len(real["label"]) == 1 and "b_flat.png" in said[0]
    (tmp_path / "c_broken.png").write_bytes(b"\x89PNG junk")
    with pytest.raises(ValueError, match="c_broken.png"):
        label_folder(tmp_path, 64, log=said.append)


@pytest.mark.slow  # renders the held-out frames first: minutes on the 2-core CPU
def test_an_unreadable_real_image_is_a_data_error_naming_it(tmp_path, capsys):
    real = tmp_path / "real"
    real.mkdir()
    (real / "broken.png").write_bytes(b"\x89PNG junk")
    rc = cli.main(["train-cnn", "--real", str(real), "--label", "paper", "--epochs", "1",
                   "--steps", "1", "--batch", "2", "--eval-images", "2", "--tunnels", "1",
                   "--test-tunnels", "1", "--render", "32x32", "--widths", "4", "--dense", "8",
                   "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err
    assert rc == 1 and "broken.png" in err and err.count("\n") == 1, err


def test_a_train_cnn_run_is_its_frames_too(tmp_path):
    """Before: a resume with other --data trained its next epochs on them, as one run."""
    from jaxheading.train.cnn_train import _source_content

    for name, seed in (("d1", 1), ("d2", 2)):
        (tmp_path / name).mkdir()
        np.savez(tmp_path / name / "shard_00000.npz", x=np.random.default_rng(seed).random(4))
    one, two = (_source_content(tmp_path / n, None) for n in ("d1", "d2"))
    assert one != two and one == _source_content(tmp_path / "d1", None)
    assert _source_content(None, None) == {}


def test_memory_check_refuses_what_cannot_fit(monkeypatch):
    import jax
    import jax.numpy as jnp

    batch = jax.ShapeDtypeStruct((64, 1000), jnp.float32)
    exe = jax.jit(jax.vmap(lambda x: jnp.sort(jnp.outer(x, x).ravel())[:4])).lower(
        batch).compile()
    need = memory.needed_bytes(exe)
    assert need >= 64 * 1000 * 1000 * 4  # the (1000, 1000) outer product of each row
    monkeypatch.setattr(memory, "_host_free", lambda: need // 4)
    with pytest.raises(memory.MemoryLimitError, match=r"64 drones need .* at most about 1[56] "
                       r"fit") as info:
        memory.check_fits(exe, 64, "drones", devices=jax.devices("cpu")[:1])
    assert info.value.largest in (15, 16)
    monkeypatch.setattr(memory, "_host_free", lambda: 2 * need)
    memory.check_fits(exe, 64, "drones", devices=jax.devices("cpu")[:1])  # fits: no error
    monkeypatch.setattr(memory, "_host_free", lambda: None)  # unknown: the run goes ahead
    memory.check_fits(exe, 64, "drones", devices=jax.devices("cpu")[:1])


@pytest.mark.slow
def test_fly_too_big_for_memory_says_what_fits(d, monkeypatch, capsys):
    """Compiles one short flight (a minute on a laptop CPU), refused before it allocates."""
    monkeypatch.setattr(memory, "_host_free", lambda: 10_000_000)
    tiny = d / "tiny.json"
    tiny.write_text(json.dumps({"length": 6.0, "s_amplitude": 0.3, "s_wavelength": 12.0}))
    assert cli.main(["fly", "--tunnel", str(tiny), "--drones", "512", "--duration", "1"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("jaxheading: fly: 512 drones need ") and err.count("\n") == 1, err
    assert "at most about" in err and "ask for fewer" in err


def test_frames_fixture_is_a_real_jpeg_with_a_png_name(tmp_path):
    """A JPEG named .png is decoded by its content (Pillow reads the header), not refused."""
    import imageio.v3 as iio

    from jaxheading import io

    frame = tunnel_frame(64, 48)
    path = tmp_path / "photo.png"
    path.write_bytes(iio.imwrite("<bytes>", frame, extension=".jpg"))
    assert io.load_image(path).shape == (48, 64, 3)


def _fake_evaluation(monkeypatch, banks: list):
    """cmd_evaluate with the flights faked (nothing compiles): `banks` collects the family
    each bank is made of; every flight reports an open upper curvature bin (inf)."""
    from types import SimpleNamespace

    from jaxheading.sim import bank as bank_module
    from jaxheading.train import evaluation

    def make_bank(family, seeds):
        banks.append(family)
        return SimpleNamespace(duration=2.0, size=len(seeds), world=None, tunnels=None)

    row = {"cost": 1.0, "success_rate": 1.0}
    monkeypatch.setattr(bank_module, "make_bank", make_bank)
    monkeypatch.setattr(evaluation, "runner_for", lambda *a: None)
    monkeypatch.setattr(evaluation, "plot_robustness", lambda *a, **k: None)
    monkeypatch.setattr(evaluation, "evaluate_bank", lambda *a, **k: evaluation.Evaluation(
        overall=row, bins=[dict(curvature_min=0.2, curvature_max=float("inf"), **row)],
        tunnels=[dict(seed=1_000_000, **row)]))


def test_evaluate_flies_the_family_the_bundle_recorded_not_the_file_now(
        tmp_path, monkeypatch, capsys):
    """Before: `evaluate BUNDLE` re-read the family file named in the provenance, so an
    edit (curvature 0 -> 0.3) changed the tunnels, and from another folder the relative
    path was not found; and its --json record and evaluation.json held `Infinity`."""
    from jaxheading.runtime import jsonio
    from jaxheading.sim.families import family_to_dict, load_family

    family_file = tmp_path / "f2.json"
    ranges = {"length": 6.0, "width": 2.0, "s_wavelength": 12.0, "curvature": 0.0}
    family_file.write_text(json.dumps({"ranges": ranges}))
    monkeypatch.chdir(tmp_path)
    recorded = load_family("f2.json")
    bundle = write_bundle(tmp_path / "bundle", "lidar", default_estimator("lidar"),
                          provenance={"tunnels": "f2.json", "seed": 4,
                                      "family": family_to_dict(recorded)})
    family_file.write_text(json.dumps({"ranges": {**ranges, "curvature": 0.3}}))  # edited
    banks = []
    _fake_evaluation(monkeypatch, banks)
    argv = ["evaluate", str(bundle), "--episodes", "1", "--eval-tunnels", "1", "--no-paper",
            "--json"]
    assert cli.main(argv + ["--out", str(tmp_path / "ev")]) == 0
    record = jsonio.loads(capsys.readouterr().out)  # strict JSON: no Infinity
    assert record["bundle"]["bins"][0]["curvature_max"] is None  # the open upper edge
    assert record["seed"] == 5 and record["tunnels"] == "f2.json"
    assert jsonio.loads((tmp_path / "ev" / "evaluation.json").read_text()) == record
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)  # the relative path no longer names the file
    assert cli.main(argv) == 0, capsys.readouterr().err
    assert banks == [recorded, recorded] and recorded.ranges["curvature"] == (0.0, 0.0)
    capsys.readouterr()
    assert cli.main(argv + ["--tunnels", str(family_file)]) == 0  # --tunnels: the file now
    assert banks[-1].ranges["curvature"] == (0.3, 0.3)


def test_evaluate_refuses_a_recorded_family_that_is_no_family(tmp_path, monkeypatch, capsys):
    bundle = write_bundle(tmp_path / "bundle", "lidar", default_estimator("lidar"),
                          provenance={"tunnels": "f2.json", "family": {"rangez": {}}})
    _fake_evaluation(monkeypatch, [])
    assert cli.main(["evaluate", str(bundle), "--episodes", "1", "--no-paper"]) == DATA
    err = capsys.readouterr().err
    assert err.startswith(f"jaxheading: {bundle}: provenance: family: unknown keys") and \
        err.count("\n") == 1, err


def test_fly_reports_the_duration_it_flew(d, monkeypatch, capsys):
    """Before: `fly --duration 0.001 --json` said 0.001 s but flew one 0.1 s lidar tick."""
    import dataclasses

    from jaxheading.sim import rollout

    def fake_fly(world, config, params, keys, **kwargs):
        n = keys.shape[0]
        fields = {f.name: np.zeros(n, np.float32) for f in dataclasses.fields(rollout.Metrics)}
        return rollout.Metrics(**fields), None

    monkeypatch.setattr(rollout, "fly_chunked", fake_fly)
    tiny = d / "tiny_duration.json"
    tiny.write_text(json.dumps({"length": 6.0}))
    for asked, flown in (("0.001", 0.1), ("0.15", 0.2), ("2", 2.0)):
        assert cli.main(["fly", "--tunnel", str(tiny), "--drones", "1", "--duration", asked,
                         "--json"]) == 0
        assert json.loads(capsys.readouterr().out)["duration"] == flown


def test_a_familys_member_is_named_as_fly_takes_it(tmp_path, capsys):
    from jaxheading.sim.families import FAMILIES, draw, family_to_dict, member_name

    assert member_name("random:0-3", 4) == "random:4"  # was random:0-3:4, which fly refuses
    assert member_name("mixed", 7) == "mixed:7"
    from jaxheading.sim.families import parse_member
    from jaxheading.sim.tunnel import parse_tunnel

    parse_tunnel("random:4")  # what fly --tunnel reads: both
    assert parse_member("mixed:7") is not None
    # a family file's member was "seed 2 of f.json", which fly refused
    path = tmp_path / "my family.json"
    path.write_text(json.dumps(family_to_dict(FAMILIES["mixed"])))
    name = member_name(str(path), 2)
    assert parse_member(name) == draw(FAMILIES["mixed"], 2)
    assert cli.main(["fly", "--tunnel", name, "--drones", "1", "--duration", "0.2",
                     "--json"]) == 0
    capsys.readouterr()
    for bad in (f"{path}:x", f"{tmp_path / 'none.json'}:2"):
        assert cli.main(["fly", "--tunnel", bad, "--drones", "1", "--duration", "0.2"]) == 2
        assert "--tunnel" in capsys.readouterr().err


def test_a_random_family_with_ranges_is_refused(tmp_path):
    """Before: generator "random" took ranges and dropped them, unread."""
    from jaxheading.sim.families import load_family

    path = tmp_path / "f.json"
    path.write_text(json.dumps({"generator": "random", "ranges": {"width": [2.0, 2.0]},
                                "train_seeds": [0, 10], "heldout_seeds": [10, 20]}))
    with pytest.raises(ValueError, match="takes no ranges"):
        load_family(str(path))
