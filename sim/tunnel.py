"""Tunnels built with `mujoco.MjSpec`: an S-shaped centreline lined with static boxes.

A tunnel is described by `TunnelSpec` (the generator's parameters, also its JSON schema)
and built by `build_tunnel` into the world body of an `MjSpec`:

  - the centreline runs from s = 0 to s = length (arc length, m) along world +x, bending
    laterally as y(x) = s_amplitude * sin(2 pi x / s_wavelength) (one full period over the
    length is an S; a negative amplitude is the mirror image, its first bend the other way)
    and climbing at `inclination` (rad);
  - every `segment_length` metres, four boxes (left and right walls, floor, ceiling) line
    the segment, overlapping their neighbours so no ray slips through a bend;
  - a back wall closes the start; the far end is open (no return, as down a real tunnel);
  - optional clutter: pipes along the walls (capsules) and boxes on the floor by the walls;
  - every geom has a material (mjx.ray indexes materials and fails without one) and a
    per-geom albedo factor in its rgba (`albedo_variation`).

`TunnelMeta` holds the geometry as arrays for the metrics and the crash test: centreline
samples, tangents, half-widths, floor heights, and the clutter shapes.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
from pathlib import Path

import mujoco
import numpy as np

from jaxheading.pytree import is_finite, shown
from jaxheading.runtime import jsonio
from jaxheading.runtime.schema import RUN_LIMITS

__all__ = [
    "TunnelSpec", "TunnelMeta", "PRESETS", "parse_tunnel", "build_tunnel", "tunnel_meta",
    "MAV_RADIUS", "WALL_GROUP", "random_tunnel", "mirrored", "MIRROR_CHANCE",
    "LIMITS",
]

# chance that a generated tunnel is mirrored (first bend left): tunnels turn either way
MIRROR_CHANCE = 0.5
MAV_RADIUS = 0.3  # m: rotor tip circle of a 1.5 kg quadrotor; the crash clearance
WALL_GROUP = 1  # geom group of the tunnel's geoms (sensors cast against this group)
_THICKNESS = 0.2  # m, wall box thickness
_SAMPLE_STEP = 0.1  # m, centreline sample spacing in TunnelMeta
_MIN_HEIGHT = 1.0 + MAV_RADIUS + 0.2  # altitude 1 m plus the MAV must fit under the ceiling
# Upper bounds (README, "Failure behaviour"): rays are culled to the geoms near the MAV
# (`sim.rays`), but the scene arrays and the 0.1 m centreline samples grow with the tunnel.
LIMITS = {
    "length": 5000.0,  # m: a mine level; 2.9 h of flight at 0.5 m/s
    "width": 20.0,  # m, also the height: past 2x the lidar's 12 m range no wall is seen
    "height": 20.0,
    "segments": 5000,  # wall segments (4 boxes each); mine790 has 75
    "clutter": 200,  # pipes and crates; mine790 has 12
    "seed": RUN_LIMITS["seed"],  # one seed range for tunnels, flights and tuners
}

ROCK_RGBA = (0.55, 0.52, 0.48, 1.0)  # grey-brown mine rock
FLOOR_RGBA = (0.45, 0.42, 0.38, 1.0)
PIPE_RGBA = (0.35, 0.38, 0.40, 1.0)
CRATE_RGBA = (0.50, 0.40, 0.25, 1.0)


# clutter starts this far in (clear of the start) and so needs this long a tunnel: past
# 4.5 + 2 m its start is drawn in [4, length - 2], before that in [4, 4.5]
CLUTTER_START = 4.0
CLUTTER_LENGTH = CLUTTER_START + 2.5


@dataclasses.dataclass(frozen=True)
class TunnelSpec:
    """Generator parameters; SI units. This is also the schema of a `--tunnel FILE.json`.

    Fields: length, width, height (m); s_amplitude (m, signed: y = s_amplitude * sin(k x)
    with +y to the left: a positive amplitude's first bend turns right, seen from above,
    and a negative one's left), s_wavelength (m); inclination
    (rad, + climbs); clutter (count of pipes and crates); albedo_variation (0..1, relative
    spread of wall albedo); segment_length (m); seed (int, places the clutter and albedo).
    """

    length: float = 30.0
    width: float = 3.5
    height: float = 3.0
    s_amplitude: float = 1.5
    s_wavelength: float = 30.0
    inclination: float = 0.0
    clutter: int = 0
    albedo_variation: float = 0.2
    segment_length: float = 1.0
    seed: int = 0

    def __post_init__(self):
        problems = []
        for f in dataclasses.fields(self):
            value, whole = getattr(self, f.name), f.name in ("clutter", "seed")
            if isinstance(value, bool) or not isinstance(
                    value, numbers.Integral if whole else numbers.Real):
                problems.append(f"{f.name} must be {'an integer' if whole else 'a number'}, "
                                f"got {shown(value)}")
            elif not (whole or is_finite(value)):  # integers: the range checks below
                problems.append(f"{f.name} must be finite, got {shown(value)}")
        if problems:
            raise ValueError("bad tunnel: " + "; ".join(problems))
        if not 2.0 < self.length <= LIMITS["length"]:
            problems.append(f"length must be in (2, {LIMITS['length']:g}] m, got {self.length}")
        if not self.width > 2 * MAV_RADIUS + 0.2:
            problems.append(f"width {self.width} m leaves no room for the MAV "
                            f"(needs > {2 * MAV_RADIUS + 0.2:.1f} m)")
        elif self.width > LIMITS["width"]:
            problems.append(f"width must be at most {LIMITS['width']:g} m, got {self.width}")
        if not _MIN_HEIGHT < self.height <= LIMITS["height"]:
            problems.append(f"height must be in ({_MIN_HEIGHT:.1f}, {LIMITS['height']:g}] m to "
                            f"fly at 1 m, got {self.height}")
        if not self.s_wavelength >= 2 * self.segment_length:  # shorter waves alias
            problems.append(f"s_wavelength must be at least 2 segment lengths "
                            f"({2 * self.segment_length:g} m), got {self.s_wavelength}")
        if not abs(self.inclination) < 0.3:
            problems.append(f"inclination must be within +-0.3 rad, got {self.inclination}")
        if not 0 <= self.clutter <= LIMITS["clutter"]:
            problems.append(f"clutter must be in [0, {LIMITS['clutter']}], got "
                            f"{shown(self.clutter)}")
        elif self.clutter and not self.length >= CLUTTER_LENGTH:
            problems.append(f"clutter needs a tunnel of at least {CLUTTER_LENGTH:g} m (it "
                            f"starts {CLUTTER_START:g} m in), got {self.length} m")
        if not 0 <= self.albedo_variation < 1:
            problems.append(f"albedo_variation must be in [0, 1), got {self.albedo_variation}")
        if not 0.2 <= self.segment_length <= 5:
            problems.append(f"segment_length must be in [0.2, 5] m, got {self.segment_length}")
        elif self.length <= LIMITS["length"] and \
                self.length / self.segment_length > LIMITS["segments"]:
            problems.append(f"{self.length:g} m in {self.segment_length:g} m segments is more "
                            f"than {LIMITS['segments']} wall segments (raise segment_length)")
        if not 0 <= self.seed <= LIMITS["seed"]:
            problems.append(f"seed must be in [0, 2**31 - 1], got {shown(self.seed)}")
        if not problems:
            k = 2 * math.pi / self.s_wavelength
            curvature = abs(self.s_amplitude) * k * k
            if not curvature * (self.width / 2 + _THICKNESS) < 0.8:
                problems.append(
                    f"bends too sharp for a {self.width} m tunnel: radius "
                    f"{1 / curvature:.2f} m (raise s_wavelength or lower s_amplitude)")
        if problems:
            raise ValueError("bad tunnel: " + "; ".join(problems))

    @classmethod
    def from_dict(cls, data: dict) -> TunnelSpec:
        if not isinstance(data, dict):
            raise ValueError(f"bad tunnel: expected an object of generator parameters, got "
                             f"{type(data).__name__}")
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - names)
        if unknown:
            raise ValueError(f"bad tunnel: unknown keys {unknown}; known: {sorted(names)}")
        return cls(**{k: (int(v) if k in ("clutter", "seed") and isinstance(v, float)
                          and v.is_integer() else v) for k, v in data.items()})

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


PRESETS = {
    # Mjolkuddsberget: S-shaped, 3.5 m wide x 3 m high x 30 m (paper section 3.2).
    # 2 m wall boxes: the chords stray 3 cm from the 15 m bend radius, and half the geoms
    # of 1 m boxes halve the cost of every mjx.ray cast (the lidar loop's largest cost).
    "mjolkudd": TunnelSpec(length=30.0, width=3.5, height=3.0, s_amplitude=1.5,
                           s_wavelength=30.0, clutter=0, albedo_variation=0.2,
                           segment_length=2.0, seed=0),
    # The mine 790 m deep: S-shaped, 6 x 4 x 150 m with a small inclination.
    "mine790": TunnelSpec(length=150.0, width=6.0, height=4.0, s_amplitude=6.0,
                          s_wavelength=150.0, inclination=0.03, clutter=12,
                          albedo_variation=0.3, segment_length=2.0, seed=790),
    # A straight reference tunnel (tests, sanity checks).
    "straight": TunnelSpec(length=20.0, width=3.5, height=3.0, s_amplitude=0.0),
}


def random_tunnel(seed: int) -> TunnelSpec:
    """A seeded random tunnel for domain randomisation (`--tunnel random:SEED`)."""
    rng = np.random.default_rng(seed)
    width = float(rng.uniform(2.5, 6.0))
    wavelength = float(rng.uniform(20.0, 60.0))
    k = 2 * math.pi / wavelength
    max_amp = 0.5 / (k * k * (width / 2 + _THICKNESS))  # keep bends gentle
    spec = TunnelSpec(
        length=float(rng.uniform(20.0, 60.0)), width=width,
        height=float(rng.uniform(2.5, 4.5)),
        s_amplitude=float(rng.uniform(0.0, min(3.0, max_amp))), s_wavelength=wavelength,
        inclination=float(rng.uniform(-0.05, 0.05)), clutter=int(rng.integers(0, 8)),
        albedo_variation=float(rng.uniform(0.1, 0.4)), segment_length=1.0, seed=int(seed),
    )
    # drawn last, so the other values stay those of the seed: half the tunnels bend left first
    return mirrored(spec) if rng.random() < MIRROR_CHANCE else spec


def mirrored(spec: TunnelSpec) -> TunnelSpec:
    """The tunnel's mirror image across its start axis: every bend turns the other way."""
    return dataclasses.replace(spec, s_amplitude=-spec.s_amplitude)


def read_json_object(path: Path, where: str, of: str = "") -> dict:
    """The JSON object in `path`; a ValueError naming `where` and the file otherwise."""
    if not path.exists():
        raise ValueError(f"{where} {path} does not exist")
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as err:
        raise ValueError(f"{where} {path}: cannot read it ({err})") from None
    try:
        data = jsonio.loads(text, constants=True)  # the fields' checks refuse NaN, inf
    except ValueError as err:  # bad JSON, a duplicate key, too deep
        raise ValueError(f"{where} {path}: invalid JSON ({err})"[:300]) from None
    if not isinstance(data, dict):
        raise ValueError(f"{where} {path}: expected a JSON object{of}, got a "
                         f"{type(data).__name__}")
    return data


def parse_tunnel(text: str) -> TunnelSpec:
    """A preset name, `random:SEED`, or the path of a JSON file of `TunnelSpec` fields."""
    if text in PRESETS:
        return PRESETS[text]
    if not isinstance(text, str):
        raise ValueError(f"tunnel must be a name, random:SEED or a .json path, got {text!r}")
    if text.startswith("random:"):
        seed = text.split(":", 1)[1]
        if not (seed.isascii() and seed.isdigit() and int(seed) <= LIMITS["seed"]):
            raise ValueError(f"bad tunnel {text!r}: use random:SEED with an integer seed in "
                             f"[0, 2**31 - 1]")
        return random_tunnel(int(seed))
    path = Path(text)
    if path.suffix.lower() == ".json":
        return TunnelSpec.from_dict(read_json_object(path, "tunnel file",
                                                     " of generator parameters"))
    raise ValueError(f"unknown tunnel {text!r}: use one of {sorted(PRESETS)}, random:SEED, "
                     "or a .json file of generator parameters")


@dataclasses.dataclass(frozen=True)
class TunnelMeta:
    """Tunnel geometry as arrays (NumPy float32), sampled every 0.1 m of arc length.

    centre (N, 3): floor-centre points; tangent (N, 3): unit direction; normal (N, 3): unit
    lateral (left) direction; half_width (N,); floor_z (N,); s (N,) arc length; height;
    clutter capsules (P, 2, 3) end points with radii (P,); clutter boxes centres (Q, 3),
    rotations (Q, 3, 3) and half sizes (Q, 3).
    """

    spec: TunnelSpec
    s: np.ndarray
    centre: np.ndarray
    tangent: np.ndarray
    normal: np.ndarray
    half_width: np.ndarray
    floor_z: np.ndarray
    height: float
    capsule_ends: np.ndarray
    capsule_radius: np.ndarray
    box_centre: np.ndarray
    box_rot: np.ndarray
    box_half: np.ndarray

    @property
    def length(self) -> float:
        return float(self.s[-1])


def _centreline(spec: TunnelSpec, s: np.ndarray):
    """Floor-centre points and unit tangents at arc lengths `s`."""
    x_dense = np.linspace(0.0, spec.length * 1.2, 20001)
    k = 2 * math.pi / spec.s_wavelength
    y_dense = spec.s_amplitude * np.sin(k * x_dense)
    ds = np.hypot(np.diff(x_dense), np.diff(y_dense))
    arc = np.concatenate([[0.0], np.cumsum(ds)]) / math.cos(spec.inclination)
    x = np.interp(s, arc, x_dense)
    y = spec.s_amplitude * np.sin(k * x)
    z = s * math.sin(spec.inclination)
    dy_dx = spec.s_amplitude * k * np.cos(k * x)
    horizontal = np.stack([np.ones_like(x), dy_dx], -1)
    horizontal /= np.linalg.norm(horizontal, axis=-1, keepdims=True)
    c, sn = math.cos(spec.inclination), math.sin(spec.inclination)
    tangent = np.concatenate([horizontal * c, np.full((len(s), 1), sn)], -1)
    return np.stack([x, y, z], -1), tangent


def _frame(tangent):
    """Rotation whose columns are the tunnel's along, left and up axes at a tangent."""
    along = tangent / np.linalg.norm(tangent)
    left = np.array([-along[1], along[0], 0.0])
    left /= np.linalg.norm(left)
    up = np.cross(along, left)
    return np.stack([along, left, up], -1)


def _quat(rot):
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.asarray(rot, np.float64).ravel())
    return q


def _clutter(spec: TunnelSpec, rng, centre_at, frame_at):
    """Seeded pipes (capsules along a wall) and crates (boxes on the floor by a wall)."""
    capsules, boxes = [], []
    for i in range(spec.clutter):
        s0 = float(rng.uniform(CLUTTER_START, max(CLUTTER_START + 0.5, spec.length - 2.0)))
        side = 1.0 if rng.random() < 0.5 else -1.0
        if i % 2 == 0:  # a pipe: 2-5 m long, 5-12 cm radius, against the wall
            radius = float(rng.uniform(0.05, 0.12))
            s1 = min(s0 + float(rng.uniform(2.0, 5.0)), spec.length)
            z = float(rng.uniform(0.3, spec.height - 0.3))
            ends = []
            for s_end in (s0, s1):
                rot = frame_at(s_end)
                offset = side * (spec.width / 2 - radius) * rot[:, 1] + z * rot[:, 2]
                ends.append(centre_at(s_end) + offset)
            capsules.append((np.array(ends), radius))
        else:  # a crate: 0.3-0.7 m, on the floor against the wall
            half = rng.uniform(0.15, 0.35, 3)
            half[1] = min(half[1], 0.25 * spec.width / 2)
            rot = frame_at(s0)
            pos = (centre_at(s0) + side * (spec.width / 2 - half[1]) * rot[:, 1]
                   + half[2] * rot[:, 2])
            boxes.append((pos, rot, half))
    return capsules, boxes


def build_tunnel(spec: TunnelSpec, mj: mujoco.MjSpec | None = None) -> mujoco.MjSpec:
    """Add the tunnel's static geoms (with materials) to `mj` (a new MjSpec if None)."""
    mj = mj or mujoco.MjSpec()
    mj.modelname = "tunnel"
    for name, rgba in (("rock", ROCK_RGBA), ("floor", FLOOR_RGBA), ("pipe", PIPE_RGBA),
                       ("crate", CRATE_RGBA)):
        material = mj.add_material(name=name)
        material.rgba = list(rgba)
    rng = np.random.default_rng(spec.seed)
    n_seg = max(1, int(math.ceil(spec.length / spec.segment_length)))
    edges = np.linspace(0.0, spec.length, n_seg + 1)
    mids = 0.5 * (edges[:-1] + edges[1:])
    centres, tangents = _centreline(spec, np.concatenate([[0.0], mids, [spec.length]]))
    w, h, t = spec.width, spec.height, _THICKNESS
    heading = np.unwrap(np.arctan2(tangents[:, 1], tangents[:, 0]))
    bend = np.abs(np.diff(heading)).max() if len(heading) > 1 else 0.0
    # Extend each box so the outer side of a bend stays closed: (w/2 + t) * dphi / 2.
    overlap = 0.05 + 0.5 * (w / 2 + t) * bend
    seg_half = spec.segment_length / 2 + overlap
    world = mj.worldbody

    def add_box(name, pos, rot, half, material):
        albedo = 1.0 + spec.albedo_variation * float(rng.uniform(-1.0, 1.0))
        world.add_geom(name=name, type=mujoco.mjtGeom.mjGEOM_BOX, pos=pos, quat=_quat(rot),
                       size=half, material=material, rgba=[albedo, albedo, albedo, 1.0],
                       contype=0, conaffinity=0, group=WALL_GROUP)

    for i in range(n_seg):
        c, rot = centres[i + 1], _frame(tangents[i + 1])
        left, up = rot[:, 1], rot[:, 2]
        side_half = [seg_half, t / 2, h / 2 + t]
        add_box(f"wall_l{i}", c + (w / 2 + t / 2) * left + (h / 2) * up, rot, side_half, "rock")
        add_box(f"wall_r{i}", c - (w / 2 + t / 2) * left + (h / 2) * up, rot, side_half, "rock")
        add_box(f"floor{i}", c - (t / 2) * up, rot, [seg_half, w / 2 + t, t / 2], "floor")
        add_box(f"ceiling{i}", c + (h + t / 2) * up, rot, [seg_half, w / 2 + t, t / 2], "rock")
    rot0 = _frame(tangents[0])
    add_box("back_wall", centres[0] - (t / 2) * rot0[:, 0] + (h / 2) * rot0[:, 2], rot0,
            [t / 2, w / 2 + t, h / 2 + t], "rock")

    def centre_at(s):
        return _centreline(spec, np.array([s]))[0][0]

    def frame_at(s):
        return _frame(_centreline(spec, np.array([s]))[1][0])

    capsules, boxes = _clutter(spec, rng, centre_at, frame_at)
    for i, (ends, radius) in enumerate(capsules):
        world.add_geom(name=f"pipe{i}", type=mujoco.mjtGeom.mjGEOM_CAPSULE,
                       fromto=np.concatenate(ends), size=[radius, 0, 0], material="pipe",
                       contype=0, conaffinity=0, group=WALL_GROUP)
    for i, (pos, rot, half) in enumerate(boxes):
        world.add_geom(name=f"crate{i}", type=mujoco.mjtGeom.mjGEOM_BOX, pos=pos,
                       quat=_quat(rot), size=half, material="crate", contype=0,
                       conaffinity=0, group=WALL_GROUP)
    return mj


def tunnel_meta(spec: TunnelSpec) -> TunnelMeta:
    """The tunnel's geometry as arrays (see `TunnelMeta`); same seed, same clutter."""
    s = np.arange(0.0, spec.length + 1e-9, _SAMPLE_STEP)
    centre, tangent = _centreline(spec, s)
    normal = np.stack([-tangent[:, 1], tangent[:, 0], np.zeros(len(s))], -1)
    normal /= np.linalg.norm(normal, axis=-1, keepdims=True)
    mj = build_tunnel(spec)
    caps, boxes = [], []
    for g in mj.geoms:
        if g.name.startswith("pipe"):
            caps.append((np.asarray(g.fromto).reshape(2, 3), float(g.size[0])))
        elif g.name.startswith("crate"):
            rot = np.zeros(9)
            mujoco.mju_quat2Mat(rot, np.asarray(g.quat, np.float64))
            boxes.append((np.asarray(g.pos), rot.reshape(3, 3), np.asarray(g.size)))
    f32 = lambda a: np.asarray(a, np.float32)
    return TunnelMeta(
        spec=spec, s=f32(s), centre=f32(centre), tangent=f32(tangent), normal=f32(normal),
        half_width=f32(np.full(len(s), spec.width / 2)), floor_z=f32(centre[:, 2]),
        height=float(spec.height),
        capsule_ends=f32([c[0] for c in caps]).reshape(-1, 2, 3),
        capsule_radius=f32([c[1] for c in caps]).reshape(-1),
        box_centre=f32([b[0] for b in boxes]).reshape(-1, 3),
        box_rot=f32([b[1] for b in boxes]).reshape(-1, 3, 3),
        box_half=f32([b[2] for b in boxes]).reshape(-1, 3),
    )
