"""Tunnel families: distributions over the tunnel generator's and the sensors' parameters.

A `Family` gives every parameter it varies a closed range [lo, hi] (a single number pins
it); `draw(family, seed)` picks one tunnel and one set of sensor nuisances from it,
deterministically. Gains tuned on the family's train seeds are judged on its held-out
seeds: tunnels never modelled (DESIGN.md, habit 14).

Range keys, SI units:
  - tunnel (`TunnelSpec` fields): width, height, length, segment_length, s_amplitude,
    s_wavelength (m); inclination (rad); clutter (count, drawn as an integer);
    albedo_variation (0..1). A key the family leaves out takes `TunnelSpec`'s default.
  - `curvature` (1/m), INSTEAD of s_amplitude: the peak curvature s_amplitude * k^2 of the
    centreline y = s_amplitude * sin(k x), k = 2 pi / s_wavelength; s_amplitude is derived
    once s_wavelength is drawn. Both ranges are magnitudes (>= 0): the sign is `mirror`'s.
  - sensors (`SENSOR_FIELDS`): dust (1/m), led_power (W per bar), exposure (gain),
    read_noise, shot_noise (fraction of full scale) of `CameraParams`; lidar_noise
    (fraction of range) and lidar_dropout (probability) are `LidarSensor.noise`, `.dropout`.

Mirror: `Family.mirror` (default 0.5) is the chance that a draw is the mirror image of
the tunnel its ranges give (`sim.tunnel.mirrored`: s_amplitude negated, every bend the
other way). Real tunnels turn either way first; when every draw bent right first, 66% of
held-out `mixed` frames saw the tunnel go right, and a CNN learnt that as a prior.
The coin is drawn after every range, so the other values of a seed do not depend on it.

Bends: `TunnelSpec` refuses curvature * (width / 2 + 0.2 m) >= 0.8 (the outer wall boxes
would open). A draw clips its curvature (and so its s_amplitude) to at most
`BEND_MARGIN` = 0.9 of that bound for the width it drew, so every draw builds; a family
whose lowest curvature or amplitude cannot fit its widest tunnel is refused instead, so
the clip never takes a draw below its range.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
import re
import zlib
from pathlib import Path

import numpy as np

from jaxheading.runtime import jsonio
from jaxheading.sim.tunnel import (
    CLUTTER_LENGTH,
    LIMITS,
    MIRROR_CHANCE,
    TunnelSpec,
    mirrored,
    random_tunnel,
    read_json_object,
)

__all__ = ["Family", "Draw", "draw", "seeds", "FAMILIES", "fixed_family", "load_family",
           "is_family", "parse_member", "random_family", "family_from_dict",
           "family_to_dict", "curvature_of", "TUNNEL_KEYS", "SENSOR_FIELDS", "BEND_MARGIN"]

TUNNEL_KEYS = ("width", "height", "s_amplitude", "s_wavelength", "inclination", "clutter",
               "albedo_variation", "segment_length", "length")
# sensor key -> (sensor, field): "camera" is `sim.camera.CameraParams`, "lidar" `LidarSensor`
SENSOR_FIELDS = {
    "dust": ("camera", "dust"), "led_power": ("camera", "led_power"),
    "exposure": ("camera", "exposure"), "read_noise": ("camera", "read_noise"),
    "shot_noise": ("camera", "shot_noise"), "lidar_noise": ("lidar", "noise"),
    "lidar_dropout": ("lidar", "dropout"),
}
# what each sensor range must lie in: (test, words)
_SENSOR_RULES = {
    "dust": (lambda v: v >= 0, ">= 0 1/m"), "led_power": (lambda v: v > 0, "> 0 W"),
    "exposure": (lambda v: v > 0, "> 0"), "read_noise": (lambda v: v >= 0, ">= 0"),
    "shot_noise": (lambda v: v >= 0, ">= 0"), "lidar_noise": (lambda v: v >= 0, ">= 0"),
    "lidar_dropout": (lambda v: 0 <= v < 1, "in [0, 1)"),
}
_KNOWN = sorted((*TUNNEL_KEYS, "curvature", *SENSOR_FIELDS))
_BEND = 0.8  # TunnelSpec's bound on curvature * (width / 2 + wall thickness)
_WALL = 0.2  # m, the wall thickness in that bound
BEND_MARGIN = 0.9  # draws keep curvature * (width / 2 + 0.2) <= 0.9 * 0.8
_TRAIN, _HELDOUT = (0, 1_000_000), (1_000_000, 2_000_000)
# A base tunnel against which one key's endpoints are checked: straight (amplitude 0) or
# all but straight (a 1000 km wavelength), so only the key's own limits can fail.
_SAFE = dict(length=30.0, width=3.5, height=3.0, s_amplitude=0.0, s_wavelength=1e6,
             segment_length=1.0)


def curvature_of(spec: TunnelSpec) -> float:
    """Peak curvature (1/m) of the centreline: |s_amplitude| * (2 pi / s_wavelength)^2."""
    return abs(spec.s_amplitude) * (2 * math.pi / spec.s_wavelength) ** 2


def _max_curvature(width: float) -> float:
    """Largest curvature (1/m) a draw of this width (m) keeps, BEND_MARGIN of the bound."""
    return BEND_MARGIN * _BEND / (width / 2 + _WALL)


@dataclasses.dataclass(frozen=True)
class Family:
    """A named distribution of tunnels and sensor nuisances (see the module docstring).

    ranges: key -> (lo, hi), closed, SI units; a single number v means (v, v).
    train_seeds, heldout_seeds: half-open [a, b) seed ranges, disjoint.
    generator: "ranges" (draw every key from `ranges`), or "random": member SEED is
    `sim.tunnel.random_tunnel(SEED)` (`random:A-B`; `ranges` and `mirror` unused: it
    mirrors half its tunnels itself).
    mirror: probability in [0, 1] that a draw is mirrored (module docstring).
    Invalid families raise a one-line ValueError starting `bad tunnel family`.
    """

    name: str
    ranges: dict[str, tuple[float, float]]
    train_seeds: tuple[int, int] = _TRAIN
    heldout_seeds: tuple[int, int] = _HELDOUT
    generator: str = "ranges"
    mirror: float = MIRROR_CHANCE

    def __post_init__(self):
        if self.generator not in ("ranges", "random"):
            raise ValueError(f"bad tunnel family: generator must be 'ranges' or 'random', "
                             f"got {self.generator!r}")
        if self.generator == "random" and self.ranges:  # they would be dropped unread
            raise ValueError("bad tunnel family: generator 'random' draws random:SEED and "
                             "takes no ranges; give generator 'ranges' to use them")
        if not isinstance(self.name, str) or not self.name:
            raise ValueError(f"bad tunnel family: name must be a non-empty string, "
                             f"got {self.name!r}")
        if not isinstance(self.ranges, dict):
            raise _bad(self.name, f"ranges must be an object of key -> [min, max], "
                                  f"got {type(self.ranges).__name__}")
        ranges, problems = {}, []
        if not (_number(self.mirror) and 0 <= self.mirror <= 1):
            problems.append(f"mirror must be a probability in [0, 1], got {self.mirror!r}")
        for key in sorted(self.ranges, key=str):
            lo_hi = _range(key, self.ranges[key], problems)
            if lo_hi is not None:
                ranges[key] = lo_hi
        object.__setattr__(self, "ranges", ranges)
        if not problems:
            problems += _joint_problems(ranges)
        for split in ("train_seeds", "heldout_seeds"):
            pair = _seed_range(split, getattr(self, split), problems)
            object.__setattr__(self, split, pair)
        (a, b), (c, d) = self.train_seeds, self.heldout_seeds
        if a < b and c < d and max(a, c) < min(b, d):
            problems.append(f"train_seeds [{a}, {b}) and heldout_seeds [{c}, {d}) overlap")
        if problems:
            raise _bad(self.name, "; ".join(problems))


@dataclasses.dataclass(frozen=True)
class Draw:
    """One member of a family: the tunnel (its seed = the draw's) and the sensor values."""

    spec: TunnelSpec
    sensors: dict[str, float]


def _bad(name: str, problem: str) -> ValueError:
    return ValueError(f"bad tunnel family {name!r}: {problem}".replace("\n", " "))


def _number(value) -> bool:
    return isinstance(value, numbers.Real) and not isinstance(value, bool)


def _range(key, value, problems):
    """(lo, hi) as floats, or None after appending the problem (which names the key)."""
    if key not in _KNOWN:
        problems.append(f"unknown key {key!r}; known: {_KNOWN}")
        return None
    pair = (value, value) if _number(value) else value
    if not (isinstance(pair, (list, tuple)) and len(pair) == 2 and all(map(_number, pair))):
        problems.append(f"{key} must be a number or [min, max] of numbers, got {value!r}")
        return None
    try:
        lo, hi = float(pair[0]), float(pair[1])
    except OverflowError:  # an integer past float's range
        lo = hi = math.inf
    if not (math.isfinite(lo) and math.isfinite(hi)):
        problems.append(f"{key} must be finite, got {value!r}")
    elif lo > hi:
        problems.append(f"{key} min {lo:g} > max {hi:g}")
    elif key == "clutter" and not (lo.is_integer() and hi.is_integer()):
        problems.append(f"clutter is a count: its range must be whole numbers, got {value!r}")
    elif key in _SENSOR_RULES and not all(_SENSOR_RULES[key][0](v) for v in (lo, hi)):
        problems.append(f"{key} range [{lo:g}, {hi:g}] must lie {_SENSOR_RULES[key][1]}")
    elif key in ("curvature", "s_amplitude") and lo < 0:
        problems.append(f"{key} range [{lo:g}, {hi:g}] must lie >= 0 (a magnitude: "
                        f"`mirror` gives the sign)")
    elif key in TUNNEL_KEYS and (why := _outside_limits(key, lo, hi)):
        problems.append(f"{key} range [{lo:g}, {hi:g}] is outside the generator's limits: "
                        f"{why}")
    else:
        return lo, hi
    return None


def _outside_limits(key, lo, hi) -> str | None:
    """TunnelSpec's own complaint about either endpoint of a tunnel key, or None."""
    for v in (lo, hi):
        try:
            TunnelSpec(**{**_SAFE, key: int(v) if key == "clutter" else v})
        except ValueError as err:
            return str(err).removeprefix("bad tunnel: ")
    return None


def _joint_problems(ranges) -> list[str]:
    """Limits that tie keys together: segment count, and bends at the widest tunnel."""
    default = TunnelSpec()
    get = lambda k: ranges.get(k, (getattr(default, k),) * 2)
    problems = []
    if "curvature" in ranges and "s_amplitude" in ranges:
        problems.append("curvature replaces s_amplitude: give one of them, not both")
        return problems
    (_, length), (segment, _) = get("length"), get("segment_length")
    if length / segment > LIMITS["segments"]:
        problems.append(f"length up to {length:g} m in segment_length {segment:g} m segments "
                        f"is more than {LIMITS['segments']} wall segments")
    if get("clutter")[1] and get("length")[0] < CLUTTER_LENGTH:
        problems.append(f"clutter up to {get('clutter')[1]:g} needs every length >= "
                        f"{CLUTTER_LENGTH:g} m, got lengths from {get('length')[0]:g} m")
    if "curvature" in ranges and ranges["curvature"][1] > 0 and \
            get("s_wavelength")[1] / 4 > get("length")[0]:
        problems.append(f"curvature is the peak of the S at a quarter wavelength: "
                        f"s_wavelength up to {get('s_wavelength')[1]:g} m puts it past the "
                        f"shortest length {get('length')[0]:g} m")
    cap = _max_curvature(get("width")[1])
    if "curvature" in ranges:
        lowest, what = ranges["curvature"][0], f"curvature {ranges['curvature'][0]:g} 1/m"
    else:  # an amplitude drawn low with a wavelength drawn short bends the most
        lowest = get("s_amplitude")[0] * (2 * math.pi / get("s_wavelength")[0]) ** 2
        what = f"s_amplitude {get('s_amplitude')[0]:g} m at s_wavelength " \
               f"{get('s_wavelength')[0]:g} m"
    if lowest > cap:
        problems.append(f"{what} bends too sharply for width {get('width')[1]:g} m: peak "
                        f"curvature must be <= {cap:.4g} 1/m ({BEND_MARGIN} of the bend limit)")
    return problems


def _whole(value) -> bool:
    return (isinstance(value, numbers.Integral) and not isinstance(value, bool)) or (
        isinstance(value, float) and value.is_integer())


def _seed_range(split, value, problems):
    if not (isinstance(value, (list, tuple)) and len(value) == 2 and all(map(_whole, value))):
        problems.append(f"{split} must be [first, end) of two integers, got {value!r}")
        return (0, 0)
    a, b = int(value[0]), int(value[1])
    if not a < b:
        problems.append(f"{split} [{a}, {b}) is empty")
    elif a < 0 or b - 1 > LIMITS["seed"]:
        problems.append(f"{split} [{a}, {b}) must lie in [0, {LIMITS['seed']}]")
    return (a, b)


def draw(family: Family, seed: int) -> Draw:
    """The family's member number `seed` (an int in [0, 2**31 - 1]); same inputs, same Draw.

    Every key is drawn uniformly in its range in sorted key order from
    `np.random.default_rng([crc32(name), seed])`; clutter as an integer in [lo, hi].
    Curvature is then clipped to `BEND_MARGIN` of the bend bound at the drawn width.
    """
    if isinstance(seed, bool) or not isinstance(seed, numbers.Integral) or \
            not 0 <= seed <= LIMITS["seed"]:
        raise ValueError(f"seed must be an integer in [0, {LIMITS['seed']}], got {seed!r}")
    if family.generator == "random":
        return Draw(random_tunnel(int(seed)), {})
    rng = np.random.default_rng([zlib.crc32(family.name.encode()), int(seed)])
    values = {}
    for key, (lo, hi) in sorted(family.ranges.items()):
        values[key] = int(rng.integers(int(lo), int(hi) + 1)) if key == "clutter" \
            else float(rng.uniform(lo, hi))
    tunnel = {k: values[k] for k in TUNNEL_KEYS if k in values}
    width = tunnel.get("width", TunnelSpec.width)
    k2 = (2 * math.pi / tunnel.get("s_wavelength", TunnelSpec.s_wavelength)) ** 2
    curvature = values.get("curvature", tunnel.get("s_amplitude", TunnelSpec.s_amplitude) * k2)
    if curvature > _max_curvature(width) or "curvature" in values:
        tunnel["s_amplitude"] = min(curvature, _max_curvature(width)) / k2
    spec = TunnelSpec(**tunnel, seed=int(seed))
    if rng.random() < family.mirror:
        spec = mirrored(spec)
    return Draw(spec, {k: values[k] for k in sorted(SENSOR_FIELDS) if k in values})


def seeds(family: Family, split: str, n: int) -> list[int]:
    """The first `n` seeds of the family's "train" or "heldout" range."""
    if split not in ("train", "heldout"):
        raise ValueError(f"split must be 'train' or 'heldout', got {split!r}")
    a, b = getattr(family, f"{split}_seeds")
    if isinstance(n, bool) or not isinstance(n, numbers.Integral) or n < 0:
        raise ValueError(f"n must be an integer >= 0, got {n!r}")
    if n > b - a:
        raise ValueError(f"tunnel family {family.name!r}: {split} seeds [{a}, {b}) hold "
                         f"{b - a}, fewer than the {n} asked for")
    return list(range(a, a + n))


def fixed_family(spec: TunnelSpec, name: str = "fixed") -> Family:
    """A one-tunnel family: every tunnel key pinned to `spec` (its seed still varies)."""
    ranges = {k: getattr(spec, k) for k in TUNNEL_KEYS}
    ranges["s_amplitude"] = abs(spec.s_amplitude)  # the sign is the family's mirror
    return Family(name, ranges, mirror=float(spec.s_amplitude < 0))


_MIXED_SENSORS = dict(dust=(0.02, 0.12), led_power=(6.0, 14.0), exposure=(0.35, 0.7),
                      read_noise=(0.002, 0.008), lidar_noise=(0.005, 0.02),
                      lidar_dropout=(0.0, 0.05))
FAMILIES = {
    # around PRESETS["mjolkudd"] (3.5 x 3 x 30 m, wavelength 30 m, amplitude 1.5 m)
    "mjolkudd-like": Family("mjolkudd-like", dict(
        width=(3.0, 4.0), height=(2.8, 3.2), length=30.0, s_amplitude=(1.0, 2.0),
        s_wavelength=(25.0, 35.0), inclination=0.0, clutter=(0, 2),
        albedo_variation=(0.15, 0.25), segment_length=2.0, dust=(0.03, 0.08),
        led_power=(8.0, 12.0), exposure=(0.4, 0.6), read_noise=(0.003, 0.006),
        shot_noise=(0.008, 0.015), lidar_noise=(0.008, 0.015), lidar_dropout=(0.01, 0.03))),
    # around PRESETS["mine790"] (6 x 4 x 150 m, wavelength 150 m, amplitude 6 m), cut to
    # 60-100 m for short flights; amplitude / wavelength kept near the preset's 0.04
    "mine790-like": Family("mine790-like", dict(
        width=(5.0, 7.0), height=(3.5, 4.5), length=(60.0, 100.0), s_amplitude=(4.0, 8.0),
        s_wavelength=(100.0, 200.0), inclination=(-0.03, 0.03), clutter=(4, 12),
        albedo_variation=(0.2, 0.4), segment_length=2.0, dust=(0.05, 0.15),
        led_power=(8.0, 14.0), exposure=(0.4, 0.7), read_noise=(0.003, 0.008),
        shot_noise=(0.008, 0.02), lidar_noise=(0.008, 0.02), lidar_dropout=(0.01, 0.05))),
    # wide to tight bends; curvature clipped by the bend limit in the wider tunnels
    "mixed": Family("mixed", dict(
        width=(2.0, 6.0), height=(2.5, 4.5), length=30.0, s_wavelength=(12.0, 60.0),
        curvature=(0.0, 0.35), inclination=(-0.05, 0.05), clutter=(0, 6),
        albedo_variation=(0.1, 0.4), segment_length=1.0, **_MIXED_SENSORS)),
}


def family_to_dict(family: Family) -> dict:
    """A JSON-ready dict that `load_family` reads back as an equal Family."""
    return {"name": family.name, "ranges": {k: list(v) for k, v in family.ranges.items()},
            "train_seeds": list(family.train_seeds),
            "heldout_seeds": list(family.heldout_seeds), "generator": family.generator,
            "mirror": family.mirror}


def member_name(text: str, seed: int) -> str:
    """How to fly tunnel `seed` of the family `text` again (`fly --tunnel`): random:SEED for
    random:A-B, else FAMILY:SEED (a preset's name or a family file's path)."""
    if random_family(text) is not None:
        return f"random:{seed}"
    return f"{text}:{seed}"


def random_family(text: str) -> Family | None:
    """`random:A-B`: the seeded random tunnels A..B to train on, and the next B - A + 1
    seeds held out; None for any other text."""
    match = re.fullmatch(r"random:(\d+)-(\d+)", text, re.ASCII) if isinstance(text, str) else None
    if match is None:
        return None
    a, b = int(match[1]), int(match[2])
    if not a <= b or 2 * b - a + 1 > LIMITS["seed"]:
        raise ValueError(f"bad tunnel family {text!r}: use random:A-B with A <= B and "
                         f"2B - A + 1 <= {LIMITS['seed']} (the held-out seeds follow B)")
    return Family(text, {}, (a, b + 1), (b + 1, 2 * b - a + 2), generator="random")


def load_family(text: str) -> Family:
    """A preset name of `FAMILIES`, or the path of a .json file written like
    `family_to_dict` ("name" defaults to the file stem, the seeds to the presets')."""
    if isinstance(text, str) and text in FAMILIES:
        return FAMILIES[text]
    randoms = random_family(text)
    if randoms is not None:
        return randoms
    if not isinstance(text, str) or Path(text).suffix.lower() != ".json":
        raise ValueError(f"bad tunnel family {text!r}: use one of {sorted(FAMILIES)} or a "
                         f".json file")
    path = Path(text)
    return family_from_dict(read_json_object(path, "bad tunnel family file"), path.stem,
                            f"bad tunnel family file {text}")


def family_from_dict(data: dict, name: str, where: str = "bad tunnel family") -> Family:
    """The Family of a dict written like `family_to_dict` (a family file, or the family a
    report's provenance records); "name" defaults to `name`, the seeds to the presets'.
    ValueError starting `where` for unknown or missing keys, as Family for bad values."""
    known = ["generator", "heldout_seeds", "mirror", "name", "ranges", "train_seeds"]
    if not isinstance(data, dict):
        raise ValueError(f"{where}: must be an object with keys {known}")
    unknown = sorted(set(data) - set(known), key=str)
    if unknown:
        raise ValueError(f"{where}: unknown keys {unknown}; known: {known}"[:300])
    if "ranges" not in data:
        raise ValueError(f"{where}: it has no \"ranges\"")
    return Family(data.get("name", name), data["ranges"],
                  data.get("train_seeds", _TRAIN), data.get("heldout_seeds", _HELDOUT),
                  data.get("generator", "ranges"), data.get("mirror", Family.mirror))


def is_family(text: str) -> bool:
    """Whether `text` names a family (a preset of `FAMILIES`, or a .json file with
    "ranges"), not one tunnel (`sim.tunnel.parse_tunnel`'s presets, random:SEED, files)."""
    if not isinstance(text, str):
        return False
    if text in FAMILIES or re.fullmatch(r"random:\d+-\d+", text, re.ASCII):
        return True
    path = Path(text)
    if path.suffix.lower() != ".json" or not path.is_file():
        return False
    try:
        data = jsonio.loads(path.read_text(), constants=True)  # load_family names a NaN
    except (OSError, UnicodeDecodeError, ValueError):
        return False  # parse_tunnel gives the error
    return isinstance(data, dict) and "ranges" in data


def parse_member(text: str) -> Draw | None:
    """`FAMILY:SEED` (a preset family or a family .json file, and one of its seeds, as
    reports name the worst tunnels) as its Draw; None for any other text."""
    if not isinstance(text, str) or ":" not in text:
        return None
    name, seed = text.rsplit(":", 1)
    in_file = name.lower().endswith(".json")
    if name not in FAMILIES and not in_file:
        return None
    if not (seed.isascii() and seed.isdigit() and int(seed) <= LIMITS["seed"]):
        raise ValueError(f"bad tunnel {text!r}: use {name}:SEED with an integer seed in "
                         f"[0, 2**31 - 1]")
    return draw(load_family(name) if in_file else FAMILIES[name], int(seed))
