"""Test-session set-up that must run before anything imports MuJoCo."""

from jaxheading import _opengl

# MuJoCo fixes its OpenGL backend at import: choose a headless one that works here (EGL,
# then OSMesa), or none, and the second renderer's tests skip with the reason.
_opengl.choose()
