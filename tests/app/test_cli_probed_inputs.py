"""Inputs an adversarial review of the CLI probed (T05, T06, U01, U02, S04, E10): an output
that is one of the command's own inputs, a full disk, a tune seed its bundle's evaluate
refused, a chunk folder in a sweep resume, a named pipe as an image. Each is refused in one
line, before any work, and leaves the inputs as they were."""

import json
import os
import threading

import pytest

from jaxheading import io
from jaxheading.app import cli, common
from jaxheading.app.common import DATA, USAGE

TINY = '{"length": 6.0}'
_SWEEP = ["sweep", "--cells", "1x1", "--episodes", "1", "--duration", "1", "--chunk", "1"]
_TUNE = ["tune", "--budget", "4", "--population", "4", "--episodes", "1", "--eval-episodes",
         "1", "--duration", "1"]


def _one_line(capsys, code, rc, *parts):
    err = capsys.readouterr().err
    assert rc == code, err
    assert err.startswith("jaxheading: ") and err.count("\n") == 1, err
    for part in parts:
        assert part in err, err
    return err


def _files(folder):
    return sorted((p.relative_to(folder), p.is_dir() or p.read_bytes())
                  for p in folder.rglob("*"))


# ------------------------------------------------------------------ T05: --xml over the input

@pytest.mark.parametrize("spelling", ["same", "dotdot", "symlink"])
def test_tunnel_xml_naming_the_tunnel_file_read_is_refused(spelling, tmp_path, capsys):
    tunnel = tmp_path / "t_in.json"
    tunnel.write_text(TINY)
    (tmp_path / "sub").mkdir()
    xml = {"same": tunnel, "dotdot": tmp_path / "sub" / ".." / "t_in.json",
           "symlink": tmp_path / "link.xml"}[spelling]
    if spelling == "symlink":
        xml.symlink_to(tunnel)
    rc = cli.main(["tunnel", str(tunnel), "--xml", str(xml)])
    _one_line(capsys, USAGE, rc, "--xml: ", "would overwrite the tunnel file")
    assert tunnel.read_text() == TINY  # was replaced with MJCF


def test_tunnel_xml_beside_its_input_is_still_written(tmp_path, capsys):
    tunnel = tmp_path / "t.json"
    tunnel.write_text(TINY)
    assert cli.main(["tunnel", str(tunnel), "--xml", str(tmp_path / "t.xml")]) == 0
    assert (tmp_path / "t.xml").read_text().startswith("<mujoco")
    assert tunnel.read_text() == TINY


# ------------------------------------------------------------------ T06: a full disk

@pytest.mark.skipif(not os.path.exists("/dev/full"), reason="no /dev/full on this system")
def test_tunnel_xml_on_a_full_disk_is_one_line(capsys):
    rc = cli.main(["tunnel", "straight", "--xml", "/dev/full"])  # was OSError: Errno 28
    _one_line(capsys, USAGE, rc, "--xml: cannot write /dev/full: No space left on device")


# ------------------------------------------------------------------ U02: tune's out holds input

@pytest.mark.parametrize("command, name", [("tune", "config.json"), ("sweep", "summary.json")])
def test_an_out_holding_its_tunnel_file_is_refused(command, name, tmp_path, capsys):
    """The tunnel file is named like a report file inside --out: the tune replaced it with
    its config.json, exit 0."""
    out = tmp_path / "in"
    out.mkdir()
    (out / name).write_text(TINY)
    before = _files(out)
    argv = _TUNE if command == "tune" else _SWEEP
    rc = cli.main([*argv, "--tunnels", str(out / name), "--out", str(out)])
    _one_line(capsys, USAGE, rc, f"{command}: ", f"{name} would overwrite --tunnels",
              "give another --out")
    assert _files(out) == before


def test_tune_weights_inside_the_bundle_it_writes_are_refused(tmp_path, capsys):
    out = tmp_path / "tu_w"
    (out / "bundle").mkdir(parents=True)
    (out / "bundle" / "w.npz").write_bytes(b"not read: refused before it is loaded")
    rc = cli.main([*_TUNE, "--tunnels", "straight", "--method", "cnn", "--weights",
                   str(out / "bundle" / "w.npz"), "--out", str(out)])
    _one_line(capsys, USAGE, rc, "bundle would overwrite --weights", "inside it")


def test_a_family_member_file_is_an_input_too(tmp_path):
    family = tmp_path / "config.json"
    family.write_text("{}")
    assert "would overwrite --tunnels" in io.overwritten_input(
        [family], {"--tunnels": f"{family}:1000003"})
    assert io.overwritten_input([tmp_path / "new.json"], {"--tunnels": str(family)}) is None
    assert io.overwritten_input([family], {"--tunnels": "mixed:3", "--weights": None}) is None


def test_fly_video_linked_to_the_tunnel_file_is_refused(tmp_path, capsys):
    tunnel = tmp_path / "t.json"
    tunnel.write_text(TINY)
    (tmp_path / "v.mp4").symlink_to(tunnel)
    rc = cli.main(["fly", "--tunnel", str(tunnel), "--drones", "1", "--duration", "0.1",
                   "--video", str(tmp_path / "v.mp4")])
    _one_line(capsys, USAGE, rc, "--video: ", "would overwrite --tunnel")
    assert tunnel.read_text() == TINY


def test_evaluate_out_holding_its_tunnels_file_is_refused(tmp_path, capsys):
    from jaxheading.runtime.bundle import default_estimator, write_bundle

    bundle = write_bundle(tmp_path / "b", "lidar", default_estimator("lidar"), None,
                          {"tunnels": "straight", "seed": 0})
    out = tmp_path / "ev"
    out.mkdir()
    (out / "evaluation.json").write_text(TINY)  # a tunnel file by that name
    rc = cli.main(["evaluate", str(bundle), "--tunnels", str(out / "evaluation.json"),
                   "--episodes", "1", "--duration", "0.1", "--no-paper", "--out", str(out)])
    _one_line(capsys, USAGE, rc, "--out: ", "evaluation.json would overwrite --tunnels")
    assert (out / "evaluation.json").read_text() == TINY


# ------------------------------------------------------------------ S04: a chunk folder

def test_sweep_resume_with_a_chunk_that_is_a_folder_is_refused_before_flying(tmp_path,
                                                                             capsys):
    out = tmp_path / "sw_dir"
    (out / "chunks" / "chunk_00000.csv").mkdir(parents=True)
    # the check the CLI makes up front (it flew the chunk, then IsADirectoryError)
    assert "chunk_00000.csv is a folder where sweep writes a file" in \
        common.check_report_out(out, "sweep")
    before = _files(out)
    rc = cli.main([*_SWEEP, "--tunnels", "straight", "--out", str(out)])
    _one_line(capsys, USAGE, rc, "--out: ", "chunk_00000.csv is a folder where sweep writes")
    assert _files(out) == before  # no sweep.json, config.json or chunk written


def test_run_sweep_refuses_a_chunk_folder_before_flying(tmp_path):
    from jaxheading.train.sweep import SweepSettings, run_sweep

    out = tmp_path / "api"
    (out / "chunks" / "chunk_00000.csv").mkdir(parents=True)
    settings = SweepSettings(method="lidar", tunnel="straight", cells=(1, 1), episodes=1,
                             chunk=1)
    # no world, no config: refused before either is used
    with pytest.raises(ValueError, match="chunk_00000.csv is a folder where the sweep"):
        run_sweep(None, None, settings, out)


# ------------------------------------------------------------------ U01: the tune seed's limit

def test_tune_stops_at_the_seed_whose_bundle_evaluate_accepts(tmp_path, capsys):
    from types import SimpleNamespace

    from jaxheading.app.flight import _evaluation_plan
    from jaxheading.runtime import schema
    from jaxheading.train.limits import NUMBERS
    from jaxheading.train.tune import SWEEP_DEFAULTS, TUNE_DEFAULTS, TUNE_SEED_MAX, check_settings

    # one limit: evaluate flies seed + 1, which must itself be a --seed
    assert TUNE_SEED_MAX + 1 == NUMBERS["seed"][2] == schema.RUN_LIMITS["seed"]
    assert common.seed(str(TUNE_SEED_MAX + 1)) == TUNE_SEED_MAX + 1
    assert check_settings({"seed": TUNE_SEED_MAX, "tunnels": "straight"},
                          TUNE_DEFAULTS)["seed"] == TUNE_SEED_MAX
    with pytest.raises(ValueError, match=r"seed must be an integer in \[0, 2147483646\] for "
                                         r"a tune: it judges on seed \+ 1"):
        check_settings({"seed": TUNE_SEED_MAX + 1, "tunnels": "straight"}, TUNE_DEFAULTS)
    check_settings({"seed": TUNE_SEED_MAX + 1, "tunnels": "straight"}, SWEEP_DEFAULTS)
    # evaluate takes every seed tune accepts, and judges on the seed tune judged on
    args = SimpleNamespace(tunnels="straight", seed=None, bundle="b")
    bundle = SimpleNamespace(provenance={"tunnels": "straight", "seed": TUNE_SEED_MAX})
    assert _evaluation_plan(args, bundle)[1] == TUNE_SEED_MAX + 1
    bundle.provenance["seed"] = TUNE_SEED_MAX + 1
    with pytest.raises(common.CliError, match=r"\[0, 2147483646\], got 2147483647 \(evaluate "
                                                 r"flies seed \+ 1\)"):
        _evaluation_plan(args, bundle)
    # the CLI: refused in one line before anything is written
    out = tmp_path / "tu_max"
    rc = cli.main([*_TUNE, "--tunnels", "straight", "--seed", str(TUNE_SEED_MAX + 1),
                   "--out", str(out)])
    _one_line(capsys, USAGE, rc, "tune: seed must be an integer in [0, 2147483646]")
    assert not out.exists()


# ------------------------------------------------------------------ E10: a named pipe

def _refused_without_blocking(read, path):
    """read(path)'s exception; fails (releasing the reader) if it blocks opening `path`."""
    caught = {}

    def run():
        try:
            read(path)
        except Exception as err:  # noqa: BLE001
            caught["err"] = err

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    thread.join(10)
    blocked = thread.is_alive()
    for _ in range(100):  # open our end and close it: each open of the reader sees EOF
        if not thread.is_alive():
            break
        try:
            os.close(os.open(path, os.O_WRONLY | os.O_NONBLOCK))
        except OSError:  # no reader has it open at this instant
            pass
        thread.join(0.1)
    assert not blocked, f"reading the named pipe {path} blocked"
    return caught.get("err")


@pytest.mark.skipif(not hasattr(os, "mkfifo"), reason="no named pipes on this system")
@pytest.mark.parametrize("name, read", [("fifo.png", io.load_image), ("fifo.json", io.load_scan)])
def test_a_named_pipe_is_refused_not_opened(name, read, tmp_path, capsys):
    fifo = tmp_path / name
    os.mkfifo(fifo)
    err = _refused_without_blocking(read, fifo)
    assert isinstance(err, io.InputError) and "not a regular file" in str(err), err
    method = "contour" if name.endswith(".png") else "lidar"
    rc = cli.main(["estimate", method, str(fifo)])
    _one_line(capsys, DATA, rc, f"{name}: not a regular file")


def test_a_device_is_refused_not_read(tmp_path, capsys):
    (tmp_path / "zero.png").symlink_to("/dev/zero")
    rc = cli.main(["estimate", "contour", str(tmp_path / "zero.png")])
    _one_line(capsys, DATA, rc, "zero.png: not a regular file")


def test_estimate_still_reads_a_symlinked_image(tmp_path, capsys):
    import imageio.v3 as iio

    from jaxheading.synthetic import tunnel_frame

    iio.imwrite(tmp_path / "ok.png", tunnel_frame(64, 48, yaw=0.3))
    (tmp_path / "link.png").symlink_to(tmp_path / "ok.png")
    assert cli.main(["estimate", "contour", str(tmp_path / "link.png"), "--json"]) == 0
    assert json.loads(capsys.readouterr().out.splitlines()[0])
