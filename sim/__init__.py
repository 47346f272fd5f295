"""sim: the MJX tunnel world (tunnels, MAV, sensors, batched closed loop).

Modules: `tunnel` (MjSpec tunnels and presets), `world` (the MAV and the compiled
models), `controller` (velocity/altitude/yaw-rate cascade), `lidar` and `camera`
(sensors), `metrics` (geometry of the crash test), `rollout` (the closed loop),
`report` (plots and video). Nothing in `jaxheading`'s estimators imports this package.
"""

import contextlib as _contextlib
import io as _io

# mujoco.mjx prints "Failed to import warp" to stdout when the optional warp backend is
# absent; that would corrupt `--json` output, so import it once here, quietly.
with _contextlib.redirect_stdout(_io.StringIO()):
    from mujoco import mjx as _mjx  # noqa: F401
