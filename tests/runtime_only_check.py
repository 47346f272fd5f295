"""The onboard install works with NumPy alone: bundles of every method load and step.

Not a pytest module (no test_ prefix): `.ci/run` runs it as a script in a fresh venv that
holds only NumPy and `pip install --no-deps .`, the way the MAV installs jaxheading:

    python tests/runtime_only_check.py [--require-no-jax]

It writes a bundle of each method with `jaxheading.runtime.bundle.write_bundle` (random
CNN weights drawn in NumPy), loads it with `HeadingRuntime.from_bundle`, steps it once on
the analytic tunnel (`jaxheading.synthetic`, NumPy only) and checks the rate is finite,
and for the geometric methods that it turns left towards the open end. It also checks
that `import sim` and `import train` fail: they install as `jaxheading.sim` and
`jaxheading.train`. Exit code 0 = ok. Run it from outside the checkout's root (`python
tests/runtime_only_check.py` puts tests/, not the root, on the path).
"""

from __future__ import annotations

import importlib.machinery
import importlib.util
import math
import sys
import tempfile
from pathlib import Path

import numpy as np

HEAVY = ("jax", "jaxlib", "flax", "mujoco", "optax", "evosax")


def main(argv: list[str]) -> int:
    require_no_jax = "--require-no-jax" in argv
    installed = [m for m in HEAVY if importlib.util.find_spec(m) is not None]
    if require_no_jax and installed:
        print(f"runtime check: expected a NumPy-only venv, found {installed}")
        return 1

    import jaxheading.runtime as rt
    from jaxheading.runtime.bundle import METHODS, cnn_weight_shapes
    from jaxheading.synthetic import tunnel_frame, tunnel_scan

    frame = tunnel_frame(160, 120, yaw=-0.2)  # MAV yawed right: the open end is on the left
    ranges, angles = tunnel_scan(360, yaw=-0.2, noise=0.01)
    scan = {"angle_min": -math.pi, "angle_increment": 2 * math.pi / 360, "ranges": ranges,
            "range_min": 0.15, "range_max": 12.0}
    rng = np.random.default_rng(0)
    failures = []
    with tempfile.TemporaryDirectory() as tmp:
        for method in METHODS:
            estimator, weights = rt.default_estimator(method), None
            if method == "cnn":  # a small network: the check is the code path, not the fit
                estimator["size"] = estimator["arch"]["size"] = 64
                weights = {"cnn": {k: (0.1 * rng.standard_normal(s)).astype(np.float32)
                                   for k, s in cnn_weight_shapes(estimator["arch"]).items()}}
            path = rt.write_bundle(Path(tmp) / method, method, estimator, weights,
                                   {"check": "runtime_only"})
            runtime = rt.HeadingRuntime.from_bundle(path)
            out = (runtime.step_laserscan(scan) if method == "lidar"
                   else runtime.step_image(frame))
            ok = math.isfinite(out.yaw_rate) and (method == "cnn" or out.yaw_rate > 0)
            print(f"runtime check: {method:<8} yaw rate {out.yaw_rate:+.4f} rad/s, "
                  f"valid {out.valid}: {'ok' if ok else 'FAILED'}")
            if not ok:
                failures.append(method)
    # sim/ and train/ install under the jaxheading namespace: no generic top-level names
    # (this script's own folder holds the test folders tests/sim and tests/train: not searched)
    here = Path(__file__).resolve().parent
    paths = [p for p in sys.path if Path(p or ".").resolve() != here]
    generic = [m for m in ("sim", "train")
               if importlib.machinery.PathFinder.find_spec(m, paths) is not None]
    if generic:
        print(f"runtime check: top-level modules {generic} are importable; they must "
              f"install as jaxheading.{generic[0]}")
        failures.append("namespace")
    loaded = [m for m in HEAVY if sys.modules.get(m) is not None]
    if loaded:
        print(f"runtime check: the runtime imported {loaded}")
        failures.append("imports")
    # Worded unlike a test runner's summary, so that pytest's stays CI's closing count.
    if failures:
        print(f"runtime check: FAILED for {failures}")
        return 1
    print(f"runtime check: all {len(METHODS)} methods load and step with NumPy only")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
