"""Pick an offscreen OpenGL backend for MuJoCo's renderer before MuJoCo is imported.

MuJoCo reads `MUJOCO_GL` once, when `mujoco` is first imported, and without it tries GLFW,
which needs a display. `choose()` (call it before anything imports mujoco: the test
suite's conftest, `benchmarks.accuracy`) keeps a `MUJOCO_GL` the user set, else tries
EGL, then OSMesa, each in a subprocess (a missing driver cannot take this process down),
and sets the first that renders. No MuJoCo import here.
"""

from __future__ import annotations

import functools
import os
import subprocess
import sys

__all__ = ["choose", "probe", "BACKENDS"]

BACKENDS = ("egl", "osmesa")  # headless: a GPU or Mesa's llvmpipe; Mesa's software GL
_PROBE = ("import mujoco; m = mujoco.MjModel.from_xml_string('<mujoco><worldbody><geom "
          "size=\"1\"/></worldbody></mujoco>'); r = mujoco.Renderer(m, 8, 8); "
          "r.update_scene(mujoco.MjData(m)); r.render(); print('ok')")


@functools.cache
def probe(backend: str) -> tuple[bool, str]:
    """(True, "") if MuJoCo renders offscreen with MUJOCO_GL=`backend`, else (False, why)."""
    env = {k: v for k, v in os.environ.items() if k != "PYOPENGL_PLATFORM"}
    env["MUJOCO_GL"] = backend
    if backend in ("egl", "osmesa"):
        env["PYOPENGL_PLATFORM"] = backend
    try:
        run = subprocess.run([sys.executable, "-c", _PROBE], env=env, capture_output=True,
                             text=True, timeout=120)
    except subprocess.TimeoutExpired:
        return False, f"MUJOCO_GL={backend or 'glfw'}: making a context timed out"
    if run.returncode == 0 and run.stdout.strip().endswith("ok"):
        return True, ""
    last = (run.stderr.strip().splitlines() or ["no output"])[-1]
    return False, f"MUJOCO_GL={backend or 'glfw'}: no OpenGL context ({last[:200]})"


def choose() -> str:
    """The backend this process will render with ("" if none works or it is too late)."""
    if "MUJOCO_GL" in os.environ:
        return os.environ["MUJOCO_GL"]
    if "mujoco" in sys.modules:  # MuJoCo has already picked GLFW
        return ""
    for backend in BACKENDS:
        if probe(backend)[0]:
            os.environ["MUJOCO_GL"] = backend
            return backend
    return ""
