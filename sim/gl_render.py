"""A second, independent renderer for validation: MuJoCo's own OpenGL renderer.

The project's camera (`sim.camera`) ray-casts the tunnel and shades it with its own
formula; every default was chosen on its frames. To check that a method transfers, the
same MjSpec tunnel is drawn here by `mujoco.Renderer` (rasterised, OpenGL's lighting
model, MuJoCo's materials and fog), from the same pose, with the same intrinsics, and
scored against the same geometric truth (`sim.truth`).

What is the same as `sim.camera`:
  - the tunnel's geoms, and each geom's albedo (geom rgba x material rgba, as the ray
    caster reads them);
  - the pinhole camera: at `CAMERA_OFFSET` on the MAV, looking along body +x, horizontal
    FoV `CameraParams.fov`, `width` x `height`;
  - the light: only the two LED bars, as spotlights at `LED_OFFSETS` pointing along body
    +x, with inverse-square falloff (attenuation 0, 0, 1) and the cone's half-angle
    `led_cone`; MuJoCo's headlight and ambient light are off;
  - the radiometric scale: each spot's diffuse colour is exposure * P / pi * tint, so a
    Lambertian wall reads what eq. 1 gives it before dust;
  - the sensor after the light reaches it: `sim.camera.expose` (shot and read noise,
    clip, gamma), applied to the renderer's 8-bit linear output.

What differs, on purpose (that is what makes it a second opinion):
  - MuJoCo's spot profile (cos^exponent inside a hard cutoff) for the project's smoothstep
    cone; MuJoCo's default material specular highlights (0.5);
  - dust as MuJoCo's linear fog from 0 m to 2 / dust m towards the airlight colour,
    where eq. 2 is exponential (the two agree at 0 m and have the same mean optical
    depth over [0, 2 / dust]);
  - rasterised 8-bit linear colour (the darks are posterised after gamma), no albedo
    texture, OpenGL's per-fragment lighting.

Needs an OpenGL context: `MUJOCO_GL=egl` (GPU or Mesa's llvmpipe) or `osmesa`, set before
MuJoCo is imported (`jaxheading._opengl.choose()` does that). `available()` says whether
one can be made here.
"""

from __future__ import annotations

import math
import os

import jax
import mujoco
import numpy as np

from jaxheading._opengl import probe
from jaxheading.sim.camera import CameraParams, expose
from jaxheading.sim.tunnel import TunnelSpec, build_tunnel
from jaxheading.sim.world import CAMERA_OFFSET, LED_OFFSETS

__all__ = ["GLRenderer", "available", "SPOT_EXPONENT", "NEAR", "FAR"]

SPOT_EXPONENT = 2.0  # cos^2 inside the cutoff: a soft beam like the smoothstep cone
NEAR, FAR = 0.02, 200.0  # m: clip planes (MuJoCo's defaults scale with the model)


def available() -> tuple[bool, str]:
    """(True, "") if MuJoCo can render offscreen in this process, else (False, why).

    MuJoCo picked its backend from MUJOCO_GL when it was imported; this probes that one in
    a subprocess. `jaxheading._opengl.choose()`, called before MuJoCo is imported, sets
    MUJOCO_GL to a backend that works here.
    """
    backend = os.environ.get("MUJOCO_GL", "")
    ok, why = probe(backend)
    if not ok and not backend:
        why += "; set MUJOCO_GL=egl or osmesa (or call jaxheading._opengl.choose() first)"
    return ok, why


def _eye_spec(spec: TunnelSpec, camera: CameraParams) -> mujoco.MjSpec:
    """The tunnel plus a mocap 'eye' body carrying the camera and the two LED spots."""
    mj = build_tunnel(spec)
    eye = mj.worldbody.add_body(name="eye", mocap=True)
    fovy = 2 * math.degrees(math.atan(math.tan(camera.fov / 2) * camera.height / camera.width))
    # MuJoCo cameras look along their -z with +y up: image right = body -y, up = body z
    eye.add_camera(name="front", pos=list(CAMERA_OFFSET), fovy=fovy,
                   quat=_quat_from_axes([0, -1, 0], [0, 0, 1]))
    for i, offset in enumerate(LED_OFFSETS):
        light = eye.add_light(name=f"led{i}", pos=list(offset), dir=[1.0, 0.0, 0.0])
        light.type = mujoco.mjtLightType.mjLIGHT_SPOT
        light.castshadow = False  # the LEDs sit 0.15 m beside the lens: slivers only
        light.attenuation = [0.0, 0.0, 1.0]
        light.cutoff = math.degrees(camera.led_cone)
        light.exponent = SPOT_EXPONENT
        light.ambient = [0.0, 0.0, 0.0]
    return mj


def _quat_from_axes(x_axis, y_axis) -> list:
    """Unit quaternion (w, x, y, z) of the frame with these x and y axes."""
    x, y = np.asarray(x_axis, float), np.asarray(y_axis, float)
    mat = np.stack([x, y, np.cross(x, y)], axis=1).reshape(-1)
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, mat)
    return quat.tolist()


class GLRenderer:
    """Frames of one tunnel from MuJoCo's OpenGL renderer (see the module docstring).

    `render(qpos, key)` -> image `(H, W, 3)` uint8 RGB; `depth(qpos)` -> range along each
    pixel ray `(H, W)` float32 m (inf: nothing within `FAR`); `geoms(qpos)` -> the id of
    the tunnel geom each pixel sees `(H, W)` int (-1: none), in the C model's numbering.
    Holds an OpenGL context: `close()` it, or use it as a context manager.
    """

    def __init__(self, spec: TunnelSpec, camera: CameraParams | None = None):
        camera = CameraParams() if camera is None else camera
        self.spec, self.camera = spec, camera
        mj = _eye_spec(spec, camera)
        mj.visual.global_.offwidth = max(camera.width, 1)
        mj.visual.global_.offheight = max(camera.height, 1)
        self.model = mj.compile()
        m = self.model
        # geom rgba overrides a material's in OpenGL, while the ray caster multiplies them
        wall = m.geom_matid >= 0
        m.geom_rgba[wall, :3] = np.clip(m.geom_rgba[wall, :3]
                                        * m.mat_rgba[m.geom_matid[wall], :3], 0.0, 1.0)
        m.vis.headlight.active = 0
        m.vis.headlight.ambient[:] = m.vis.headlight.diffuse[:] = 0.0
        extent = m.stat.extent  # clip planes and fog are in units of the model's extent
        m.vis.map.znear, m.vis.map.zfar = NEAR / extent, FAR / extent
        tint = np.asarray(camera.tint, float)
        m.light_diffuse[:] = float(camera.exposure) * float(camera.led_power) / math.pi * tint
        m.light_specular[:] = 0.3 * tint  # MuJoCo's default light specular, in the LED's tint
        m.vis.map.fogstart = 0.0
        m.vis.map.fogend = 2.0 / max(float(camera.dust), 1e-6) / extent
        m.vis.rgba.fog[:3] = float(camera.airlight) * tint
        self.data = mujoco.MjData(m)
        self._renderer = mujoco.Renderer(m, camera.height, camera.width)
        self._options = mujoco.MjvOption()
        self._options.flags[mujoco.mjtVisFlag.mjVIS_LIGHT] = 0
        self._fog = camera.dust > 0
        f = (camera.width / 2) / math.tan(camera.fov / 2)
        u = np.arange(camera.width) + 0.5 - camera.width / 2
        v = np.arange(camera.height) + 0.5 - camera.height / 2
        # range along a pixel ray = z-depth * |ray| / f (the ray through pixel (u, v) is
        # (f, -u, -v) in the body frame)
        self._ray_scale = np.sqrt(f**2 + u[None, :] ** 2 + v[:, None] ** 2) / f

    def close(self):
        self._renderer.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def _pose(self, qpos):
        qpos = np.asarray(qpos, float)
        self.data.mocap_pos[0] = qpos[:3]
        self.data.mocap_quat[0] = qpos[3:7] / np.linalg.norm(qpos[3:7])
        mujoco.mj_kinematics(self.model, self.data)
        mujoco.mj_camlight(self.model, self.data)
        self._renderer.update_scene(self.data, camera="front", scene_option=self._options)
        self._renderer.scene.flags[mujoco.mjtRndFlag.mjRND_FOG] = self._fog

    def linear(self, qpos) -> np.ndarray:
        """The renderer's own output `(H, W, 3)` uint8: linear colour, no sensor."""
        self._pose(qpos)
        return self._renderer.render().copy()

    def render(self, qpos, key) -> np.ndarray:
        """A camera frame `(H, W, 3)` uint8: the linear colour through `expose`."""
        linear = self.linear(qpos).astype(np.float32) / 255.0
        return np.asarray(jax.device_get(_expose(self.camera, linear, key)))

    def depth(self, qpos) -> np.ndarray:
        """Range along each pixel ray `(H, W)` float32 m; inf where nothing is within FAR."""
        self._pose(qpos)
        self._renderer.enable_depth_rendering()
        try:
            z = self._renderer.render().astype(np.float64)
        finally:
            self._renderer.disable_depth_rendering()
        return np.where(z < 0.999 * FAR, z * self._ray_scale, np.inf).astype(np.float32)

    def geoms(self, qpos) -> np.ndarray:
        """The geom id each pixel sees `(H, W)` int32, -1 where none."""
        self._pose(qpos)
        self._renderer.enable_segmentation_rendering()
        try:
            seg = self._renderer.render()
        finally:
            self._renderer.disable_segmentation_rendering()
        geom = mujoco.mjtObj.mjOBJ_GEOM
        return np.where(seg[..., 1] == geom, seg[..., 0], -1).astype(np.int32)


_expose = jax.jit(expose)
