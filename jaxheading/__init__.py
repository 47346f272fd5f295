"""jaxheading: heading regulation of MAVs in dark tunnels, in JAX.

The paper's four estimators, each a pure, jittable and vmappable function of
`(params, input) -> result`:

    depth_heading    method a, dark channel prior depth -> closing -> K-means -> centroid
    contour_heading  method b, Otsu -> largest dark 8-connected region -> box centre
    cnn_heading      method c, a Flax NNX CNN regresses the centroid from 128x128 grey
    lidar_heading    method d, 2D lidar vector geometry
    centroid_to_yaw_rate   the section 2.2.4 map from a centroid to a yaw rate

Names load lazily, so `import jaxheading` is cheap and `jaxheading.runtime` (NumPy only)
never pulls in JAX.
"""

from __future__ import annotations

import importlib

__version__ = "0.1.0"

_EXPORTS = {
    "centroid_to_yaw_rate": "jaxheading.rate",
    "LidarParams": "jaxheading.lidar",
    "LidarResult": "jaxheading.lidar",
    "lidar_heading": "jaxheading.lidar",
    "lidar_heading_laserscan": "jaxheading.lidar",
    "ContourParams": "jaxheading.contour",
    "ContourResult": "jaxheading.contour",
    "contour_heading": "jaxheading.contour",
    "otsu_threshold": "jaxheading.contour",
    "label_components": "jaxheading.contour",
    "DepthParams": "jaxheading.depth",
    "DepthResult": "jaxheading.depth",
    "depth_heading": "jaxheading.depth",
    "CnnParams": "jaxheading.cnn",
    "CnnResult": "jaxheading.cnn",
    "HeadingCNN": "jaxheading.cnn",
    "cnn_heading": "jaxheading.cnn",
    "moore_boundary": "jaxheading.runtime.moore",
}

_SUBMODULES = {"cnn", "contour", "depth", "export", "lidar", "methods", "params", "rate", "replay",
               "runtime"}

__all__ = sorted(_EXPORTS) + ["__version__"]


def __getattr__(name):
    if name in _SUBMODULES:
        return importlib.import_module(f"jaxheading.{name}")
    if name in _EXPORTS:
        value = getattr(importlib.import_module(_EXPORTS[name]), name)
        globals()[name] = value  # cache: later lookups skip this hook
        return value
    raise AttributeError(f"module 'jaxheading' has no attribute {name!r}")


def __dir__():
    return __all__
