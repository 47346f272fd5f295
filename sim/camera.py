"""The forward camera (PlayStation Eye, FoV 75 deg), rendered by ray casting the tunnel.

One ray per pixel is cast against the tunnel's geoms (`sim.rays.trace_scene`, which hits
what `mjx.ray` on the tunnel's geom group would, the MAV excluded) from the camera at
body offset `sim.world.CAMERA_OFFSET`, looking along body +x. Pixel rays follow
`jaxheading.synthetic`: body x forward, y left, z up; image x grows right (= -y), image
y grows down (= -z); pixel centres at i + 0.5; focal length f = (W / 2) / tan(fov / 2) px,
fov horizontal: `CameraParams.fov` (static), or a traced `fov` passed to `pixel_rays` and
`render_scene_linear` (domain randomisation, `sim.randomise`).

The scene is lit only by the MAV's two LED bars (`sim.world.LED_OFFSETS`, each pointing
along body +x, paper section 3.1). For a ray that hits a wall at range D, point p, unit
normal n (turned to face the camera):

    E(p)  = sum_i P * cone(a_i . (p - L_i) / r_i) * max(n . (L_i - p) / r_i, 0) / r_i^2
            with L_i the LED position, a_i its axis, r_i = |L_i - p|,
            cone(c) = smoothstep((c - cos(led_cone)) / (1 - cos(led_cone))) ** led_falloff,
            1 on the LED axis, falling smoothly to 0 at the cone half-angle (falloff
            exponent > 1: a beam more peaked on its axis, < 1: flatter);
    rho   = geom_rgba[g] * mat_rgba[geom_matid[g]] * tex(p) * strata(p) * wet(p)
            * albedo_scale                                           (RGB albedo)
    L(p)  = rho / pi * E(p) * tint                                   (Lambertian radiance)
    I     = exposure * L(p) * T + airlight * tint * (1 - T),  T = exp(-dust * D)
                                                               (paper eqs. 1-2)

P = `led_power` (W per bar; the constant that turns watts into W/sr on the beam axis is
folded into `exposure`). tex is a deterministic procedural albedo texture of the world
point (sums of sines over five octaves, mean 1, relative std `texture`, coarsest
wavelength `texture_size` m), so the rock pattern is fixed to the wall, not to the frame.
strata(p) = 1 + strata * sin(2 pi z / strata_period + strata_phase): horizontal bands in
world z. wet(p) = 1 - wet * smoothstep(b(p + wet_offset) - 0.5), b a fixed low-frequency
sum of six sines of the world point (zero mean, unit std, wavelength ~`wet_size` m): dark
blotches over ~30% of the wall (past half depth on ~16%), `wet` the fraction of albedo
lost at their cores.
Both are functions of the world point, like tex, and are 1 by default (strata = wet = 0).
Rays that hit nothing (down the open end) have T = 0: pure airlight (black but for l and
the sensor noise). No shadow rays are cast: the LEDs sit 0.15 m beside the camera, so
their shadows are slivers. The airlight `l` is in image units (a fraction of full scale)
so it does not move with the exposure; `tint` is the LEDs' warm white. Keep l small
(default 0.001, 11 DN after gamma): with a constant l, eq. 1 makes a far wall darker than
the open end (l (1 - T) + reflection < l) wherever its reflection is below l T, and in a
tunnel lit only by the MAV the walls 20 m away reflect ~1e-4 of full scale.

Exposure: a rock wall (material albedo 0.55, geom factor 1, texture 1) 1.5 m straight
ahead at normal incidence gets E = 8.53 W/m^2 from the two 10 W bars, L = 1.49, and
reads exposure * L = 0.75 of full scale (red channel, tint 1) before dust and gamma
(0.70 with dust 0.05), 225 DN after gamma: near walls bright, the far end black.

Sensor (`expose`): I + shot_noise * sqrt(I) * N1 + read_noise * N2 (N1, N2 ~ N(0, 1) per
pixel and channel, drawn from `key` as the one normal sqrt(shot^2 I + read^2) N of the
same distribution), clip to [0, 1], gamma 1 / `gamma`, round to uint8.

Gradients: rays are cast on stop-gradient inputs; the range is given its gradient by
the implicit-function theorem on the hit surface's tangent plane,
D = n . (p - o) / (n . v) with p and n held fixed, which has exactly the cast value and
the true first-order derivative in the ray origin o and direction v. Every divisor is
made safe before dividing, so `jax.grad` never meets a NaN, also for rays that escape the
tunnel (their range is inf in `depth` and never enters a formula).
"""

from __future__ import annotations

import math
import numbers

import jax
import jax.numpy as jnp
import numpy as np

from jaxheading.pytree import check_in_range, pytree_dataclass, shown, static_field
from jaxheading.runtime.schema import PAPER
from jaxheading.sim.lidar import sensor_pose
from jaxheading.sim.rays import columns, dot3, narrow_matmul, scene_normals, scene_of, trace_scene
from jaxheading.sim.world import CAMERA_OFFSET, LED_OFFSETS

__all__ = ["CameraParams", "pixel_rays", "render_linear", "render_scene_linear", "expose",
           "render", "render_scene"]

_EPS = 1e-12

_MAX_PIXELS = 8192  # per side
_BIG = 1e6
# (low, high, low included) of each plain-number setting; the high ends are generous
_CAMERA_RANGES = {
    "fov": (0.0, math.radians(179.0), False), "led_power": (0.0, _BIG, True),
    "led_cone": (0.0, math.pi / 2, False), "dust": (0.0, _BIG, True),
    "airlight": (0.0, 1.0, True), "exposure": (0.0, _BIG, False),
    "gamma": (0.0, _BIG, False), "shot_noise": (0.0, _BIG, True),
    "read_noise": (0.0, _BIG, True), "texture": (0.0, _BIG, True),
    "texture_size": (0.0, _BIG, False), "led_falloff": (0.0, _BIG, False),
    "albedo_scale": (0.0, _BIG, True), "strata": (0.0, _BIG, True),
    "strata_period": (0.0, _BIG, False), "strata_phase": (-_BIG, _BIG, True),
    "wet": (0.0, 1.0, True), "wet_size": (0.0, _BIG, False),
}


@pytree_dataclass
class CameraParams:
    """Camera, LED and sensor model. SI units, angles in radians.

    Traced (tunable, vmappable): led_power (W per bar), led_cone (beam half-angle),
    dust (theta of eq. 2, 1/m), airlight (l of eq. 1, fraction of full scale), exposure
    (linear gain, see the module docstring), gamma, shot_noise (std of a unit signal,
    scaled by sqrt of the signal), read_noise (std, fraction of full scale), texture
    (relative std of the albedo texture, 0 = flat), texture_size (m, coarsest texture
    wavelength), tint (RGB of the LEDs' white, linear); led_falloff (exponent of the cone
    profile, 1 = smoothstep), albedo_scale (factor on every wall's albedo), strata
    (relative amplitude of the horizontal bands, 0 = none), strata_period (m, in world z),
    strata_phase (rad), wet (fraction of albedo lost at a wet patch's core, 0 = dry),
    wet_size (m, wavelength of the wet blotches), wet_offset (m, world shift (3,) of the
    blotch pattern). The defaults of the last eight leave the image as it was without them.
    Static: width, height (px; the PS Eye is 640x480 natively), fov (horizontal).
    """

    led_power: float = 10.0
    led_cone: float = math.radians(60.0)
    dust: float = 0.05
    airlight: float = 0.001
    exposure: float = 0.5
    gamma: float = 2.2
    shot_noise: float = 0.01
    read_noise: float = 0.004
    texture: float = 0.15
    texture_size: float = 1.0
    tint: tuple = (1.0, 0.96, 0.88)
    led_falloff: float = 1.0
    albedo_scale: float = 1.0
    strata: float = 0.0
    strata_period: float = 0.5
    strata_phase: float = 0.0
    wet: float = 0.0
    wet_size: float = 2.0
    wet_offset: tuple = (0.0, 0.0, 0.0)
    width: int = static_field(160)
    height: int = static_field(120)
    fov: float = static_field(PAPER.camera_fov)

    def __post_init__(self):
        """Plain numbers are checked (a 2 pi FoV would look backwards, a 0 gamma divide);
        arrays and tracers (domain randomisation under vmap) pass as they are."""
        for name in ("width", "height"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, numbers.Integral) or not (
                    1 <= value <= _MAX_PIXELS):
                raise ValueError(f"CameraParams.{name} must be a whole number of pixels in "
                                 f"[1, {_MAX_PIXELS}], got {shown(value)}")
        for name, (lo, hi, lo_ok) in _CAMERA_RANGES.items():
            check_in_range("CameraParams", name, getattr(self, name), lo, hi, lo_ok)
        for name, lo in (("tint", 0.0), ("wet_offset", -_BIG)):
            values = getattr(self, name)
            for value in values if isinstance(values, (tuple, list)) else ():
                check_in_range("CameraParams", name, value, lo, _BIG)


def pixel_rays(params: CameraParams, fov=None):
    """Unit body-frame ray directions `(H, W, 3)` float32 (x fwd, y left, z up).

    fov: horizontal FoV (rad), may be traced; None: the static `params.fov`, computed in
    float64 NumPy as before (the default image stays bit for bit what it was).
    """
    w, h = params.width, params.height
    uu, vv = np.meshgrid(np.arange(w) + 0.5 - w / 2, np.arange(h) + 0.5 - h / 2)
    if fov is None:
        f = (w / 2) / math.tan(params.fov / 2)
        rays = np.stack([np.full_like(uu, f), -uu, -vv], axis=-1)
        return jnp.asarray(rays / np.linalg.norm(rays, axis=-1, keepdims=True), jnp.float32)
    f = (w / 2) / jnp.tan(jnp.asarray(fov, jnp.float32) / 2)
    grid = jnp.asarray(np.stack([-uu, -vv], axis=-1), jnp.float32)
    rays = jnp.concatenate([jnp.broadcast_to(f, (h, w, 1)), grid], axis=-1)
    return rays / jnp.linalg.norm(rays, axis=-1, keepdims=True)


def _texture_waves():
    """Fixed wave vectors (unit, per octave) and phases of the albedo texture."""
    rng = np.random.default_rng(20190503)
    octaves, per_octave = 5, 4
    dirs = rng.standard_normal((octaves * per_octave, 3))
    dirs /= np.linalg.norm(dirs, axis=-1, keepdims=True)
    jitter = rng.uniform(0.8, 1.25, octaves * per_octave)
    freq = np.repeat(2.0 ** np.arange(octaves), per_octave) * jitter  # x 2 pi / size
    amp = np.repeat(0.6 ** np.arange(octaves), per_octave)
    amp /= np.sqrt(0.5 * np.sum(amp**2))  # unit std for independent phases
    phase = rng.uniform(0, 2 * np.pi, octaves * per_octave)
    return [np.asarray(a, np.float32) for a in (dirs * freq[:, None], amp, phase)]


_WAVES = _texture_waves()


def _wet_waves():
    """Fixed wave vectors (unit directions x ~1) and phases of the wet blotches."""
    rng = np.random.default_rng(20240611)
    n = 6
    dirs = rng.standard_normal((n, 3))
    dirs /= np.linalg.norm(dirs, axis=-1, keepdims=True)
    freq = rng.uniform(0.7, 1.4, n)  # x 2 pi / wet_size: one scale, not octaves: blotches
    amp = np.full(n, 1.0 / np.sqrt(0.5 * n))  # unit std for independent phases
    phase = rng.uniform(0, 2 * np.pi, n)
    return [np.asarray(a, np.float32) for a in (dirs * freq[:, None], amp, phase)]


_WET = _wet_waves()


# Taylor coefficients of sin x to x^11: under 6e-8 from sin on [-pi/2, pi/2]
_SIN_TAYLOR = tuple((-1.0) ** i / math.factorial(2 * i + 1) for i in range(6))


def _sin_turns(u):
    """sin(2 pi u) for u in turns: the nearest whole turn taken off, the rest folded into
    a quarter turn either side of 0 (sin(pi - x) = sin x), then an odd polynomial. About
    a dozen multiply-adds, where a GPU's sin spends ~3 ms on the texture's 20 per pixel
    of 256 frames at 640x480 (BENCHMARKS.md). Within 2e-7 of float64 sin; the turn
    carries the argument's own float32 rounding, as sin of the angle would."""
    r = u - jnp.round(u)
    r = jnp.where(r > 0.25, 0.5 - r, jnp.where(r < -0.25, -0.5 - r, r))
    x = (2 * math.pi) * r
    x2 = x * x
    poly = _SIN_TAYLOR[-1]
    for c in _SIN_TAYLOR[-2::-1]:
        poly = poly * x2 + c
    return x * poly


def _albedo_texture(params: CameraParams, points):
    """Relative albedo (N,) at world points (N, 3): mean 1, std `texture`, >= 0.05."""
    vecs, amp, phase = _WAVES
    turns = (narrow_matmul(points, vecs.T) / jnp.maximum(params.texture_size, 1e-3)
             + phase / (2 * np.pi))
    waves = jnp.sum(_sin_turns(turns) * amp, axis=-1)
    return jnp.maximum(1.0 + params.texture * waves, 0.05)


def _none(strength) -> bool:
    """A strength that is a plain 0 (not traced): its factor is 1 without computing it."""
    return isinstance(strength, numbers.Real) and strength == 0


def _wall_albedo(params: CameraParams, points):
    """Relative albedo (N,) at world points (N, 3): texture x strata x wet x albedo_scale,
    each factor exactly 1 when its strength is 0. A plain 0 (the strata's and wet's
    defaults) skips its sines (7 of the 27 per pixel; the texture's are 20); the product
    is the same value, as x * 1 = x (the same bits but where XLA folds the constant 1)."""
    albedo = (jnp.ones(points.shape[:1], jnp.float32) if _none(params.texture)
              else _albedo_texture(params, points))  # max(1 + 0 x waves, 0.05) = 1
    if not _none(params.strata):
        albedo = albedo * (1.0 + params.strata * _sin_turns(
            points[:, 2] / jnp.maximum(params.strata_period, 1e-3)
            + params.strata_phase / (2 * np.pi)))
    if not _none(params.wet):
        vecs, amp, phase = _WET
        shifted = points + jnp.asarray(params.wet_offset, jnp.float32)
        turns = (narrow_matmul(shifted, vecs.T) / jnp.maximum(params.wet_size, 1e-3)
                 + phase / (2 * np.pi))
        blotch = jnp.sum(_sin_turns(turns) * amp, axis=-1)
        albedo = albedo * (1.0 - params.wet * _smoothstep(blotch - 0.5))
    return albedo * params.albedo_scale


def _smoothstep(x):
    x = jnp.clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


def _irradiance(params: CameraParams, leds, axis, points, normals):
    """E (N,) in W/m^2 at surface points (N, 3) with normals (N, 3) from LEDs (K, 3).
    Per LED and component (K and 3 are tiny), so XLA fuses it into one pass."""
    cos_edge = jnp.cos(params.led_cone)
    normal, point = columns(normals), columns(points)
    total = 0.0
    for led in leds:
        w = [led[i] - point[i] for i in range(3)]  # point -> LED
        r2 = jnp.maximum(dot3(w, w), 1e-6)
        norm = jnp.sqrt(r2)
        to_led = [c / norm for c in w]
        cos_inc = jnp.maximum(dot3(normal, to_led), 0.0)
        off_axis = -dot3(to_led, axis)
        edge = _smoothstep((off_axis - cos_edge) / jnp.maximum(1.0 - cos_edge, 1e-6))
        # edge ** falloff as edge * edge ** (falloff - 1): exp(0) = 1 makes falloff 1
        # exact, and the log of a clamped edge keeps d/dfalloff finite where the cone is 0
        cone = edge * jnp.exp((params.led_falloff - 1.0) * jnp.log(jnp.maximum(edge, _EPS)))
        total = total + params.led_power * cone * cos_inc / r2
    return total


# pixels (wide, high) per tile of the cast's ray order: a kernel block of consecutive rays
# (sim.ray_kernel.FRAME_BLOCK, 64) then sees a 16 x 4 patch of the frame, not a strip of
# one row, and skips more of the scene (1.1x in the box test: BENCHMARKS.md). Frames the
# tile does not divide keep rows.
TILE = (8, 4)


def _tiled(shape, tile=TILE):
    return shape[0] % tile[1] == 0 and shape[1] % tile[0] == 0


def to_tiles(x, tile=TILE):
    """Per-pixel values `(H, W, ...)` as `(H W, ...)` in tile order (row-major tiles, each
    row-major), or in rows where `tile` does not divide the frame."""
    (h, w), (tw, th) = x.shape[:2], tile
    if not _tiled((h, w), tile):
        return x.reshape(h * w, *x.shape[2:])
    x = x.reshape(h // th, th, w // tw, tw, *x.shape[2:]).swapaxes(1, 2)
    return x.reshape(h * w, *x.shape[4:])


def from_tiles(x, shape, tile=TILE):
    """`to_tiles` undone: `(H W, ...)` back to `(H, W, ...)` for `shape` = (H, W)."""
    (h, w), (tw, th) = shape, tile
    if not _tiled(shape, tile):
        return x.reshape(h, w, *x.shape[1:])
    x = x.reshape(h // th, w // tw, th, tw, *x.shape[1:]).swapaxes(1, 2)
    return x.reshape(h, w, *x.shape[4:])


def render_scene_linear(scene, params: CameraParams, qpos, fov=None):
    """Noise-free linear image `(H, W, 3)` float32 (eq. 1, before noise, clip and gamma)
    and the true range along each pixel ray, depth `(H, W)` float32 (m, inf: no hit),
    of a `sim.rays.Scene` seen from the MAV pose `qpos`, with horizontal FoV `fov` (rad,
    may be traced; None: `params.fov`). Unbatched: vmap over poses and scenes."""
    shape = (params.height, params.width)
    origin, rot = sensor_pose(qpos, CAMERA_OFFSET)
    dirs = narrow_matmul(to_tiles(pixel_rays(params, fov)), rot.T)  # cast in tiles
    t, col, hit = trace_scene(scene, origin, dirs)
    points = origin + t[:, None] * dirs
    normals = scene_normals(scene, col, points, dirs)

    leds = jnp.stack([sensor_pose(qpos, off)[0] for off in LED_OFFSETS])
    irradiance = _irradiance(params, leds, rot[:, 0], points, normals)
    albedo = scene.albedo[col] * _wall_albedo(params, points)[:, None]
    tint = jnp.asarray(params.tint, jnp.float32)
    radiance = albedo / jnp.pi * irradiance[:, None] * tint
    transmission = jnp.where(hit, jnp.exp(-params.dust * jnp.where(hit, t, 0.0)), 0.0)
    linear = (params.exposure * radiance * transmission[:, None]
              + params.airlight * tint * (1.0 - transmission[:, None]))
    depth = jnp.where(hit, t, jnp.inf)
    return from_tiles(linear, shape), from_tiles(depth, shape)


def render_linear(world, params: CameraParams, d, qpos):
    """`render_scene_linear` on the world's tunnel (`d` unused: the tunnel is static)."""
    return render_scene_linear(scene_of(world), params, qpos)


def expose(params: CameraParams, linear, key):
    """The sensor: shot + read noise from `key`, clip, gamma, round -> uint8 `(H, W, 3)`.

    The two noises are independent Gaussians, so their sum is one Gaussian of variance
    shot^2 I + read^2: one normal per value instead of two, the same distribution (the
    draws, and so the noise bits, are not those of two normals)."""
    signal = jnp.maximum(linear, 0.0)
    var = params.shot_noise**2 * signal + params.read_noise**2
    # no noise at all where var is 0, with a finite derivative there
    std = jnp.where(var > 0, jnp.sqrt(jnp.maximum(var, _EPS)), 0.0)
    noisy = signal + std * jax.random.normal(key, signal.shape)
    level = jnp.clip(noisy, 0.0, 1.0)
    encoded = jnp.power(jnp.maximum(level, 1e-8), 1.0 / params.gamma)
    return jnp.round(255.0 * encoded).astype(jnp.uint8)


def render_scene(scene, params: CameraParams, qpos, key):
    """`render` on a `sim.rays.Scene`."""
    linear, depth = render_scene_linear(scene, params, qpos)
    return expose(params, linear, key), depth


def render(world, params: CameraParams, d, qpos, key):
    """One camera frame: image `(H, W, 3)` uint8 RGB and depth `(H, W)` float32 (m, inf:
    the ray hits nothing). Pure and unbatched: `jax.vmap` it over drones (qpos, key).
    """
    return render_scene(scene_of(world), params, qpos, key)
