"""NumPy-only pieces that run with no JAX installed (the onboard side of jaxheading).

    HeadingRuntime.from_bundle(path)   load an exported bundle; step_image / step_scan /
                                       step_laserscan return a HeadingResult
    read_bundle, write_bundle, BundleError, default_estimator    the bundle format
    laserscan_arrays, image_array, compressed_image_array        ROS message adapters
    moore_boundary                     the Moore-neighbour boundary tracer (method b)

Nothing here imports JAX, Flax or MuJoCo (tests/runtime/test_bundle.py checks it).
"""

from jaxheading.runtime.bundle import (
    Bundle,
    BundleError,
    default_estimator,
    read_bundle,
    write_bundle,
)
from jaxheading.runtime.heading import HeadingResult, HeadingRuntime, SensorMismatchError
from jaxheading.runtime.moore import moore_boundary
from jaxheading.runtime.ros import compressed_image_array, image_array, laserscan_arrays

__all__ = ["Bundle", "BundleError", "HeadingResult", "HeadingRuntime", "SensorMismatchError",
           "compressed_image_array", "default_estimator", "image_array", "laserscan_arrays",
           "moore_boundary", "read_bundle", "write_bundle"]
