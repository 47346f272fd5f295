"""Test-session set-up that must run before anything imports JAX or MuJoCo."""

import os
from pathlib import Path

# XLA compiles are most of the suite's time, and tests compile the same programs again (a
# CLI re-running its own config, a resume, the same rollout in several files): share them
# through JAX's persistent cache, across the xdist workers and the CLI subprocesses. Per
# checkout (a clean clone starts empty); the key holds the program and every version.
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR",
                      str(Path(__file__).resolve().parent.parent / ".jax-test-cache"))
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.5")
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES", "0")

from jaxheading import _opengl  # noqa: E402  (after the environment above)

# MuJoCo fixes its OpenGL backend at import: choose a headless one that works here (EGL,
# then OSMesa), or none, and the second renderer's tests skip with the reason.
_opengl.choose()
