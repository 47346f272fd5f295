"""The `jaxheading estimate` and `demo` commands, end to end, and the input readers."""

import json
import math

import imageio.v3 as iio
import numpy as np
import pytest

from jaxheading import io
from jaxheading.app import cli
from jaxheading.synthetic import tunnel_frame, tunnel_scan


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    d = tmp_path_factory.mktemp("inputs")
    iio.imwrite(d / "right.png", tunnel_frame(160, 120, yaw=0.25, seed=1))
    iio.imwrite(d / "left.jpg", tunnel_frame(200, 150, yaw=-0.25, seed=2))
    iio.imwrite(d / "grey.png", tunnel_frame(160, 120, yaw=0.25)[..., 0])
    (d / "broken.png").write_bytes(b"not a png")
    iio.imwrite(d / "tiny.png", np.zeros((4, 4, 3), np.uint8))
    r, a = tunnel_scan(yaw=0.25)
    np.savez(d / "scan.npz", ranges=r, angles=a)
    np.savez(d / "laserscan.npz", ranges=r, angle_min=-math.pi,
             angle_increment=2 * math.pi / 360, range_min=0.15, range_max=12.0)
    with (d / "scan.csv").open("w") as f:
        f.write("angle,range\n")
        f.writelines(f"{x},{y}\n" for x, y in zip(a, r, strict=True))
    (d / "scan.json").write_text(json.dumps(
        {"ranges": ["inf" if not np.isfinite(v) else float(v) for v in r],
         "angle_min": -math.pi, "angle_increment": 2 * math.pi / 360}))
    (d / "badscan.npz").write_bytes(b"nope")
    np.savez(d / "noangles.npz", ranges=r)
    return d


def _json_lines(capsys):
    return [json.loads(line) for line in capsys.readouterr().out.splitlines()]


def test_estimate_images_json_and_errors(files, capsys, tmp_path):
    paths = [files / n for n in ("right.png", "broken.png", "left.jpg", "tiny.png", "grey.png",
                                 "missing.png")]
    rc = cli.main(["estimate", "contour", *map(str, paths), "--json",
                   "--overlay", str(tmp_path)])
    captured = capsys.readouterr()
    records = [json.loads(line) for line in captured.out.splitlines()]
    assert rc == 1  # some inputs failed, the others were still processed
    assert [r["file"].split("/")[-1] for r in records] == ["right.png", "left.jpg", "grey.png"]
    errors = captured.err.strip().splitlines()
    assert len(errors) == 3 and all(line.startswith("jaxheading: ") for line in errors)
    assert "broken.png" in errors[0] and "tiny.png" in errors[1] and "missing" in errors[2]
    right, left, _ = records
    for r in records:
        assert set(r) >= {"file", "sx", "sy", "sx_px", "sy_px", "yaw_rate", "valid", "threshold"}
        assert 0 <= r["sx"] <= 1 and 0 <= r["sy"] <= 1
    assert right["yaw_rate"] < 0 < left["yaw_rate"]  # open end right -> turn right
    assert right["sx_px"] == pytest.approx(right["sx"] * 160)
    assert (tmp_path / "right_contour.png").exists() and (tmp_path / "left_contour.png").exists()


def test_an_overlay_replaces_a_link_at_its_name_not_what_it_points_to(files, tmp_path):
    victim = tmp_path / "victim.txt"
    victim.write_text("VICTIM")
    (tmp_path / "ov").mkdir()
    (tmp_path / "ov" / "right_contour.png").symlink_to(victim)
    assert cli.main(["estimate", "contour", str(files / "right.png"), "--overlay",
                     str(tmp_path / "ov")]) == 0
    assert victim.read_text() == "VICTIM"
    written = tmp_path / "ov" / "right_contour.png"
    assert not written.is_symlink() and iio.imread(written).ndim == 3


def test_estimate_depth_overlay_and_beta(files, capsys, tmp_path):
    image = str(files / "right.png")
    assert cli.main(["estimate", "depth", image, "--json", "--overlay", str(tmp_path)]) == 0
    base = _json_lines(capsys)[0]
    assert cli.main(["estimate", "depth", image, "--json", "--beta", "2.5"]) == 0
    halved = _json_lines(capsys)[0]
    assert halved["yaw_rate"] == pytest.approx(base["yaw_rate"] / 2, rel=1e-5)
    overlay = iio.imread(tmp_path / "right_depth.png")
    assert overlay.shape[1] > 1.5 * overlay.shape[0]  # image and depth map side by side


@pytest.mark.parametrize("name", ["scan.npz", "laserscan.npz", "scan.csv", "scan.json"])
def test_estimate_lidar_formats_agree(files, capsys, name):
    assert cli.main(["estimate", "lidar", str(files / "scan.npz"), "--json"]) == 0
    want = _json_lines(capsys)[0]
    assert cli.main(["estimate", "lidar", str(files / name), "--json"]) == 0
    got = _json_lines(capsys)[0]
    assert got["yaw_rate"] == pytest.approx(want["yaw_rate"], abs=1e-5)
    assert want["yaw_rate"] < 0 and want["valid"] and want["sx"] is None


def test_estimate_lidar_theta_geom_and_bad_files(files, capsys, tmp_path):
    scan = str(files / "scan.npz")
    assert cli.main(["estimate", "lidar", scan, "--json", "--theta-geom", str(math.pi / 3)]) == 0
    base = _json_lines(capsys)[0]
    rc = cli.main(["estimate", "lidar", scan, str(files / "badscan.npz"),
                   str(files / "noangles.npz"), "--json", "--theta-geom", str(2 * math.pi / 3),
                   "--overlay", str(tmp_path)])
    captured = capsys.readouterr()
    assert rc == 1
    (slow,) = [json.loads(line) for line in captured.out.splitlines()]
    assert slow["yaw_rate"] == pytest.approx(base["yaw_rate"] / 2, rel=1e-4)
    err = captured.err.splitlines()
    assert len(err) == 2 and "badscan.npz" in err[0] and "angle" in err[1]
    assert (tmp_path / "scan_lidar.png").exists()


@pytest.mark.parametrize("argv", [
    ["estimate", "contour", "x.png", "--beta", "0"],
    ["estimate", "contour", "x.png", "--beta", "nan"],
    ["estimate", "lidar", "x.npz", "--median-window", "4"],
    ["estimate", "sideways", "x.png"],
])
def test_bad_arguments_are_usage_errors(argv, capsys):
    with pytest.raises(SystemExit) as exit_info:
        cli.main(argv)
    assert exit_info.value.code == 2
    err = capsys.readouterr().err  # one line, naming the argument and where to read more
    assert err.startswith("jaxheading: ") and err.count("\n") == 1 and "--help" in err


def test_wrong_gain_for_method(capsys):
    assert cli.main(["estimate", "lidar", "x.npz", "--beta", "2"]) == 2
    assert cli.main(["estimate", "depth", "x.png", "--theta-geom", "1"]) == 2


def test_demo_agrees_on_the_turn(capsys, tmp_path):
    assert cli.main(["demo", "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    rows = [line.split() for line in out.splitlines() if line.split()[:1] in
            (["depth"], ["contour"], ["lidar"])]
    assert len(rows) == 3 and all(row[-1] == "right" for row in rows)
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        "demo_contour.png", "demo_depth.png", "demo_lidar.png"]


def test_demo_names_no_turn_for_an_invalid_reading(capsys, tmp_path):
    """Yawed 89 degrees the camera sees a wall: a method with no valid reading says so,
    not "right" (its rate is 0)."""
    assert cli.main(["demo", "--yaw", "89", "--offset", "1.4", "--out", str(tmp_path)]) == 0
    rows = {line.split()[0]: line for line in capsys.readouterr().out.splitlines()
            if line.split()[:1] in (["depth"], ["contour"], ["lidar"])}
    assert "none: no valid reading" in rows["depth"] and "+0.0000" in rows["depth"]


def test_load_scan_rejects_mismatched_fields(tmp_path):
    np.savez(tmp_path / "m.npz", ranges=np.ones(5), angles=np.ones(4))
    with pytest.raises(io.InputError, match="4 angles for 5 ranges"):
        io.load_scan(tmp_path / "m.npz")
    with pytest.raises(io.InputError, match="suffix"):
        io.load_scan(tmp_path / "m.txt")
