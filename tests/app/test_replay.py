"""`jaxheading replay` on ROS1 and ROS2 bags written by rosbags, and the ROS adapters.

No JAX here: bundles are written with the runtime's own `write_bundle`.
"""

import csv
import math
import sys

import imageio.v3 as iio
import numpy as np
import pytest

from jaxheading.app import cli
from jaxheading.runtime import (
    HeadingRuntime,
    compressed_image_array,
    default_estimator,
    image_array,
    laserscan_arrays,
    write_bundle,
)
from jaxheading.synthetic import tunnel_frame, tunnel_scan

rosbags = pytest.importorskip("rosbags")

N_BEAMS = 360
INCREMENT = 2 * math.pi / N_BEAMS
SCAN_YAWS = (-0.3, -0.3, -0.3, 0.3, 0.3, 0.3)  # yawed right: the tunnel goes on to the left
FRAME_YAWS = (-0.25, -0.25, 0.25, 0.25)
LEFT = [1, 1, 1, -1, -1, -1]  # expected signs: open on the left -> positive (REP-103)


def _scans():
    """(ranges, angles) per message: angles -pi + i * INCREMENT, CCW."""
    return [tunnel_scan(N_BEAMS, yaw=yaw, noise=0.01, seed=i) for i, yaw in enumerate(SCAN_YAWS)]


def _clockwise_twin(ranges):
    """The same scan as a clockwise driver reports it, with angle_min = -pi and the same
    increment: its beam i points at CCW angle pi - i * INCREMENT = CCW beam (360 - i)."""
    return ranges[(N_BEAMS - np.arange(N_BEAMS)) % N_BEAMS]


def _frames():
    return [tunnel_frame(160, 120, yaw=yaw, seed=i) for i, yaw in enumerate(FRAME_YAWS)]


def _write_bag(path, ros1: bool):
    from rosbags.rosbag1 import Writer as Writer1
    from rosbags.rosbag2 import Writer as Writer2
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
    t = store.types
    serialize = store.serialize_ros1 if ros1 else store.serialize_cdr

    def header(ns, frame):
        stamp = t["builtin_interfaces/msg/Time"](sec=100 + ns // 10**9, nanosec=ns % 10**9)
        extra = {"seq": 0} if ros1 else {}
        return t["std_msgs/msg/Header"](stamp=stamp, frame_id=frame, **extra)

    def scan_msg(ns, ranges):
        return t["sensor_msgs/msg/LaserScan"](
            header=header(ns, "laser"), angle_min=-math.pi, angle_max=math.pi - INCREMENT,
            angle_increment=INCREMENT, time_increment=0.0, scan_time=0.1, range_min=0.15,
            range_max=12.0, ranges=ranges.astype(np.float32),
            intensities=np.zeros(0, np.float32))

    def image_msg(ns, frame, encoding):
        h, w = frame.shape[:2]
        pixels = frame[..., ::-1] if encoding == "bgr8" else frame
        step = w * 3 + 8  # padded rows, as some drivers send
        rows = np.zeros((h, step), np.uint8)
        rows[:, :w * 3] = pixels.reshape(h, w * 3)
        return t["sensor_msgs/msg/Image"](header=header(ns, "camera"), height=h, width=w,
                                          encoding=encoding, is_bigendian=0, step=step,
                                          data=rows.ravel())

    def compressed_msg(ns, frame):
        data = np.frombuffer(iio.imwrite("<bytes>", frame, extension=".png"), np.uint8)
        return t["sensor_msgs/msg/CompressedImage"](header=header(ns, "camera"),
                                                    format="png", data=data)

    writer = Writer1(path) if ros1 else Writer2(path, version=9)
    with writer:
        def connect(topic, msgtype):
            return writer.add_connection(topic, msgtype, typestore=store)

        scan = connect("/scan", "sensor_msgs/msg/LaserScan")
        scan_cw = connect("/scan_cw", "sensor_msgs/msg/LaserScan")
        image = connect("/camera/image_raw", "sensor_msgs/msg/Image")
        packed = connect("/camera/image_raw/compressed", "sensor_msgs/msg/CompressedImage")
        for i, (ranges, _) in enumerate(_scans()):
            ns = 10**9 + i * 10**8  # 10 Hz
            writer.write(scan, ns, serialize(scan_msg(ns, ranges), scan.msgtype))
            writer.write(scan_cw, ns, serialize(scan_msg(ns, _clockwise_twin(ranges)),
                                                scan_cw.msgtype))
        for i, frame in enumerate(_frames()):
            ns = 10**9 + i * 5 * 10**7  # 20 Hz
            encoding = ("rgb8", "bgr8")[i % 2]
            writer.write(image, ns, serialize(image_msg(ns, frame, encoding), image.msgtype))
            writer.write(packed, ns, serialize(compressed_msg(ns, frame), packed.msgtype))
    return path


@pytest.fixture(scope="module")
def bags(tmp_path_factory):
    d = tmp_path_factory.mktemp("bags")
    return {"ros1": _write_bag(d / "tunnel.bag", ros1=True),
            "ros2": _write_bag(d / "tunnel_ros2", ros1=False)}


@pytest.fixture(scope="module")
def bundles(tmp_path_factory):
    d = tmp_path_factory.mktemp("bundles")
    lidar = {**default_estimator("lidar"), "median_window": 3}
    return {"lidar": write_bundle(d / "lidar", "lidar", lidar),
            "depth": write_bundle(d / "depth", "depth", default_estimator("depth"))}


def _replay(bag, bundle, out, *extra):
    return cli.main(["replay", str(bag), "--bundle", str(bundle), "--out", str(out), *extra])


def _rows(out):
    with (out / "yaw_rates.csv").open(newline="") as handle:
        return list(csv.DictReader(handle))


def _rates(rows):
    return np.array([float(r["yaw_rate"]) for r in rows])


# ------------------------------------------------------------------ replay


@pytest.mark.parametrize("kind", ["ros2", "ros1"])
def test_replay_lidar(kind, bags, bundles, tmp_path, capsys):
    out = tmp_path / "out"
    assert _replay(bags[kind], bundles["lidar"], out) == 0
    assert "6 messages on /scan, 6 valid" in capsys.readouterr().out
    rows = _rows(out)
    assert list(rows[0]) == ["time", "stamp", "topic", "yaw_rate", "valid", "sx", "heading"]
    assert [r["topic"] for r in rows] == ["/scan"] * 6
    assert all(r["valid"] == "True" and r["sx"] == "" and r["heading"] for r in rows)
    np.testing.assert_allclose([float(r["time"]) for r in rows], np.arange(6) * 0.1, atol=1e-9)
    np.testing.assert_allclose([float(r["stamp"]) for r in rows], 101 + np.arange(6) * 0.1)
    assert list(np.sign(_rates(rows))) == LEFT
    # the same numbers as the runtime on the arrays that went into the bag
    rt = HeadingRuntime.from_bundle(bundles["lidar"])
    expected = [rt.step_scan(r, a).yaw_rate for r, a in _scans()]
    np.testing.assert_allclose(_rates(rows), expected, atol=1e-6)
    png = out / "yaw_rates.png"
    assert png.stat().st_size > 5000 and iio.imread(png).shape[2] in (3, 4)


def test_replay_replaces_a_link_at_its_csv_not_what_it_points_to(bags, bundles, tmp_path):
    victim = tmp_path / "victim.txt"
    victim.write_text("VICTIM")
    out = tmp_path / "out"
    out.mkdir()
    (out / "yaw_rates.csv").symlink_to(victim)
    assert _replay(bags["ros2"], bundles["lidar"], out) == 0
    assert victim.read_text() == "VICTIM"
    assert not (out / "yaw_rates.csv").is_symlink() and len(_rows(out)) == 6


def test_ros1_and_ros2_agree(bags, bundles, tmp_path):
    for kind in bags:
        assert _replay(bags[kind], bundles["lidar"], tmp_path / kind) == 0
    np.testing.assert_array_equal(_rates(_rows(tmp_path / "ros1")),
                                  _rates(_rows(tmp_path / "ros2")))


def test_clockwise_scan_gives_the_rates_of_its_ccw_twin(bags, bundles, tmp_path):
    assert _replay(bags["ros2"], bundles["lidar"], tmp_path / "ccw") == 0
    assert _replay(bags["ros2"], bundles["lidar"], tmp_path / "cw", "--scan-topic", "/scan_cw",
                   "--clockwise") == 0
    ccw, cw = _rates(_rows(tmp_path / "ccw")), _rates(_rows(tmp_path / "cw"))
    # the same beams summed in another order (float32 angles from float64 negation)
    np.testing.assert_allclose(cw, ccw, atol=1e-6)
    # read as counter-clockwise, the clockwise scan is the mirror image: every turn flips
    assert _replay(bags["ros2"], bundles["lidar"], tmp_path / "wrong", "--scan-topic",
                   "/scan_cw") == 0
    np.testing.assert_allclose(_rates(_rows(tmp_path / "wrong")), -ccw, atol=1e-6)


@pytest.mark.parametrize("topic", ["/camera/image_raw", "/camera/image_raw/compressed"])
def test_replay_camera(topic, bags, bundles, tmp_path):
    out = tmp_path / "cam"
    assert _replay(bags["ros1"], bundles["depth"], out, "--image-topic", topic) == 0
    rows = _rows(out)
    assert [r["topic"] for r in rows] == [topic] * 4
    assert all(r["valid"] == "True" and r["heading"] == "" for r in rows)
    sx = np.array([float(r["sx"]) for r in rows])
    assert np.all(sx[:2] < 80) and np.all(sx[2:] > 80)  # centroid left, then right of centre
    rates = _rates(rows)
    assert list(np.sign(rates)) == [1, 1, -1, -1]
    rt = HeadingRuntime.from_bundle(bundles["depth"])
    np.testing.assert_allclose(rates, [rt.step_image(f).yaw_rate for f in _frames()],
                               atol=1e-7)  # PNG and padded rgb8/bgr8 rows are lossless
    assert (out / "yaw_rates.png").stat().st_size > 5000


@pytest.mark.parametrize("what, message", [
    ("bag", "no such bag"),
    ("png", "not a readable ROS1 .bag or ROS2 bag"),
    ("topic", "no topic /nope; the bag has /camera/image_raw (sensor_msgs/msg/Image)"),
    ("bundle", "no such bundle directory"),
    ("type", "topic /camera/image_raw carries sensor_msgs/msg/Image, expected "
             "sensor_msgs/msg/LaserScan"),
])
def test_replay_errors_are_one_line(what, message, bags, bundles, tmp_path, capsys):
    bag, bundle, extra = bags["ros2"], bundles["lidar"], []
    if what == "bag":
        bag = tmp_path / "missing.bag"
    elif what == "png":  # a file that exists, of a kind rosbags does not know
        bag = tmp_path / "frame.png"
        bag.write_bytes(b"\x89PNG\r\n\x1a\n")
    elif what == "topic":
        extra = ["--scan-topic", "/nope"]
    elif what == "bundle":
        bundle = tmp_path / "no_bundle"
    else:
        extra = ["--scan-topic", "/camera/image_raw"]
    assert _replay(bag, bundle, tmp_path / "out", *extra) == 1
    err = capsys.readouterr().err
    assert err.startswith("jaxheading: ") and message in err, err
    assert len(err.strip().splitlines()) == 1
    assert not (tmp_path / "out" / "yaw_rates.csv").exists()


# ------------------------------------------------------------------ adapters


def _image_msg(frame, encoding, pad=4):
    channels = {"rgb8": 3, "bgr8": 3, "rgba8": 4, "bgra8": 4, "mono8": 1}[encoding]
    h, w = frame.shape[:2]
    if encoding == "mono8":
        pixels = frame[..., :1]
    else:
        alpha = np.full((h, w, 1), 200, np.uint8)
        rgba = np.concatenate([frame, alpha], -1)
        order = {"rgb8": [0, 1, 2], "bgr8": [2, 1, 0], "rgba8": [0, 1, 2, 3],
                 "bgra8": [2, 1, 0, 3]}[encoding]
        pixels = rgba[..., order]
    step = w * channels + pad
    rows = np.full((h, step), 77, np.uint8)  # padding bytes must be ignored
    rows[:, :w * channels] = pixels.reshape(h, -1)
    return {"height": h, "width": w, "encoding": encoding, "is_bigendian": 0, "step": step,
            "data": rows.tobytes()}


@pytest.mark.parametrize("encoding", ["rgb8", "bgr8", "rgba8", "bgra8", "mono8"])
def test_image_adapter(encoding):
    frame = tunnel_frame(40, 30, yaw=0.1)
    image = image_array(_image_msg(frame, encoding))
    expected = frame[..., 0] if encoding == "mono8" else frame
    np.testing.assert_array_equal(image, expected)


def test_image_adapter_errors():
    frame = tunnel_frame(40, 30)
    msg = _image_msg(frame, "rgb8")
    with pytest.raises(ValueError, match="encoding 'yuv422' is not supported"):
        image_array({**msg, "encoding": "yuv422"})
    with pytest.raises(ValueError, match="need"):
        image_array({**msg, "data": msg["data"][:-10]})
    with pytest.raises(ValueError, match="step 10 is shorter"):
        image_array({**msg, "step": 10})
    with pytest.raises(ValueError, match="Image message has no field 'height'"):
        image_array({k: v for k, v in msg.items() if k != "height"})


def test_compressed_adapter_with_opencv_imageio_or_neither(monkeypatch):
    frame = tunnel_frame(40, 30, yaw=0.1)
    png = {"format": "png", "data": iio.imwrite("<bytes>", frame, extension=".png")}
    jpeg = {"format": "rgb8; jpeg compressed bgr8",
            "data": iio.imwrite("<bytes>", frame, extension=".jpg", quality=95)}
    np.testing.assert_array_equal(compressed_image_array(png), frame)
    decoded = compressed_image_array(jpeg).astype(int)
    assert decoded.shape == frame.shape and np.abs(decoded - frame).mean() < 3
    monkeypatch.setitem(sys.modules, "cv2", None)  # imageio's turn
    np.testing.assert_array_equal(compressed_image_array(png), frame)
    monkeypatch.setitem(sys.modules, "imageio", None)
    monkeypatch.setitem(sys.modules, "imageio.v3", None)
    with pytest.raises(ImportError, match="needs OpenCV .* or imageio"):
        compressed_image_array(png)


def test_laserscan_adapter_clockwise():
    ranges, angles = tunnel_scan(N_BEAMS, yaw=-0.3)
    msg = {"angle_min": -math.pi, "angle_increment": INCREMENT, "ranges": ranges,
           "range_min": 0.15, "range_max": 12.0, "intensities": np.ones(N_BEAMS)}
    ccw = laserscan_arrays(msg)
    np.testing.assert_allclose(ccw["angles"], angles, atol=1e-6)
    assert ccw["intensities"].shape == (N_BEAMS,)
    cw = laserscan_arrays({**msg, "ranges": _clockwise_twin(ranges)}, clockwise=True)
    assert np.all((cw["angles"] >= -math.pi) & (cw["angles"] < math.pi))
    # beam i of the clockwise scan is CCW beam (360 - i): same direction, same range
    j = (N_BEAMS - np.arange(N_BEAMS)) % N_BEAMS
    np.testing.assert_allclose(np.cos(cw["angles"]), np.cos(angles[j]), atol=1e-6)
    np.testing.assert_allclose(np.sin(cw["angles"]), np.sin(angles[j]), atol=1e-6)
    np.testing.assert_array_equal(cw["ranges"], ranges[j])
    with pytest.raises(ValueError, match="3 intensities for 360 ranges"):
        laserscan_arrays({**msg, "intensities": [1, 2, 3]})
    with pytest.raises(ValueError, match="LaserScan message has no field 'angle_min'"):
        laserscan_arrays({"ranges": ranges})
