"""ROS message adapters: `sensor_msgs` fields -> NumPy arrays. No ROS, no JAX needed.

A "message" is anything with the message's fields as attributes (rospy and rclpy
messages, rosbags' deserialised messages) or as keys of a dict.

    laserscan_arrays(msg, clockwise=False) -> {"ranges", "angles", "range_min", ...}
    image_array(msg)                       -> RGB (H, W, 3) or grey (H, W) uint8
    compressed_image_array(msg)            -> the same, from a JPEG/PNG CompressedImage

Lidar angles leave this module in REP-103: body frame, counter-clockwise from +x, so a
beam to the left has a positive angle. `sensor_msgs/LaserScan` is specified that way,
but some RPLidar drivers pass the device's native clockwise angles through unchanged.
For those set `clockwise=True`: beam i is then at -(angle_min + i * angle_increment).
The conversion lives here, at the adapter, never inside the estimator. Check a driver
by holding something close on the MAV's left: its beams must have positive angles.
"""

from __future__ import annotations

import math
import numbers
import struct

import numpy as np

from jaxheading.runtime import conventions
from jaxheading.runtime.conventions import FLT_MIN, MAX_BEAMS, MAX_PIXELS

__all__ = ["laserscan_arrays", "image_array", "compressed_image_array", "beam_array",
           "check_numbers", "check_sweep", "real_number", "IMAGE_ENCODINGS", "MAX_BEAMS",
           "MAX_PIXELS"]

# encoding -> (channels, index of R, G, B in a pixel); None for grey
IMAGE_ENCODINGS = {"rgb8": (3, (0, 1, 2)), "bgr8": (3, (2, 1, 0)), "mono8": (1, None),
                   "rgba8": (4, (0, 1, 2)), "bgra8": (4, (2, 1, 0)),
                   "8UC1": (1, None)}
_MISSING = object()


def _field(msg, name: str, kind: str, default=_MISSING):
    """msg.name or msg[name]; a clear error naming the message type if it is absent."""
    if isinstance(msg, dict):
        value = msg.get(name, default)
    else:
        value = getattr(msg, name, default)
    if value is _MISSING:
        raise ValueError(f"{kind} message has no field {name!r}")
    return value


def real_number(value, name: str) -> float:
    """`value` as a float (NaN and inf pass: judging them is the caller's rule); a
    TypeError for anything that is not a real number (a string, None, a bool, a list)."""
    if isinstance(value, np.ndarray) and value.ndim == 0:
        value = value[()]
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Real):
        raise TypeError(f"{name} must be a number, got {type(value).__name__}")
    try:
        return float(value)
    except OverflowError:  # an int beyond float64 (10**400): inf, untrusted like any inf
        return math.inf if value > 0 else -math.inf


def _count(msg, name: str, kind: str, default=_MISSING) -> int:
    value = _field(msg, name, kind, default)
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Integral):
        raise TypeError(f"{kind} {name} must be an integer, got {type(value).__name__}")
    return int(value)


def check_numbers(dtype, name: str) -> None:
    """TypeError unless `dtype` is an integer or float type. Bools, complex numbers, text
    and objects are refused: a cast to float32 would turn them into readings without a word
    (True as 1 m, the imaginary part dropped)."""
    dtype = np.dtype(dtype)
    if dtype.kind not in "iu" and not conventions.is_float(dtype):
        raise TypeError(f"{name} must be numbers, got dtype {dtype}")


def _length(values) -> int | None:
    """len() of a sized sequence, read before it is converted (None: no len; an array's
    size; a length beyond sys.maxsize counts as MAX_BEAMS + 1)."""
    if isinstance(values, np.ndarray):
        return values.size
    if isinstance(values, (str, bytes)):
        return None  # text: check_numbers refuses it
    try:
        return len(values)
    except OverflowError:  # range(10**20)
        return MAX_BEAMS + 1
    except TypeError:  # no len (a generator, a 0-d array): np.asarray judges it
        return None


def _nested(item) -> bool:
    """Whether a sequence's item is itself a sequence (np.asarray would make it a row)."""
    if isinstance(item, np.ndarray):
        return item.ndim > 0
    return not isinstance(item, numbers.Number) and _length(item) is not None


def beam_array(values, name: str) -> np.ndarray:
    """`(N,)` float32 of real numbers (NaN / inf kept), 1 <= N <= MAX_BEAMS.

    TypeError for non-numbers (strings, None entries, bools), ValueError for any other
    shape. float64 beyond float32 becomes inf, as JAX's conversion makes it. The length of
    a sized sequence, and that its items are not sequences, are checked before anything is
    converted: a `range(10**9)` is refused, not allocated.
    """
    conventions.refuse_masked(values, name)
    n = None if isinstance(values, np.ndarray) else _length(values)  # an array: no copy
    if n is not None and not 1 <= n <= MAX_BEAMS:
        raise ValueError(f"{name} must be (N,) with 1 <= N <= {MAX_BEAMS}, got {n} values")
    if isinstance(values, (list, tuple)) and any(_nested(v) for v in values):
        raise ValueError(f"{name} must be a flat sequence of numbers, not of sequences")
    try:
        array = np.asarray(values)
    except (TypeError, ValueError) as err:  # a ragged list
        raise ValueError(f"{name} must be a flat sequence of numbers ({err})") from None
    check_numbers(array.dtype, name)
    if array.ndim != 1 or not 1 <= array.size <= MAX_BEAMS:
        raise ValueError(f"{name} must be (N,) with 1 <= N <= {MAX_BEAMS}, got shape "
                         f"{array.shape}")
    with np.errstate(over="ignore"):
        return array.astype(np.float32)


def _wrap(angles: np.ndarray) -> np.ndarray:
    """Angles to [-pi, pi) (float64 in, float64 out)."""
    return angles - 2.0 * math.pi * np.floor((angles + math.pi) / (2.0 * math.pi))


def check_sweep(angle_min: float, increment: float, beams: int, kind: str = "scan") -> None:
    """ValueError unless angle_min + i * increment, i < beams, is a 2D lidar's sweep: finite,
    a non-zero increment, a start within one turn of 0 and at most one turn in all (its
    last beam may repeat its first). Past that the angles wrap onto beams they are not:
    a 100 rad increment scatters the ranges round the circle and still looked valid."""
    # judged in float32 too, as the angles are computed: 1e-300 is a zero increment there,
    # and a subnormal one (1e-45) counts as 0 (`conventions.flush_subnormal`)
    with np.errstate(over="ignore", under="ignore"):
        as_f32 = np.float32(angle_min), np.float32(increment)
    if not (np.isfinite(as_f32[0]) and np.isfinite(as_f32[1])) or abs(as_f32[1]) < FLT_MIN:
        raise ValueError(f"{kind} angle_min {angle_min} and angle_increment {increment} "
                         f"must be finite, the increment non-zero")
    # a full turn's last beam may sit on its first (span 2 pi): half an increment of slack
    # for rounding, not the whole one that let a 361st degree count beam 0 twice
    turn = 2 * math.pi
    if (abs(angle_min) > turn + 1e-6
            or abs(increment) * (beams - 1) > turn + 0.5 * abs(increment)):
        raise ValueError(f"{kind} angle_min {angle_min:g} and angle_increment {increment:g} "
                         f"over {beams} beams are no 2D lidar's sweep: it starts within "
                         f"+-2 pi and spans at most one turn")


def laserscan_arrays(msg, clockwise: bool = False) -> dict:
    """`sensor_msgs/LaserScan` fields as arrays, angles in REP-103.

    Args:
      msg: has angle_min, angle_increment (rad), ranges (N,) m, range_min, range_max (m)
        and optionally intensities (N,).
      clockwise: the driver reports clockwise angles (some RPLidar drivers); they are
        negated here so the result is counter-clockwise.
    Returns:
      {"ranges": (N,) float32 m, as sent (inf, 0 and NaN are the estimator's business),
       "angles": (N,) float32 rad CCW in [-pi, pi), "range_min", "range_max": float m, as
       sent (`HeadingRuntime.step_scan` decides whether to trust them),
       "intensities": (N,) float32 or None}
    Raises:
      TypeError for an ill-typed field, ValueError for a missing one, no or more than
      MAX_BEAMS ranges, or angles that are no sweep (`check_sweep`).
    """
    kind = "LaserScan"
    if not isinstance(clockwise, (bool, np.bool_)):  # the string "false" is truthy
        raise TypeError(f"clockwise must be True or False, got {clockwise!r}")
    ranges = beam_array(_field(msg, "ranges", kind), f"{kind} ranges")
    angle_min = real_number(_field(msg, "angle_min", kind), f"{kind} angle_min")
    increment = real_number(_field(msg, "angle_increment", kind), f"{kind} angle_increment")
    check_sweep(angle_min, increment, ranges.size, kind)
    with np.errstate(over="ignore", invalid="ignore"):
        angles = angle_min + increment * np.arange(ranges.size, dtype=np.float64)
        if clockwise:
            angles = -angles  # clockwise from +x -> counter-clockwise (REP-103)
        angles = _wrap(angles).astype(np.float32)
    intensities = _field(msg, "intensities", kind, None)
    if intensities is not None and _length(intensities) == 0:
        intensities = None  # the field is optional and often sent empty
    if intensities is not None:
        intensities = beam_array(intensities, f"{kind} intensities")
        if intensities.size != ranges.size:
            raise ValueError(f"LaserScan has {intensities.size} intensities for "
                             f"{ranges.size} ranges")
    return {"ranges": ranges, "angles": angles,
            "range_min": real_number(_field(msg, "range_min", kind), f"{kind} range_min"),
            "range_max": real_number(_field(msg, "range_max", kind), f"{kind} range_max"),
            "intensities": intensities}


def _as_bytes(data, kind: str) -> np.ndarray:
    """The data field as a flat uint8 array (bytes, bytearray, list, array.array, ndarray)."""
    if isinstance(data, memoryview) and data.format not in ("B", "b", "c"):
        raise TypeError(f"{kind} data must be bytes; got a memoryview of format "
                        f"{data.format!r} (its items are not bytes)")
    if isinstance(data, (bytes, bytearray, memoryview)):
        try:
            return np.frombuffer(data, dtype=np.uint8)
        except (BufferError, ValueError):  # a strided memoryview has no flat buffer
            raise TypeError(f"{kind} data must be one contiguous buffer of bytes") from None
    try:
        array = np.asarray(data)
    except (TypeError, ValueError):
        array = np.asarray(None)
    if array.ndim == 1 and array.size == 0:
        return np.zeros(0, np.uint8)
    if array.ndim == 1 and (array.dtype == np.uint8 or (
            array.dtype.kind in "iu" and array.min() >= 0 and array.max() <= 255)):
        return array.astype(np.uint8, copy=False)
    raise TypeError(f"{kind} data must be bytes or a flat sequence of values 0..255, got "
                    f"{type(data).__name__} of dtype {array.dtype}")


def image_array(msg) -> np.ndarray:
    """`sensor_msgs/Image` -> RGB `(H, W, 3)` uint8, or grey `(H, W)` uint8 for mono8.

    Encodings rgb8, bgr8, rgba8, bgra8 (alpha dropped), mono8 and 8UC1 (grey). Each row is
    `step` bytes, of which the first width * channels are pixels (drivers may pad rows);
    data must be exactly height * step bytes, and height * width at most MAX_PIXELS
    (checked before anything is allocated). ValueError or TypeError otherwise.
    """
    kind = "Image"
    encoding = _field(msg, "encoding", kind)
    if not isinstance(encoding, str):
        raise TypeError(f"Image encoding must be a string, got {type(encoding).__name__}")
    if encoding not in IMAGE_ENCODINGS:
        raise ValueError(f"Image encoding {encoding!r} is not supported; use one of "
                         f"{', '.join(IMAGE_ENCODINGS)}")
    channels, order = IMAGE_ENCODINGS[encoding]
    height, width = _count(msg, "height", kind), _count(msg, "width", kind)
    step = _count(msg, "step", kind, 0) or width * channels  # 0: unset, unpadded rows
    if height < 1 or width < 1:
        raise ValueError(f"Image of {width}x{height} px is empty")
    if height * width > MAX_PIXELS:
        raise ValueError(f"Image of {width}x{height} px exceeds the {MAX_PIXELS} supported")
    if step < width * channels:
        raise ValueError(f"Image step {step} is shorter than a {width}-px {encoding} row "
                         f"({width * channels} bytes)")
    data = _as_bytes(_field(msg, "data", kind), kind)
    if data.size != height * step:  # a short or a long buffer: the header is wrong
        raise ValueError(f"Image data has {data.size} bytes, {height} rows of {step} "
                         f"need {height * step}")
    rows = data.reshape(height, step)[:, :width * channels]
    pixels = rows.reshape(height, width, channels)
    if order is None:
        return np.ascontiguousarray(pixels[..., 0])
    return np.ascontiguousarray(pixels[..., list(order)])


def _encoded_size(data: bytes):
    """(height, width) from a PNG or baseline/progressive JPEG header; None if not found.

    Read before decoding so that a small message claiming a huge image is refused before
    the decoder allocates it.
    """
    if data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) >= 24:
        width, height = struct.unpack(">II", data[16:24])  # IHDR comes first
        return height, width
    i = 2 if data[:2] == b"\xff\xd8" else len(data)
    while i + 9 <= len(data) and data[i] == 0xFF:
        marker = data[i + 1]
        if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):  # start of frame
            return struct.unpack(">HH", data[i + 5:i + 9])
        if marker == 0xFF:  # fill byte
            i += 1
        elif marker == 0x01 or 0xD0 <= marker <= 0xD8:  # markers without a length
            i += 2
        else:
            i += 2 + struct.unpack(">H", data[i + 2:i + 4])[0]
    return None


def _decode(data: bytes) -> np.ndarray:
    """JPEG/PNG bytes -> RGB, RGBA or grey uint8, with OpenCV if present, else imageio."""
    try:
        import cv2
    except ImportError:
        cv2 = None
    if cv2 is not None:
        image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
        if image is None:
            raise ValueError("CompressedImage data could not be decoded (OpenCV)")
        if image.ndim == 3 and image.shape[-1] in (3, 4):
            image = image[..., [2, 1, 0]]  # OpenCV decodes to BGR(A); alpha dropped below
        return image
    try:
        import imageio.v3 as iio
    except ImportError:
        raise ImportError("decoding a CompressedImage needs OpenCV (pip install "
                          "opencv-python-headless) or imageio (pip install imageio); "
                          "neither is installed") from None
    try:  # as OpenCV reads them: CMYK and palettes as RGB, grey + alpha and 1-bit as grey
        mode = iio.immeta(data, plugin="pillow").get("mode")
        wanted = ("RGB" if mode in ("CMYK", "P", "PA", "YCbCr", "LAB", "HSV") else
                  "L" if mode in ("LA", "1") else None)
        return np.asarray(iio.imread(data, plugin="pillow", mode=wanted) if wanted
                          else iio.imread(data))
    except Exception as err:  # imageio's plugins raise many types for bad data
        raise ValueError(f"CompressedImage data could not be decoded ({err})") from None


def compressed_image_array(msg) -> np.ndarray:
    """`sensor_msgs/CompressedImage` (JPEG or PNG) -> RGB `(H, W, 3)` or grey `(H, W)` uint8.

    The size is read from the PNG / JPEG header and checked against MAX_PIXELS before
    decoding; data whose header gives no size (another format, a broken header) is refused
    undecoded, with a ValueError."""
    kind = "CompressedImage"
    fmt = str(_field(msg, "format", kind, "")).lower()
    if "compresseddepth" in fmt:
        raise ValueError(f"CompressedImage format {fmt!r}: depth images are not supported")
    data = _as_bytes(_field(msg, "data", kind), kind).tobytes()
    if not data:
        raise ValueError("CompressedImage has no data")
    size = _encoded_size(data)  # before decoding: a 10 kB file may claim 10^9 pixels
    if size is None:
        raise ValueError(f"CompressedImage ({fmt or 'no format'}) is not a PNG or JPEG whose "
                         f"header gives its size; only those are decoded"[:300])
    if size[0] * size[1] > MAX_PIXELS:
        raise ValueError(f"CompressedImage of {size[1]}x{size[0]} px exceeds the "
                         f"{MAX_PIXELS} supported")
    image = _decode(data)
    if image.dtype == np.uint16:
        image = (image // 257).astype(np.uint8)
    if image.dtype != np.uint8 or image.ndim not in (2, 3):
        raise ValueError(f"CompressedImage decoded to {image.dtype} {image.shape}; expected "
                         f"8-bit pixels")
    if image.shape[0] * image.shape[1] > MAX_PIXELS:
        raise ValueError(f"CompressedImage of {image.shape[1]}x{image.shape[0]} px exceeds "
                         f"the {MAX_PIXELS} supported")
    if image.ndim == 3 and image.shape[-1] == 1:
        image = image[..., 0]
    if image.ndim == 3:
        image = image[..., :3]
    return np.ascontiguousarray(image)
