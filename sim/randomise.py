"""Domain randomisation of the forward camera: per-frame nuisances drawn from a PRNG key.

`Randomisation` gives each effect a closed range (lo, hi), drawn uniformly and
independently per frame, every field from its own subkey (so turning one effect off leaves
the other draws unchanged); None leaves an effect off: the base camera's value, or the
identity for the pose and image effects. `draw` turns a key into a `Draw` (a pytree of
the drawn values), `render_drawn` renders one, `render_randomised` does both.

One frame (`render_drawn`):

    pose    qpos turned by pitch about body y, then roll about body x (`tilt`): the whole
            MAV body, so the camera AND the LED bars, a rigid sensor head;
    render  `sim.camera.render_scene_linear` with the drawn `CameraParams` (LEDs, walls,
            dust, sensor) and the drawn horizontal FoV (traced);
    image   x white balance -> `motion_blur` -> `reduce_resolution` -> `sim.camera.expose`
            (shot and read noise, clip, gamma, uint8): blur and resolution act on the
            linear image before the noise, as in a camera.

The depth is the true range along each full-resolution pixel ray (no blur). The frame's
geometric truth is `sim.truth.farthest_visible_x_in(line, scene, camera, qpos_used,
fov=fov_used)`, with the pose and FoV that `render_randomised` returns.
"""

from __future__ import annotations

import dataclasses
import math
import numbers

import jax
import jax.numpy as jnp

from jaxheading.pytree import pytree_dataclass, register
from jaxheading.sim.camera import CameraParams, expose, render_scene_linear
from jaxheading.sim.rays import EXACT

__all__ = ["Randomisation", "Draw", "draw", "render_drawn", "render_randomised", "tilt",
           "motion_blur", "reduce_resolution"]

_DEG = math.pi / 180


def _range(default, words, test):
    """A static (lo, hi) field: `test(v)` must hold at both ends, `words` says so."""
    return dataclasses.field(default=default,
                             metadata={"static": True, "test": test, "words": words})


@register
@dataclasses.dataclass(frozen=True)
class Randomisation:
    """Ranges (lo, hi), closed, drawn uniformly per frame; None: not randomised.

    Lights (`CameraParams` fields of the same names):
      led_power (5, 20) W per bar: half to twice the 10 W default, dimmed bars or a
        sagging battery to a brighter build (+-1 stop of light).
      led_cone (40, 80) deg half-angle, in rad: narrow 80 deg to flood 160 deg full-angle
        LED optics, around the 60 deg default.
      led_falloff (0.5, 3) exponent of the cone profile: 0.5 a flat beam with a hard edge,
        3 a hot spot on the axis; 1 is the default smoothstep.
    Walls (world-fixed patterns, see `sim.camera`):
      albedo_scale (0.6, 1.4) x every albedo: the 0.55 rock from 0.33 (dark shale,
        soot) to 0.77 (limestone, shotcrete).
      texture (0.05, 0.35) relative std: smooth shotcrete to rough blasted rock (0.15).
      texture_size (0.3, 3) m coarsest wavelength: drill-hole scale to large slabs (1).
      strata (0, 0.3) relative amplitude of the horizontal bands: none to clearly banded.
      strata_period (0.2, 1.5) m in world z: bed thicknesses of layered rock.
      strata_phase (0, 2 pi) rad: where the bands sit in height, the whole cycle.
      wet (0, 0.5) fraction of albedo lost at a wet patch's core: water darkens diffuse
        rock by up to about half.
      wet_size (1, 5) m blotch wavelength: seepage from a metre across to a wall section.
      wet_offset (0, 100) m per world axis: shifts the blotch pattern, >> wet_size, so a
        fresh pattern per draw.
    Medium:
      dust (0, 0.15) 1/m: clean air to a haze that leaves T = 0.22 at 10 m (0.05).
      airlight (0, 0.003) fraction of full scale: up to 3x the default, 18 DN after gamma;
        kept small for the reason in `sim.camera` (a large l lights the far walls).
    Sensor:
      exposure (0.25, 1) linear gain: +-1 stop around 0.5 (auto-exposure error).
      gamma (1.8, 2.6): the range of display encodings around sRGB's ~2.2.
      white_balance (0.85, 1.15) gain per RGB channel, drawn apart: the residual error of
        an auto white balance under LEDs of unknown colour temperature.
      shot_noise (0, 0.03), read_noise (0, 0.012) fraction of full scale: none to 3x the
        defaults (a small sensor at high gain).
      blur (0, 6) px of the rendered image, horizontal box: the yaw smear; at the default
        160 px width (f = 104 px) 6 px is 1.7 rad/s over a 1/30 s exposure. Scale it with
        the width. Lengths <= 1 px leave the image unchanged.
      resolution (1, 2) factor: the detail of a camera with 1/factor the pixels per axis,
        rendered at the output size, area-averaged down and linearly upsampled back.
    Geometry:
      fov_scale (0.9, 1.1) x the base camera's horizontal FoV: +-10% for lens tolerance,
        another lens, calibration error.
      pitch (-5, 5) deg, in rad, about body y, positive nose down (REP-103): the MAV's
        attitude while it accelerates and a mount tilt; roll (-5, 5) deg, in rad, about
        body x, positive left side up. Both turn the whole sensor head, LEDs included.

    Static (hashable, no leaves): pass it to `jax.jit` like any argument. Invalid ranges
    raise a one-line ValueError `Randomisation.NAME: ...`.
    """

    led_power: tuple | None = _range((5.0, 20.0), ">= 0 W", lambda v: v >= 0)
    led_cone: tuple | None = _range((40 * _DEG, 80 * _DEG), "in (0, pi) rad",
                                    lambda v: 0 < v < math.pi)
    led_falloff: tuple | None = _range((0.5, 3.0), "> 0", lambda v: v > 0)
    albedo_scale: tuple | None = _range((0.6, 1.4), ">= 0", lambda v: v >= 0)
    texture: tuple | None = _range((0.05, 0.35), ">= 0", lambda v: v >= 0)
    texture_size: tuple | None = _range((0.3, 3.0), "> 0 m", lambda v: v > 0)
    strata: tuple | None = _range((0.0, 0.3), "in [0, 1)", lambda v: 0 <= v < 1)
    strata_period: tuple | None = _range((0.2, 1.5), "> 0 m", lambda v: v > 0)
    strata_phase: tuple | None = _range((0.0, 2 * math.pi), "finite rad", math.isfinite)
    wet: tuple | None = _range((0.0, 0.5), "in [0, 1]", lambda v: 0 <= v <= 1)
    wet_size: tuple | None = _range((1.0, 5.0), "> 0 m", lambda v: v > 0)
    wet_offset: tuple | None = _range((0.0, 100.0), "finite m", math.isfinite)
    dust: tuple | None = _range((0.0, 0.15), ">= 0 1/m", lambda v: v >= 0)
    airlight: tuple | None = _range((0.0, 0.003), "in [0, 1]", lambda v: 0 <= v <= 1)
    exposure: tuple | None = _range((0.25, 1.0), "> 0", lambda v: v > 0)
    gamma: tuple | None = _range((1.8, 2.6), "> 0", lambda v: v > 0)
    white_balance: tuple | None = _range((0.85, 1.15), "> 0", lambda v: v > 0)
    shot_noise: tuple | None = _range((0.0, 0.03), ">= 0", lambda v: v >= 0)
    read_noise: tuple | None = _range((0.0, 0.012), ">= 0", lambda v: v >= 0)
    blur: tuple | None = _range((0.0, 6.0), ">= 0 px", lambda v: v >= 0)
    resolution: tuple | None = _range((1.0, 2.0), ">= 1", lambda v: v >= 1)
    fov_scale: tuple | None = _range((0.9, 1.1), "> 0", lambda v: v > 0)
    pitch: tuple | None = _range((-5 * _DEG, 5 * _DEG), "in [-pi/2, pi/2] rad",
                                 lambda v: abs(v) <= math.pi / 2)
    roll: tuple | None = _range((-5 * _DEG, 5 * _DEG), "in [-pi/2, pi/2] rad",
                                lambda v: abs(v) <= math.pi / 2)

    def __post_init__(self):
        for field in dataclasses.fields(self):
            value = getattr(self, field.name)
            if value is None:
                continue
            where = f"Randomisation.{field.name}"
            if (not isinstance(value, (tuple, list)) or len(value) != 2
                    or not all(isinstance(v, numbers.Real) and not isinstance(v, bool)
                               and math.isfinite(v) for v in value)):
                raise ValueError(f"{where}: expected None or (lo, hi) finite numbers, "
                                 f"got {value!r}")
            lo, hi = float(value[0]), float(value[1])
            if lo > hi:
                raise ValueError(f"{where}: lo {lo} > hi {hi}")
            if not (field.metadata["test"](lo) and field.metadata["test"](hi)):
                raise ValueError(f"{where}: range ({lo}, {hi}) must be "
                                 f"{field.metadata['words']}")
            object.__setattr__(self, field.name, (lo, hi))

    @classmethod
    def none(cls) -> Randomisation:
        """No randomisation: every frame is the base camera's."""
        return cls(**{f.name: None for f in dataclasses.fields(cls)})


_NAMES = tuple(f.name for f in dataclasses.fields(Randomisation))
_CAMERA = tuple(n for n in _NAMES if n in {f.name for f in dataclasses.fields(CameraParams)})
_SHAPES = {"white_balance": (3,), "wet_offset": (3,)}  # drawn per channel / per axis


@pytree_dataclass
class Draw:
    """One frame's drawn values; None: that effect is off.

    camera: `CameraParams` with the drawn lights, walls, medium and sensor (static
    width, height, fov of the base); fov: horizontal FoV (rad); pitch, roll (rad, see
    `tilt`); white_balance (3,) gains; blur (px); resolution (factor >= 1).
    """

    camera: CameraParams
    fov: jax.Array | None
    pitch: jax.Array | None
    roll: jax.Array | None
    white_balance: jax.Array | None
    blur: jax.Array | None
    resolution: jax.Array | None


def draw(ranges: Randomisation, key, base: CameraParams) -> Draw:
    """The values of one frame, uniform in `ranges`, from `key`, around camera `base`."""
    if not isinstance(ranges, Randomisation):
        raise ValueError(f"ranges must be a Randomisation, got {type(ranges).__name__}")
    if ranges.fov_scale is not None and base.fov * ranges.fov_scale[1] >= math.pi:
        raise ValueError(f"Randomisation.fov_scale: {ranges.fov_scale[1]} x fov "
                         f"{base.fov} reaches pi")
    values = {}
    for name, k in zip(_NAMES, jax.random.split(key, len(_NAMES)), strict=True):
        span = getattr(ranges, name)
        if span is not None:
            lo, hi = span
            values[name] = lo + (hi - lo) * jax.random.uniform(k, _SHAPES.get(name, ()))
    scale = values.get("fov_scale")
    return Draw(camera=base.replace(**{n: values[n] for n in _CAMERA if n in values}),
                fov=None if scale is None else base.fov * scale,
                pitch=values.get("pitch"), roll=values.get("roll"),
                white_balance=values.get("white_balance"), blur=values.get("blur"),
                resolution=values.get("resolution"))


def _qmul(a, b):
    """Hamilton product of (w, x, y, z) quaternions."""
    aw, av, bw, bv = a[0], a[1:], b[0], b[1:]
    return jnp.concatenate([jnp.array([aw * bw - av @ bv]),
                            aw * bv + bw * av + jnp.cross(av, bv)])


def tilt(qpos, pitch=None, roll=None):
    """qpos (7+,) with its attitude turned by `pitch` (rad) about body y (positive nose
    down), then `roll` (rad) about the new body x (positive left side up); position and
    any further entries unchanged. None: no turn about that axis."""
    quat = qpos[3:7]
    for angle, axis in ((pitch, 2), (roll, 1)):  # index of y, x in (w, x, y, z)
        if angle is not None:
            half = jnp.asarray(angle, jnp.float32) / 2
            quat = _qmul(quat, jnp.zeros(4).at[0].set(jnp.cos(half)).at[axis].set(
                jnp.sin(half)))
    return qpos.at[3:7].set(quat)


def _overlap(lo, hi, a, b):
    """(I, J) lengths of [a_i, b_i] inside [lo_j, hi_j]."""
    return jnp.maximum(jnp.minimum(hi[None, :], b[:, None])
                       - jnp.maximum(lo[None, :], a[:, None]), 0.0)


def motion_blur(image, length):
    """`image` (H, W, C) float smeared horizontally over `length` px (may be traced): the
    mean over a box of that length centred on each pixel, pixels integrated exactly and
    the border pixels continued outwards, so a flat image stays flat. <= 1 px: unchanged."""
    w = image.shape[1]
    span = jnp.maximum(jnp.asarray(length, jnp.float32), 1.0)
    j = jnp.arange(w, dtype=jnp.float32)
    lo = j.at[0].set(-jnp.inf)  # pixel j covers [j, j + 1]; the ends reach outwards
    hi = (j + 1).at[-1].set(jnp.inf)
    weights = _overlap(lo, hi, j + 0.5 - span / 2, j + 0.5 + span / 2) / span
    return jnp.einsum("ij,hjc->hic", weights, image, precision=EXACT)


def _resampling(n: int, factor):
    """(n, n): area-average n px down to n / factor, then linear back up to n px."""
    s = jnp.maximum(jnp.asarray(factor, jnp.float32), 1.0)
    k = jnp.arange(n, dtype=jnp.float32)  # coarse pixels; only the first ceil(n/s) used
    start, end = k * s, jnp.minimum((k + 1) * s, n)
    down = _overlap(k, k + 1, start, end) / jnp.maximum(end - start, 1e-6)[:, None]
    # output pixel centres in coarse pixels, clamped to the coarse centres (edge = nearest)
    u = jnp.clip((k + 0.5) / s - 0.5, 0.0, jnp.ceil(n / s) - 1)
    up = jnp.maximum(1.0 - jnp.abs(u[:, None] - k[None, :]), 0.0)
    return jnp.matmul(up, down, precision=EXACT)


def reduce_resolution(image, factor):
    """`image` (H, W, C) float with the detail of a camera of 1/`factor` (>= 1, may be
    traced) the pixels per axis, at the same shape. factor 1: unchanged."""
    h, w = image.shape[:2]
    rows = jnp.einsum("ij,jwc->iwc", _resampling(h, factor), image, precision=EXACT)
    return jnp.einsum("ij,hjc->hic", _resampling(w, factor), rows, precision=EXACT)


def render_drawn(scene, d: Draw, qpos, key):
    """The frame of draw `d` from MAV pose `qpos` with sensor noise from `key`: image
    (H, W, 3) uint8, depth (H, W) float32 (m, inf: no hit), qpos_used (the tilted pose),
    fov_used (rad, float32). Pure, unbatched: vmap over draws, poses and keys."""
    qpos = tilt(qpos, d.pitch, d.roll)
    linear, depth = render_scene_linear(scene, d.camera, qpos, d.fov)
    if d.white_balance is not None:
        linear = linear * d.white_balance
    if d.blur is not None:
        linear = motion_blur(linear, d.blur)
    if d.resolution is not None:
        linear = reduce_resolution(linear, d.resolution)
    fov = jnp.float32(d.camera.fov) if d.fov is None else d.fov
    return expose(d.camera, linear, key), depth, qpos, fov


def render_randomised(scene, base: CameraParams, ranges: Randomisation, qpos, key):
    """A randomised frame of a `sim.rays.Scene` from MAV pose `qpos`: (image (H, W, 3)
    uint8, depth (H, W) float32, qpos_used (7+,), fov_used (rad)). `key` is split into
    (draw, sensor): the draw is `draw(ranges, k_draw, base)`, the sensor noise that of
    `sim.camera.render_scene(..., k_sensor)`."""
    k_draw, k_sensor = jax.random.split(key)
    return render_drawn(scene, draw(ranges, k_draw, base), qpos, k_sensor)
