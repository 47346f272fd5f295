"""`HeadingRuntime`: one estimator, loaded from a bundle, stepped one sensor reading at a time.

NumPy only (the estimators are `jaxheading.runtime.estimators`, NumPy twins of the JAX
ones). Typical use on the MAV::

    rt = HeadingRuntime.from_bundle("bundle/")
    out = rt.step_laserscan(scan_msg)            # lidar bundle
    out = rt.step_image(frame, encoding="bgr8")  # camera bundle: depth, contour or cnn
    publish(out.yaw_rate if out.valid else 0.0)

Every step returns a `HeadingResult`: the yaw-rate command (rad/s, REP-103: + turns left,
already clipped to +-max_yaw_rate and 0 when the estimate is not valid), `valid`, the
camera centroid `sx` (px of the input image) or the lidar `heading` (rad, CCW), the
estimator's diagnostics and the method.
"""

from __future__ import annotations

import dataclasses
import importlib
from pathlib import Path

import numpy as np

from jaxheading.runtime import conventions, ros, schema
from jaxheading.runtime.bundle import (
    Bundle,
    BundleError,
    _as_arrays,
    check_estimator,
    check_weights,
    read_bundle,
)

__all__ = ["HeadingRuntime", "HeadingResult", "SensorMismatchError"]


class SensorMismatchError(TypeError):
    """A camera reading given to a lidar runtime, or a scan to a camera runtime."""


@dataclasses.dataclass(frozen=True)
class HeadingResult:
    """One step's output. `sx` is set for camera methods, `heading` for lidar."""

    method: str
    yaw_rate: float  # rad/s, REP-103 (+ = counter-clockwise = turn left)
    valid: bool
    sx: float | None = None  # camera: centroid x in px of the input image (0 = left edge)
    heading: float | None = None  # lidar: angle of d_l + d_c + d_r, rad CCW from +x
    # the estimator's extras (masks, sector vectors...); not part of ==
    diagnostics: dict = dataclasses.field(default_factory=dict, compare=False)


def _as_weight_sets(weights) -> dict:
    """{name: {key: array}}; a flat {key: array} dict is taken as the CNN's set "cnn"."""
    if not weights:
        return {}
    if not isinstance(weights, dict):
        raise BundleError(f"weights must be a {{name: {{key: array}}}} dict, got "
                          f"{type(weights).__name__}")
    if all(isinstance(v, dict) for v in weights.values()):
        return {name: _as_arrays(name, arrays, "weights") for name, arrays in weights.items()}
    return {"cnn": _as_arrays("cnn", weights, "weights")}


def _image_rgb(image, encoding: str | None) -> np.ndarray:
    """An image as the estimators take it: RGB `(H, W, 3)` or grey `(H, W)`."""
    conventions.refuse_masked(image, "image")
    try:
        image = np.asarray(image)
    except (TypeError, ValueError) as err:  # a ragged nest of lists
        raise ValueError(f"image must be an array of pixels ({err})") from None
    if image.dtype.name == "bfloat16":  # a float NumPy cannot compute in
        image = image.astype(np.float32)
    if not (image.dtype == np.uint8 or np.issubdtype(image.dtype, np.floating)):
        raise TypeError(f"image must be uint8 in [0, 255] or float in [0, 1], got dtype "
                        f"{image.dtype}")
    if encoding is not None and not isinstance(encoding, str):
        raise TypeError(f"encoding must be a string or None, got {type(encoding).__name__}")
    if image.ndim == 3 and image.shape[-1] == 1:
        image = image[..., 0]
    channels = 1 if image.ndim == 2 else (image.shape[-1] if image.ndim == 3 else None)
    if channels not in (1, 3, 4):
        raise ValueError(f"image must be (H, W), (H, W, 1), (H, W, 3) or (H, W, 4), got "
                         f"shape {image.shape}")
    if image.shape[0] * image.shape[1] > ros.MAX_PIXELS:  # the estimators' working memory
        raise ValueError(f"image of {image.shape[1]}x{image.shape[0]} px exceeds the "
                         f"{ros.MAX_PIXELS} supported")
    if encoding is None:  # inferred from the shape, colour in RGB(A) order
        encoding = {1: "mono8", 3: "rgb8", 4: "rgba8"}[channels]
    if encoding not in ros.IMAGE_ENCODINGS:
        raise ValueError(f"unknown encoding {encoding!r}; use one of "
                         f"{', '.join(ros.IMAGE_ENCODINGS)} (or None to infer)")
    want, order = ros.IMAGE_ENCODINGS[encoding]
    if channels != want:  # either way: a grey frame sent as rgba8 is a wiring error too
        raise ValueError(f"a {encoding} image has {want} channel(s), got shape {image.shape}")
    if channels == 1:
        return image
    return np.ascontiguousarray(image[..., list(order)])


class HeadingRuntime:
    """A method's estimator with its settings and weights; steps single readings.

    Args:
      method: lidar, depth, contour or cnn.
      estimator: every setting of the method (`jaxheading.runtime.bundle.ESTIMATOR_KEYS`;
        `default_estimator(method)` gives the paper's).
      weights: {name: {key: array}} as in a bundle; for cnn a flat `weights_dict` is
        accepted too.
      provenance: carried along for logs (what the bundle says about itself).
    """

    def __init__(self, method: str, estimator: dict, weights: dict | None = None,
                 provenance: dict | None = None):
        self.estimator = check_estimator(method, estimator)
        self.weights = _as_weight_sets(weights)
        check_weights(method, self.estimator, self.weights)
        spec = schema.method(method)
        self.method = method
        self.provenance = dict(provenance or {})
        self.sensor = spec.sensor
        module, name = spec.numpy.split(":")
        self._twin = getattr(importlib.import_module(module), name)

    @classmethod
    def from_bundle(cls, path) -> HeadingRuntime:
        """Load a bundle directory (BundleError if it is missing, corrupt or invalid)."""
        return cls.from_loaded(read_bundle(Path(path)))

    @classmethod
    def from_loaded(cls, bundle: Bundle) -> HeadingRuntime:
        return cls(bundle.method, bundle.estimator, bundle.weights, bundle.provenance)

    def __repr__(self) -> str:
        return f"HeadingRuntime(method={self.method!r}, sensor={self.sensor!r})"

    def _step(self, reading, settings: dict | None = None) -> HeadingResult:
        out = self._twin(reading, self.estimator if settings is None else settings,
                         self.weights)
        return HeadingResult(self.method, out["yaw_rate"], out["valid"], sx=out.get("sx"),
                             heading=out.get("heading"), diagnostics=out["diagnostics"])

    def _need(self, sensor: str, call: str) -> None:
        if self.sensor != sensor:
            right = "step_image or step_image_msg" if self.sensor == "camera" else \
                "step_scan or step_laserscan"
            raise SensorMismatchError(f"this runtime runs the {self.method} method, which "
                                      f"takes {self.sensor} readings: call {right}, "
                                      f"not {call}")

    # ---------------------------------------------------------------- camera

    def step_image(self, image, encoding: str | None = None) -> HeadingResult:
        """One camera frame -> yaw-rate command.

        Args:
          image: `(H, W, 3)` colour, `(H, W, 4)` with alpha, or grey `(H, W)`/`(H, W, 1)`;
            uint8 in [0, 255] or float in [0, 1].
          encoding: the channel order, a ROS encoding (rgb8, bgr8, rgba8, bgra8, mono8);
            None takes RGB(A) for colour shapes.
        """
        self._need("camera", "step_image")
        return self._step(_image_rgb(image, encoding))

    def step_image_msg(self, msg) -> HeadingResult:
        """A `sensor_msgs/Image` or `CompressedImage` (one with a `format` field); one with
        both a `format` and an `encoding` is refused (ValueError): it could be either."""
        self._need("camera", "step_image_msg")
        has = (msg.__contains__ if isinstance(msg, dict)
               else lambda field: hasattr(msg, field))
        if has("format") and has("encoding"):
            raise ValueError("an image message with both 'format' (CompressedImage) and "
                             "'encoding' (Image) is ambiguous: send one of the two")
        image = ros.compressed_image_array(msg) if has("format") else ros.image_array(msg)
        return self.step_image(image)

    # ---------------------------------------------------------------- lidar

    def step_scan(self, ranges, angles, range_min: float | None = None,
                  range_max: float | None = None) -> HeadingResult:
        """One scan -> yaw-rate command.

        Args:
          ranges: `(N,)` metres; inf, 0 and beyond range_max are open space, NaN and
            below range_min are dropped (the lidar method's invalid-return policy).
          angles: `(N,)` body-frame beam angles, rad, counter-clockwise from +x (REP-103);
            a NaN or inf angle drops its beam. 1 <= N <= `ros.MAX_BEAMS`.
          range_min, range_max: the sensor's limits, m (a LaserScan's own describe its
            sensor). Each replaces the bundle's only if it is finite and in [0, 1e4], and the
            pair only if then min < max; otherwise the bundle's stand
            (`conventions.scan_limits`, the rule `lidar_heading_laserscan` applies too).
        Raises:
          TypeError for non-numbers, ValueError for shapes that are not (N,) alike.
        """
        self._need("lidar", "step_scan")
        ranges, angles = ros.beam_array(ranges, "ranges"), ros.beam_array(angles, "angles")
        if angles.shape != ranges.shape:
            raise ValueError(f"ranges and angles must be (N,) alike, got {ranges.shape} and "
                             f"{angles.shape}")
        given = [None if v is None else ros.real_number(v, name)
                 for v, name in ((range_min, "range_min"), (range_max, "range_max"))]
        with np.errstate(over="ignore"):  # beyond float32 is inf, and so not trusted
            lo, hi = conventions.scan_limits(*given, self.estimator["range_min"],
                                             self.estimator["range_max"], np)
        settings = {**self.estimator, "range_min": float(lo), "range_max": float(hi)}
        return self._step((ranges, angles), settings)

    def step_laserscan(self, msg, clockwise: bool = False) -> HeadingResult:
        """A `sensor_msgs/LaserScan` (object or dict with its fields) -> yaw-rate command.

        `clockwise=True` for drivers that report clockwise angles (some RPLidar drivers):
        `ros.laserscan_arrays` converts them to REP-103 before the estimator sees them.
        The message's range_min/range_max replace the bundle's under `step_scan`'s rule;
        intensities are unused.
        """
        self._need("lidar", "step_laserscan")
        scan = ros.laserscan_arrays(msg, clockwise=clockwise)
        return self.step_scan(scan["ranges"], scan["angles"], scan["range_min"],
                              scan["range_max"])
