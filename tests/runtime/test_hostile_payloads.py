"""Hostile payloads in the files and messages the runtime and the CLI read.

Each test is one probe of the report: a file or message that used to crash, be read as
something it is not, or allocate what its few bytes claim before it was refused.
  - `--weights` given a .npy file: one clear line, from `estimate` and `export` alike;
  - scan files whose ranges or angles are not (N,) real numbers (bools, text, complex,
    0-d, 2-D) or whose limits are bools: refused with the runtime's own check;
  - float64 images beyond float32: inf, so not valid, in NumPy as in JAX;
  - CNN weights that are not finite real floats: refused when loaded, every path;
  - a CompressedImage whose size its header does not give: refused undecoded;
  - a .npz that claims a huge array: refused from its .npy header, and members a reader
    does not need never read.
"""

from __future__ import annotations

import hashlib
import json
import math
import re
import struct
import tracemalloc
import zipfile

import jax
import numpy as np
import pytest
from flax import nnx

import jaxheading as jh
from jaxheading import io
from jaxheading.app import cli
from jaxheading.cnn import Architecture, HeadingCNN, load_model, load_weights, weights_dict
from jaxheading.runtime import (
    BundleError,
    HeadingRuntime,
    compressed_image_array,
    default_estimator,
    read_bundle,
    ros,
    write_bundle,
)
from jaxheading.synthetic import tunnel_frame, tunnel_scan

ARCH = Architecture(widths=(4, 8), dense=8, size=32)  # small: cheap to build and run
CAMERAS = ("depth", "contour", "cnn")
DATA = 1  # the CLI's exit code for a file at fault
HEADER_READ = 8 << 20  # bytes: what reading a few .npy headers may allocate, at most


def _weights() -> dict:
    return {k: np.array(v) for k, v in weights_dict(HeadingCNN(ARCH, rngs=nnx.Rngs(3))).items()}


def _estimator() -> dict:
    return {**default_estimator("cnn"), "arch": ARCH.to_dict(), "size": ARCH.size}


def _frame():
    return tunnel_frame(64, 48, yaw=0.25, noise=0.02)


def _one_line_error(capsys) -> str:
    err = capsys.readouterr().err
    assert err.startswith("jaxheading: ") and err.count("\n") == 1, err
    return err


def _peak_bytes(fn, *args):
    """(fn(*args) or the exception it raised, the most bytes Python and NumPy held meanwhile
    beyond what they held before)."""
    tracemalloc.start()
    try:
        try:
            out = fn(*args)
        except Exception as err:  # returned, for the caller to judge
            out = err
        return out, tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()


def _claim(path, members: dict, compression=zipfile.ZIP_DEFLATED) -> None:
    """A .npz whose members are {key: array} or {key: (shape, dtype, data_bytes)}: the
    latter an .npy header claiming `shape` followed by `data_bytes` zero bytes, written in
    1 MiB pieces (a compressed bomb costs little memory to make)."""
    fmt = np.lib.format
    with zipfile.ZipFile(path, "w", compression) as archive:
        for key, member in members.items():
            with archive.open(f"{key}.npy", "w", force_zip64=True) as handle:
                if isinstance(member, np.ndarray):
                    fmt.write_array(handle, member, allow_pickle=True)  # objects too
                    continue
                shape, dtype, size = member
                fmt.write_array_header_1_0(handle, {"descr": fmt.dtype_to_descr(
                    np.dtype(dtype)), "fortran_order": False, "shape": shape})
                piece = bytes(1 << 20)
                for start in range(0, size, len(piece)):
                    handle.write(piece[:size - start])


# ------------------------------------------------------------------ 1. --weights W.npy


def test_npy_weights_are_one_clear_line_for_estimate_and_export(tmp_path, capsys):
    weights = tmp_path / "w.npy"
    np.save(weights, np.zeros(3))
    message = "w.npy: cannot read CNN weights: not a valid .npz (a single .npy array"
    with pytest.raises(ValueError, match=re.escape(message)):
        load_model(weights)
    assert cli.main(["estimate", "cnn", "x.png", "--weights", str(weights)]) == DATA
    assert message in _one_line_error(capsys)
    out = tmp_path / "bundle"
    assert cli.main(["export", "--method", "cnn", "--weights", str(weights), "--out",
                     str(out)]) == DATA
    assert message in _one_line_error(capsys)
    assert not out.exists()


# ------------------------------------------------------------------ 2. scans of non-numbers


def _scan_file(tmp_path, name: str, **fields):
    path = tmp_path / name
    if name.endswith(".json"):
        path.write_text(json.dumps(fields))
    else:
        np.savez(path, **fields)
    return path


ANGLES = tunnel_scan(360)[1]
RANGES = tunnel_scan(360)[0]
BAD_SCANS = {  # name -> (file name, fields, what the message says)
    "bool ranges": ("s.npz", {"ranges": ANGLES < 0, "angles": ANGLES},
                    "ranges must be numbers, got dtype bool"),
    "text ranges": ("s.npz", {"ranges": np.array(["1.0"] * 360), "angles": ANGLES},
                    "array ranges has dtype <U3"),
    "complex ranges": ("s.npz", {"ranges": RANGES + 1j, "angles": ANGLES},
                       "array ranges has dtype complex"),
    "bool angles": ("s.npz", {"ranges": RANGES, "angles": ANGLES < 0},
                    "angles must be numbers, got dtype bool"),
    "complex angles": ("s.npz", {"ranges": RANGES, "angles": ANGLES * 1j},
                       "array angles has dtype complex"),
    "0-d ranges": ("s.npz", {"ranges": np.array(3.0), "angles": np.array(0.0)},
                   "ranges must be (N,) with 1 <= N <= 65536, got shape ()"),
    "2-D ranges": ("s.npz", {"ranges": RANGES.reshape(2, 180), "angles":
                             ANGLES.reshape(2, 180)}, "got shape (2, 180)"),
    "bool range_max": ("s.npz", {"ranges": RANGES, "angles": ANGLES,
                                 "range_max": np.array(True)},
                       "range_max must be a number, got bool"),
    "bool angle_increment": ("s.npz", {"ranges": RANGES, "angle_min": -3.0,
                                       "angle_increment": np.array(True)},
                             "angle_increment must be a number, got bool"),
    "JSON ranges a bare string": ("s.json", {"ranges": "inf", "angles": 0.0},
                                  "ranges must be numbers, got dtype <U3"),
    "JSON range_max true": ("s.json", {"ranges": RANGES.tolist(), "angles": ANGLES.tolist(),
                                       "range_max": True}, "range_max must be a number, got bool"),
    "JSON ranges holding true": ("s.json", {"ranges": [True] + RANGES.tolist()[1:],
                                            "angles": ANGLES.tolist()},
                                 "ranges must be a number, got bool"),
    "JSON nested ranges": ("s.json", {"ranges": [[1.0, 2.0]] * 180,
                                      "angles": ANGLES.tolist()},
                           "ranges must be a number, got list"),
    "JSON angles holding false": ("s.json", {"ranges": RANGES.tolist(),
                                             "angles": [False] + ANGLES.tolist()[1:]},
                                  "angles must be a number, got bool"),
}


@pytest.mark.parametrize("name", BAD_SCANS)
def test_scan_files_of_non_numbers_are_refused(name, tmp_path):
    file_name, fields, message = BAD_SCANS[name]
    path = _scan_file(tmp_path, file_name, **fields)
    with pytest.raises(io.InputError) as info:
        io.load_scan(path)
    assert message in str(info.value)


def test_scan_file_refusal_is_the_runtimes_own(tmp_path):
    """load_scan refuses bool ranges with what `HeadingRuntime.step_scan` says of them."""
    runtime = HeadingRuntime("lidar", default_estimator("lidar"))
    with pytest.raises(TypeError) as by_runtime:
        runtime.step_scan(ANGLES < 0, ANGLES)
    with pytest.raises(io.InputError) as by_file:
        io.load_scan(_scan_file(tmp_path, "b.npz", ranges=ANGLES < 0, angles=ANGLES))
    assert str(by_runtime.value) in str(by_file.value)


def test_good_scan_files_still_load(tmp_path):
    want = io.load_scan(_scan_file(tmp_path, "a.npz", ranges=RANGES, angles=ANGLES,
                                   range_max=np.float32(12.0)))
    assert want["ranges"].dtype == np.float32 and want["range_max"] == 12.0
    got = io.load_scan(_scan_file(tmp_path, "a.json", ranges=["inf", None] + RANGES.tolist()[2:],
                                  angles=ANGLES.tolist(), range_max=12))
    assert got["ranges"][0] == np.inf and np.isnan(got["ranges"][1])
    np.testing.assert_array_equal(got["ranges"][2:], want["ranges"][2:])
    ints = io.load_scan(_scan_file(tmp_path, "i.npz", ranges=np.full(360, 3, np.int16),
                                   angle_min=-math.pi, angle_increment=2 * math.pi / 360))
    assert ints["ranges"].dtype == np.float32 and (ints["ranges"] == 3).all()


@pytest.mark.parametrize("bad", ["bool ranges", "complex ranges", "bool angles"])
def test_jax_lidar_refuses_what_the_runtime_refuses(bad):
    ranges, angles = {"bool ranges": (RANGES < 5, ANGLES),
                      "complex ranges": (RANGES.astype(np.complex64), ANGLES),
                      "bool angles": (RANGES, ANGLES < 0)}[bad]
    with pytest.raises(TypeError, match="must be numbers, got dtype"):
        jh.lidar_heading(jh.LidarParams(), ranges, angles)
    ints = np.round(np.minimum(RANGES, 12)).astype(np.int32)
    assert bool(jh.lidar_heading(jh.LidarParams(), ints, ANGLES).valid)  # still numbers


# ------------------------------------------------------------------ 3. float64 beyond float32


def _jax_camera(method: str, image):
    if method == "cnn":
        model = load_weights(HeadingCNN(ARCH, rngs=nnx.Rngs(0)), _weights())
        return jax.jit(lambda m, x: jh.cnn_heading(jh.CnnParams(size=ARCH.size), m, x))(
            model, image)
    estimator = jh.methods.get(method)
    return jax.jit(estimator.run)(estimator.params(), image)


@pytest.mark.parametrize("method", CAMERAS)
def test_float64_image_beyond_float32_is_not_valid_in_numpy_as_in_jax(method):
    image = _frame().astype(np.float64) * 1e300  # every non-zero pixel is inf in float32
    runtime = (HeadingRuntime("cnn", _estimator(), _weights()) if method == "cnn" else
               HeadingRuntime(method, default_estimator(method)))
    with np.errstate(over="ignore"):  # JAX's float32, as the runtime's
        want = _jax_camera(method, image)
    got = runtime.step_image(image)
    assert (bool(want.valid), float(want.yaw_rate)) == (False, 0.0)
    assert (got.valid, got.yaw_rate, got.sx) == (False, 0.0, 32.0)
    ordinary = _frame().astype(np.float64) / 255  # float64 within float32: still valid
    assert runtime.step_image(ordinary).valid


# ------------------------------------------------------------------ 4. non-finite weights

NON_FINITE = {"NaN": np.nan, "inf": np.inf, "-inf": -np.inf, "1e300 (inf in float32)": 1e300}


@pytest.mark.parametrize("what", NON_FINITE)
def test_runtime_and_writer_refuse_non_finite_weights(what, tmp_path):
    weights = _weights()
    weights["convs.0.bias"] = np.array(weights["convs.0.bias"], np.float64)
    weights["convs.0.bias"][0] = NON_FINITE[what]
    with pytest.raises(BundleError, match="convs.0.bias holds NaN or inf .* not finite"):
        HeadingRuntime("cnn", _estimator(), weights)
    with pytest.raises(BundleError, match="not finite"):
        write_bundle(tmp_path / "b", "cnn", _estimator(), {"cnn": weights})
    assert not (tmp_path / "b").exists()


def test_bundle_with_non_finite_weights_does_not_load(tmp_path):
    """A bundle edited after export: -inf in a bias, the manifest's digest made to match."""
    bundle = tmp_path / "b"
    weights = _weights()
    write_bundle(bundle, "cnn", _estimator(), {"cnn": weights})
    weights["convs.0.bias"][0] = -np.inf
    npz = bundle / "cnn.npz"
    from jaxheading.runtime.bundle import _write_npz

    with npz.open("wb") as handle:
        _write_npz(handle, weights)
    manifest = json.loads((bundle / "manifest.json").read_text())
    manifest["weights"]["cnn"]["sha256"] = hashlib.sha256(npz.read_bytes()).hexdigest()
    (bundle / "manifest.json").write_text(json.dumps(manifest))
    for load in (read_bundle, HeadingRuntime.from_bundle, load_model):
        with pytest.raises(ValueError, match="convs.0.bias holds NaN or inf"):
            load(bundle)


BAD_WEIGHTS = {  # name -> (change to convs.0.bias, what the message says)
    "NaN": (lambda b: np.full_like(b, np.nan), "holds NaN or inf (in float32); the weights "
                                                "are not finite"),
    "inf": (lambda b: np.full_like(b, np.inf), "the weights are not finite"),
    "complex": (lambda b: b + 1j, "has dtype complex"),
    "bool": (lambda b: b > 0, "has dtype bool, not real floating point"),
    "int": (lambda b: b.astype(np.int32), "has dtype int32, not real floating point"),
}


@pytest.mark.parametrize("layout", ["bare .npz", "train-cnn folder"])
@pytest.mark.parametrize("name", BAD_WEIGHTS)
def test_load_model_refuses_weights_that_are_not_finite_real_floats(name, layout, tmp_path):
    change, message = BAD_WEIGHTS[name]
    weights = _weights()
    weights["convs.0.bias"] = change(weights["convs.0.bias"])
    if layout == "bare .npz":
        path = file = tmp_path / "w.npz"
    else:
        path, file = tmp_path, tmp_path / "weights.npz"
        (tmp_path / "arch.json").write_text(json.dumps(ARCH.to_dict()))
    np.savez(file, **weights)
    with pytest.raises(ValueError) as info:
        load_model(path, ARCH.size)
    assert message in str(info.value) and str(file) in str(info.value)


def test_export_refuses_non_finite_weights_in_one_line(tmp_path, capsys):
    weights = _weights()
    weights["convs.0.bias"][:] = [-np.inf] + [0.1] * (weights["convs.0.bias"].size - 1)
    np.savez(tmp_path / "weights.npz", **weights)
    (tmp_path / "arch.json").write_text(json.dumps(ARCH.to_dict()))
    out = tmp_path / "b"
    assert cli.main(["export", "--method", "cnn", "--weights", str(tmp_path), "--out",
                     str(out)]) == DATA
    assert "the weights are not finite" in _one_line_error(capsys)
    assert not out.exists()


# ------------------------------------------------------------------ 5. compressed images


def _webp_lossless_header(width: int, height: int) -> bytes:
    """RIFF / WEBP / VP8L with the 14-bit width - 1 and height - 1 of the lossless header."""
    bits = (width - 1) | (height - 1) << 14
    body = b"VP8L" + struct.pack("<I", 5) + b"\x2f" + struct.pack("<I", bits) + b"\0" * 3
    return b"RIFF" + struct.pack("<I", 4 + len(body)) + b"WEBP" + body


NO_SIZE = {  # CompressedImage data whose size is not in a PNG or JPEG header
    "lossless WebP claiming 16000 x 16000": ("webp", _webp_lossless_header(16000, 16000)),
    "GIF": ("gif", b"GIF89a" + struct.pack("<HH", 16000, 16000) + bytes(32)),
    "BMP": ("bmp", b"BM" + bytes(16) + struct.pack("<ii", 16000, 16000) + bytes(32)),
    "JPEG without a frame header": ("jpeg", b"\xff\xd8\xff\xe0" + struct.pack(">H", 16)
                                    + b"JFIF\0" + bytes(9) + b"\xff\xd9"),
    "PNG signature cut short": ("png", b"\x89PNG\r\n\x1a\n\0\0\0\x0dIHDR"),
}


@pytest.mark.parametrize("name", NO_SIZE)
def test_compressed_image_without_a_size_in_its_header_is_refused_undecoded(name,
                                                                            monkeypatch):
    fmt, data = NO_SIZE[name]
    runtime = HeadingRuntime("contour", default_estimator("contour"))

    def decode(_):
        raise AssertionError("decoded an image whose size was never checked")

    monkeypatch.setattr(ros, "_decode", decode)
    for step in (compressed_image_array, runtime.step_image_msg):
        with pytest.raises(ValueError, match="is not a PNG or JPEG whose header gives its "
                                             "size"):
            step({"format": fmt, "data": data})


def test_crafted_webp_header_claims_what_the_probe_sent():
    """Pillow reads 16000 x 16000 from the crafted header (and refuses it as a bomb)."""
    import io as stdio

    from PIL import Image

    with pytest.raises(Image.DecompressionBombError, match="256000000 pixels"):
        Image.open(stdio.BytesIO(_webp_lossless_header(16000, 16000)))


def test_png_and_jpeg_still_decode():
    import imageio.v3 as iio

    frame = _frame()
    png = {"format": "png", "data": iio.imwrite("<bytes>", frame, extension=".png")}
    np.testing.assert_array_equal(compressed_image_array(png), frame)
    jpeg = {"format": "jpeg", "data": iio.imwrite("<bytes>", frame, extension=".jpg")}
    assert compressed_image_array(jpeg).shape == frame.shape


# ------------------------------------------------------------------ 6. .npz bombs


def test_scan_npz_bomb_is_refused_from_its_header(tmp_path):
    path = tmp_path / "bomb.npz"  # 40 MB of zeros in a few kB
    _claim(path, {"ranges": ((10_000_000,), np.float32, 40_000_000), "angles": np.zeros(1)})
    assert path.stat().st_size < 100_000
    err, peak = _peak_bytes(io.load_scan, path)
    assert peak < HEADER_READ, f"{peak} bytes allocated before: {err}"
    assert isinstance(err, io.InputError) and "ranges of shape (10000000,) is too large (at " \
        "most 65536 values)" in str(err)


def test_scan_npz_members_not_needed_are_never_read(tmp_path):
    path = tmp_path / "scan.npz"
    _claim(path, {"ranges": RANGES, "angles": ANGLES,
                  "intensities": ((10_000_000,), np.float32, 40_000_000),
                  "notes": np.array([{"a": 1}], dtype=object)})  # a pickle, unread too
    scan, peak = _peak_bytes(io.load_scan, path)
    assert isinstance(scan, dict), scan
    np.testing.assert_array_equal(scan["ranges"], RANGES)
    assert peak < HEADER_READ, f"{peak} bytes allocated"


@pytest.mark.parametrize("layout", ["bare .npz", "train-cnn folder"])
def test_weights_npz_bomb_is_refused_from_its_header(layout, tmp_path):
    """dense.kernel claims 512 MiB (more than MAX_ARRAY_BYTES) and holds 1 MiB."""
    members = {**_weights(), "dense.kernel": ((1 << 14, 1 << 13), np.float32, 1 << 20)}
    if layout == "bare .npz":
        path = file = tmp_path / "w.npz"
    else:
        path, file = tmp_path, tmp_path / "weights.npz"
        (tmp_path / "arch.json").write_text(json.dumps(ARCH.to_dict()))
    _claim(file, members)
    err, peak = _peak_bytes(load_model, path, ARCH.size)
    assert peak < HEADER_READ, f"{peak} bytes allocated before: {err}"
    assert isinstance(err, ValueError) and str(file) in str(err)
    assert "array dense.kernel of shape (16384, 8192) is too large" in str(err)
    assert "MAX_ARRAY_BYTES" in str(err)


# ------------------------------------------------------------------ sweeps that are no sweep

SWEEP_BEAMS = 360


@pytest.mark.parametrize("angle_min, increment", [
    (-math.pi, 100.0),  # wraps each beam onto a direction it is not
    (-math.pi, 1e17),
    (1e17, 2 * math.pi / SWEEP_BEAMS),  # float64 has no room left for the increments
    (-math.pi, 2 * 2 * math.pi / SWEEP_BEAMS),  # two turns
])
def test_angles_that_are_no_lidar_sweep_are_refused_everywhere(angle_min, increment, tmp_path):
    ranges = np.full(SWEEP_BEAMS, 3.0, np.float32)
    msg = {"ranges": ranges, "angle_min": angle_min, "angle_increment": increment,
           "range_min": 0.15, "range_max": 12.0}
    runtime = HeadingRuntime("lidar", default_estimator("lidar"))
    with pytest.raises(ValueError, match="no 2D lidar's sweep"):
        runtime.step_laserscan(msg)
    with pytest.raises(ValueError, match="no 2D lidar's sweep"):
        jh.lidar_heading_laserscan(jh.LidarParams(), ranges, angle_min, increment)
    np.savez(tmp_path / "s.npz", ranges=ranges, angle_min=angle_min, angle_increment=increment)
    with pytest.raises(io.InputError, match="no 2D lidar's sweep"):
        io.load_scan(tmp_path / "s.npz")


@pytest.mark.parametrize("beams, angle_min, increment", [
    (360, -math.pi, 2 * math.pi / 360),  # the RPLidar A2, [-pi, pi)
    (361, -math.pi, 2 * math.pi / 360),  # both ends of the turn
    (360, 0.0, 2 * math.pi / 360),  # a [0, 2 pi) driver
    (360, math.pi, -2 * math.pi / 360),  # clockwise from pi
    (270, -3 * math.pi / 4, math.radians(1.0)),  # a 270 degree scanner
])
def test_real_sweeps_still_pass(beams, angle_min, increment):
    ranges = np.full(beams, 3.0, np.float32)
    msg = {"ranges": ranges, "angle_min": angle_min, "angle_increment": increment,
           "range_min": 0.15, "range_max": 12.0}
    out = HeadingRuntime("lidar", default_estimator("lidar")).step_laserscan(msg)
    assert math.isfinite(out.yaw_rate)
    jh.lidar_heading_laserscan(jh.LidarParams(), ranges, angle_min, increment)


def test_written_json_is_strict():
    """`jsonio.dumps`, the writer of every JSON file and record: NaN and inf as null (an
    open bin edge), NumPy as Python; never text that `jsonio.loads` refuses."""
    from pathlib import Path

    from jaxheading.runtime import jsonio

    value = {"bins": [{"curvature_min": 0.2, "curvature_max": float("inf")}],
             "nan": np.float32("nan"), "array": np.array([1.5, -np.inf]), "n": np.int64(3),
             "flag": np.bool_(True), "tuple": (1, 2), "path": Path("a/b")}
    text = jsonio.dumps(value, indent=1)
    assert jsonio.loads(text) == {"bins": [{"curvature_min": 0.2, "curvature_max": None}],
                                  "nan": None, "array": [1.5, None], "n": 3, "flag": True,
                                  "tuple": [1, 2], "path": "a/b"}
    itself = []
    itself.append(itself)
    with pytest.raises(ValueError, match="nested deeper than 32"):
        jsonio.dumps(itself)
    with pytest.raises(TypeError, match="set value"):
        jsonio.dumps({"x": {1}})
