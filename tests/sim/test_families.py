"""Tunnel families: deterministic draws, valid tunnels inside the ranges, strict files."""

import dataclasses
import json
import math
import re
import zlib

import numpy as np
import pytest

from jaxheading.sim import families as fam
from jaxheading.sim.camera import CameraParams
from jaxheading.sim.lidar import LidarSensor
from jaxheading.sim.tunnel import LIMITS, MAV_RADIUS, PRESETS, TunnelSpec, build_tunnel

_GEOMETRY = [f.name for f in dataclasses.fields(TunnelSpec) if f.name != "seed"]


def _bend(spec: TunnelSpec) -> float:
    """curvature * (width / 2 + wall thickness): TunnelSpec refuses >= 0.8."""
    return fam.curvature_of(spec) * (spec.width / 2 + 0.2)


def test_same_family_and_seed_give_the_same_draw():
    for family in fam.FAMILIES.values():
        assert fam.draw(family, 123) == fam.draw(family, 123)
        # a family rebuilt from its dict draws the same: nothing hangs on object identity
        again = fam.Family(**fam.family_to_dict(family))
        assert fam.draw(again, 123) == fam.draw(family, 123)


def test_different_seeds_and_names_give_different_draws():
    mixed = fam.FAMILIES["mixed"]
    a, b = fam.draw(mixed, 0), fam.draw(mixed, 1)
    assert a.spec.seed == 0 and b.spec.seed == 1
    assert a.spec.width != b.spec.width and a.sensors["dust"] != b.sensors["dust"]
    renamed = dataclasses.replace(mixed, name="mixed2")
    assert fam.draw(renamed, 0).spec.width != a.spec.width  # the name mixes into the rng


def test_draws_are_pinned_to_the_stable_rng_mix():
    # crc32 of the name, not Python's salted hash(): the same numbers in every process
    family = fam.Family("pin", {"width": (2.0, 6.0), "dust": (0.0, 1.0)})
    rng = np.random.default_rng([zlib.crc32(b"pin"), 7])
    dust, width = rng.uniform(0.0, 1.0), rng.uniform(2.0, 6.0)  # sorted key order
    d = fam.draw(family, 7)
    assert d.sensors == {"dust": dust} and d.spec.width == width


@pytest.mark.parametrize("name", sorted(fam.FAMILIES))
def test_every_draw_is_a_valid_tunnel_inside_the_ranges(name):
    family = fam.FAMILIES[name]
    clipped = 0
    for seed in range(200):
        d = fam.draw(family, seed)
        spec = TunnelSpec(**d.spec.to_dict())  # re-validated from scratch
        assert spec.seed == seed
        for key, (lo, hi) in family.ranges.items():
            if key == "s_amplitude":  # a magnitude; the sign is the mirror's
                assert lo <= abs(spec.s_amplitude) <= hi, (key, seed)
            elif key in fam.TUNNEL_KEYS:
                assert lo <= getattr(spec, key) <= hi, (key, seed)
            elif key == "curvature":
                assert fam.curvature_of(spec) <= hi * (1 + 1e-12), seed
            else:
                assert lo <= d.sensors[key] <= hi, (key, seed)
        if "clutter" in family.ranges:
            assert isinstance(spec.clutter, int)
        assert set(d.sensors) == set(family.ranges) & set(fam.SENSOR_FIELDS)
        assert _bend(spec) <= fam.BEND_MARGIN * 0.8 * (1 + 1e-12), seed
        assert spec.length / spec.segment_length <= LIMITS["segments"]
        clipped += math.isclose(_bend(spec), fam.BEND_MARGIN * 0.8, rel_tol=1e-9)
    if name == "mixed":  # wide tunnels do meet the clip; the bound is not vacuous
        assert 10 < clipped < 190
    else:
        assert clipped == 0


def test_mixed_draws_cover_its_ranges():
    draws = [fam.draw(fam.FAMILIES["mixed"], s) for s in range(200)]
    widths = [d.spec.width for d in draws]
    assert min(widths) < 2.3 and max(widths) > 5.7
    assert {d.spec.clutter for d in draws} == set(range(7))  # integers, both ends included
    assert max(fam.curvature_of(d.spec) for d in draws) > 0.3  # tight bends in narrow ones


def test_a_draw_builds():
    d = fam.draw(fam.FAMILIES["mixed"], 5)
    model = build_tunnel(d.spec).compile()
    assert model.ngeom == 4 * 30 + 1 + d.spec.clutter


def test_presets_match_the_brief():
    mj, mine, mixed = (fam.FAMILIES[k].ranges for k in ("mjolkudd-like", "mine790-like", "mixed"))
    assert mj["width"] == (3.0, 4.0) and mj["s_amplitude"] == (1.0, 2.0)
    assert mj["s_wavelength"] == (25.0, 35.0) and mj["length"] == (30.0, 30.0)
    assert mj["segment_length"] == (2.0, 2.0) and mj["clutter"] == (0.0, 2.0)
    assert mine["length"] == (60.0, 100.0) and mine["s_wavelength"] == (100.0, 200.0)
    assert mine["clutter"] == (4.0, 12.0) and mine["inclination"] == (-0.03, 0.03)
    assert mixed["curvature"] == (0.0, 0.35) and mixed["width"] == (2.0, 6.0)
    assert "s_amplitude" not in mixed and mixed["lidar_dropout"] == (0.0, 0.05)
    assert 2 * MAV_RADIUS + 0.2 < mixed["width"][0]


def test_sensor_keys_name_real_sensor_fields():
    owners = {"camera": CameraParams, "lidar": LidarSensor}
    for key, (sensor, field) in fam.SENSOR_FIELDS.items():
        names = {f.name for f in dataclasses.fields(owners[sensor])}
        assert field in names, key


@pytest.mark.parametrize("name", sorted(fam.FAMILIES))
def test_train_and_heldout_seeds_are_disjoint(name):
    family = fam.FAMILIES[name]
    (a, b), (c, d) = family.train_seeds, family.heldout_seeds
    assert a < b and c < d and (b <= c or d <= a)
    train, held = fam.seeds(family, "train", 1000), fam.seeds(family, "heldout", 1000)
    assert train[:3] == [a, a + 1, a + 2] and held[0] == c
    assert not set(train) & set(held)


def test_seeds_errors():
    small = fam.Family("small", {"width": 3.0}, train_seeds=(0, 5), heldout_seeds=(5, 8))
    assert fam.seeds(small, "heldout", 3) == [5, 6, 7]
    with pytest.raises(ValueError, match=r"heldout seeds \[5, 8\) hold 3, fewer than the 4"):
        fam.seeds(small, "heldout", 4)
    with pytest.raises(ValueError, match="split must be 'train' or 'heldout'"):
        fam.seeds(small, "test", 1)
    with pytest.raises(ValueError, match="n must be an integer >= 0"):
        fam.seeds(small, "train", -1)
    with pytest.raises(ValueError, match="seed must be an integer"):
        fam.draw(small, -1)


def test_fixed_family_draws_the_tunnel_itself():
    spec = PRESETS["mjolkudd"]
    family = fam.fixed_family(spec)
    for seed in (0, 1, 999_999):
        d = fam.draw(family, seed)
        assert d.spec == dataclasses.replace(spec, seed=seed)
        assert d.sensors == {}
    assert {k: getattr(fam.draw(family, 3).spec, k) for k in _GEOMETRY} == \
        {k: getattr(spec, k) for k in _GEOMETRY}
    mine = fam.fixed_family(PRESETS["mine790"], name="mine790-only")
    assert fam.draw(mine, 4).spec == dataclasses.replace(PRESETS["mine790"], seed=4)


def test_curvature_of():
    assert fam.curvature_of(PRESETS["straight"]) == 0.0
    assert fam.curvature_of(PRESETS["mjolkudd"]) == pytest.approx(1.5 * (2 * math.pi / 30) ** 2)


def test_curvature_derives_the_amplitude():
    family = fam.Family("c", {"curvature": 0.1, "s_wavelength": (20.0, 40.0), "width": 3.0})
    for seed in range(20):
        spec = fam.draw(family, seed).spec
        assert fam.curvature_of(spec) == pytest.approx(0.1, rel=1e-12)
        assert abs(spec.s_amplitude) == pytest.approx(0.1 / (2 * math.pi / spec.s_wavelength) ** 2)


def test_amplitude_is_clipped_at_the_bend_bound():
    # amplitude 0..3 m at a 10 m wavelength in a 4 m tunnel: up to 1.18 1/m, bound 0.327
    family = fam.Family("clip", {"s_amplitude": (0.0, 3.0), "s_wavelength": 10.0,
                                 "width": 4.0})
    amps = [abs(fam.draw(family, s).spec.s_amplitude) for s in range(50)]
    cap = fam.BEND_MARGIN * 0.8 / (4.0 / 2 + 0.2) / (2 * math.pi / 10.0) ** 2
    assert max(amps) == pytest.approx(cap) and min(amps) < cap
    assert sum(math.isclose(a, cap) for a in amps) > 30  # most of 0..3 m is past the bound


def test_json_round_trip(tmp_path):
    for family in [*fam.FAMILIES.values(), fam.fixed_family(PRESETS["mine790"])]:
        path = tmp_path / f"{family.name}.json"
        path.write_text(json.dumps(fam.family_to_dict(family)))
        loaded = fam.load_family(str(path))
        assert loaded == family
        assert fam.draw(loaded, 42) == fam.draw(family, 42)


def test_load_family_defaults(tmp_path):
    path = tmp_path / "narrow.json"
    path.write_text(json.dumps({"ranges": {"width": [2.0, 2.5], "clutter": 3}}))
    family = fam.load_family(str(path))
    assert family.name == "narrow" and family.ranges == {"width": (2.0, 2.5),
                                                         "clutter": (3.0, 3.0)}
    assert family.train_seeds == fam.FAMILIES["mixed"].train_seeds == (0, 1_000_000)
    assert family.heldout_seeds == (1_000_000, 2_000_000)
    assert fam.load_family("mixed") is fam.FAMILIES["mixed"]


_GOOD = {"width": [2.0, 4.0]}
_BAD_FILES = [
    ("unknown key", {"ranges": {"widht": 3.0}}, r"unknown key 'widht'; known: \[.*'width'"),
    ("non-numeric", {"ranges": {"width": "3"}}, r"width must be a number or \[min, max\]"),
    ("bool", {"ranges": {"dust": True}}, r"dust must be a number"),
    ("three numbers", {"ranges": {"width": [2, 3, 4]}}, r"width must be a number or"),
    ("nan", {"ranges": {"width": [2.0, float("nan")]}}, r"width must be finite"),
    ("inf", {"ranges": {"height": float("inf")}}, r"height must be finite"),
    ("huge int", {"ranges": {"length": 10**400}}, r"length must be finite"),
    ("min > max", {"ranges": {"width": [4.0, 3.0]}}, r"width min 4 > max 3"),
    ("narrow", {"ranges": {"width": [0.5, 3.0]}}, r"width range \[0.5, 3\] is outside the "
                                                  r"generator's limits: .*needs > 0.8 m"),
    ("too long", {"ranges": {"length": [30, 6000]}}, r"length range .* outside the gen"),
    ("low ceiling", {"ranges": {"height": [1.0, 3.0]}}, r"height range .* fly at 1 m"),
    ("steep", {"ranges": {"inclination": [-0.5, 0.0]}}, r"inclination range .* within"),
    ("fractional clutter", {"ranges": {"clutter": [0, 2.5]}}, r"clutter is a count"),
    ("negative clutter", {"ranges": {"clutter": [-1, 2]}}, r"clutter range .* \[0, 200\]"),
    ("segments", {"ranges": {"length": 1200, "segment_length": 0.2}},
     r"length up to 1200 m in segment_length 0.2 m segments is more than 5000"),
    ("negative dust", {"ranges": {"dust": [-0.1, 0.1]}}, r"dust range \[-0.1, 0.1\] must lie >= 0"),
    ("negative noise", {"ranges": {"read_noise": -0.01}}, r"read_noise range .* >= 0"),
    ("negative lidar noise", {"ranges": {"lidar_noise": [-1, 0]}}, r"lidar_noise range"),
    ("dropout 1", {"ranges": {"lidar_dropout": [0.0, 1.0]}}, r"lidar_dropout .* in \[0, 1\)"),
    ("negative curvature", {"ranges": {"curvature": [-0.1, 0.1]}}, r"curvature range .* >= 0"),
    ("both bends", {"ranges": {"curvature": 0.1, "s_amplitude": 1.0}},
     r"curvature replaces s_amplitude"),
    ("too sharp", {"ranges": {"curvature": [0.3, 0.4], "width": [2.0, 6.0]}},
     r"curvature 0.3 1/m bends too sharply for width 6 m"),
    ("amp too sharp", {"ranges": {"s_amplitude": [2.0, 3.0], "s_wavelength": [10, 20]}},
     r"s_amplitude 2 m at s_wavelength 10 m bends too sharply"),
    ("overlap", {"ranges": _GOOD, "train_seeds": [0, 10], "heldout_seeds": [5, 20]},
     r"train_seeds \[0, 10\) and heldout_seeds \[5, 20\) overlap"),
    ("empty", {"ranges": _GOOD, "train_seeds": [3, 3]}, r"train_seeds \[3, 3\) is empty"),
    ("negative seed", {"ranges": _GOOD, "train_seeds": [-5, 0]}, r"train_seeds .* must lie in"),
    ("seed past limit", {"ranges": _GOOD, "heldout_seeds": [2**31 - 2, 2**31 + 1]},
     r"heldout_seeds .* must lie in \[0, 2147483647\]"),
    ("seed not int", {"ranges": _GOOD, "heldout_seeds": [1.5, 9]}, r"heldout_seeds must be"),
    ("seeds not a pair", {"ranges": _GOOD, "train_seeds": 10}, r"train_seeds must be"),
    ("name", {"name": 3, "ranges": _GOOD}, r"name must be a non-empty string"),
    ("ranges not object", {"ranges": [1, 2]}, r"ranges must be an object"),
    ("no ranges", {"name": "x"}, r'has no "ranges"'),
    ("top-level key", {"ranges": _GOOD, "seeds": [0, 1]}, r"unknown keys \['seeds'\]"),
]


@pytest.mark.parametrize("data, pattern", [c[1:] for c in _BAD_FILES],
                         ids=[c[0] for c in _BAD_FILES])
def test_bad_family_files(tmp_path, data, pattern):
    path = tmp_path / "fam.json"
    path.write_text(json.dumps(data))  # NaN and Infinity are written as JSON's extensions
    with pytest.raises(ValueError) as err:
        fam.load_family(str(path))
    message = str(err.value)
    assert message.startswith("bad tunnel family") and "\n" not in message
    assert re.search(pattern, message), message


@pytest.mark.parametrize("content, pattern", [
    (None, r"does not exist"),
    ("{not json", r"invalid JSON"),
    ("[1, 2]", r"expected a JSON object, got a list"),
    ('"mixed"', r"expected a JSON object, got a str"),
    (b"\xff\xfe", r"cannot read it"),
    ("dir", r"cannot read it"),
], ids=["missing", "malformed", "list", "string", "binary", "directory"])
def test_bad_family_file_contents(tmp_path, content, pattern):
    path = tmp_path / "fam.json"
    if content == "dir":
        path.mkdir()
    elif isinstance(content, bytes):
        path.write_bytes(content)
    elif content is not None:
        path.write_text(content)
    with pytest.raises(ValueError, match=pattern) as err:
        fam.load_family(str(path))
    assert str(err.value).startswith("bad tunnel family file") and "\n" not in str(err.value)


def test_unknown_name():
    with pytest.raises(ValueError, match=r"bad tunnel family 'nope': use one of \['mine790-like'"):
        fam.load_family("nope")
    with pytest.raises(ValueError, match="bad tunnel family"):
        fam.load_family(None)


def test_family_validates_without_a_file():
    # the presets and Family(...) go through the same checks as the files
    with pytest.raises(ValueError, match=r"^bad tunnel family 'x': width min 4 > max 3$"):
        fam.Family("x", {"width": (4.0, 3.0)})
    with pytest.raises(ValueError, match=r"dust range .*; lidar_dropout range"):
        fam.Family("x", {"dust": -1.0, "lidar_dropout": 1.0})  # every problem, one line


def test_random_a_b_is_a_family_of_the_seeded_random_tunnels():
    from jaxheading.sim.tunnel import random_tunnel

    family = fam.load_family("random:3-5")
    assert family.generator == "random" and fam.is_family("random:3-5")
    assert fam.seeds(family, "train", 3) == [3, 4, 5]
    assert fam.seeds(family, "heldout", 3) == [6, 7, 8]  # the next three, disjoint
    assert fam.draw(family, 4).spec == random_tunnel(4)
    assert not fam.is_family("random:4")  # one random tunnel is not a family
    with pytest.raises(ValueError, match="A <= B"):
        fam.load_family("random:5-3")
    assert fam.load_family(str(_written(family))) == family  # round trip through JSON


def _written(family):
    import tempfile
    from pathlib import Path

    path = Path(tempfile.mkdtemp()) / "random.json"
    path.write_text(json.dumps(fam.family_to_dict(family)))
    return path
