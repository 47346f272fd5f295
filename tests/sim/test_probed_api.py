"""Inputs from a second adversarial review of the simulator's and the tuner's Python API:
each was a traceback from deep inside (OverflowError, ZeroDivisionError, a MuJoCo NaN) or
a plausible wrong result (a clamped index, a backwards camera, a truthy "no"). Each is now
a one-line ValueError or TypeError naming the setting, and the values next to the edge
still pass, so that every check here can fail both ways.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxheading.app import cli
from jaxheading.params import params_class, params_from_settings
from jaxheading.sim.camera import CameraParams, expose, pixel_rays
from jaxheading.sim.lidar import LidarSensor
from jaxheading.sim.rollout import FlightConfig
from jaxheading.sim.tunnel import TunnelSpec, tunnel_meta
from jaxheading.train import space

HUGE = 10**400  # no float holds it: math.isfinite raises OverflowError


@pytest.mark.parametrize("kw, message", [
    ({"length": HUGE}, "length must be finite"),
    ({"width": -HUGE}, "width must be finite"),
    ({"seed": HUGE}, "seed must be in [0, 2**31 - 1]"),
    ({"clutter": 10**5000}, "clutter must be in [0, 200], got an integer of 16610 bits"),
    ({"s_amplitude": 0.0, "s_wavelength": 1e-320}, "s_wavelength must be at least 2 segment"),
    ({"s_amplitude": 1.0, "s_wavelength": 1.5, "segment_length": 1.0}, "at least 2 segment"),
])
def test_a_tunnel_refuses_numbers_no_float_or_centreline_holds(kw, message):
    with pytest.raises(ValueError, match="bad tunnel") as bad:
        TunnelSpec(**kw)
    assert message in str(bad.value) and len(str(bad.value)) < 300


def test_the_tunnel_checks_keep_what_they_held():
    """The edges still pass: a wavelength of two segments (straight), and the largest seed;
    the centreline is finite (a 1e-320 wavelength used to give NaNs here)."""
    spec = TunnelSpec(s_amplitude=0.0, s_wavelength=2.0, segment_length=1.0, seed=2**31 - 1)
    assert np.all(np.isfinite(tunnel_meta(spec).centre))
    assert TunnelSpec(seed=2**31 - 1).seed == 2**31 - 1


@pytest.mark.parametrize("data", [None, "abc", [30, 3.5], 7])
def test_a_tunnel_from_something_other_than_an_object_is_refused(data):
    with pytest.raises(ValueError, match="expected an object of generator parameters"):
        TunnelSpec.from_dict(data)


def test_the_tunnel_command_refuses_a_400_digit_length_in_one_line(tmp_path, capsys):
    path = tmp_path / "huge.json"
    path.write_text('{"length": 1' + "0" * 400 + "}")
    rc = cli.main(["tunnel", str(path)])
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1 and "Traceback" not in err, err
    assert "length must be finite" in err and len(err) < 300, err


@pytest.mark.parametrize("make", [
    lambda: FlightConfig(vx=HUGE), lambda: FlightConfig(field_gain=HUGE),
    lambda: FlightConfig(duration=HUGE), lambda: LidarSensor(noise=HUGE),
], ids=["vx", "field_gain", "duration", "lidar noise"])
def test_flight_settings_refuse_integers_no_float_holds(make):
    with pytest.raises(ValueError, match="must be a finite number"):
        make()


@pytest.mark.parametrize("name", ["avoid_walls", "trace", "remat", "surrogate"])
@pytest.mark.parametrize("value", ["no", "false", 1.5, None, 1])
def test_flight_switches_must_be_true_or_false(name, value):
    """"no" is truthy: FlightConfig(avoid_walls="no") switched the wall push on."""
    with pytest.raises(ValueError, match=f"FlightConfig.{name} must be True or False"):
        FlightConfig(**{name: value})
    assert getattr(FlightConfig(**{name: np.bool_(True)}), name)


@pytest.mark.parametrize("kw, name", [
    ({"fov": 0.0}, "fov"), ({"fov": 2 * math.pi}, "fov"), ({"fov": math.pi}, "fov"),
    ({"width": 0}, "width"), ({"width": -5}, "width"), ({"width": 2.5}, "width"),
    ({"height": True}, "height"), ({"height": 10**6}, "height"),
    ({"gamma": 0.0}, "gamma"), ({"gamma": -1.0}, "gamma"),
    ({"read_noise": -1.0}, "read_noise"), ({"shot_noise": -1.0}, "shot_noise"),
    ({"dust": -1.0}, "dust"), ({"led_power": -10.0}, "led_power"),
    ({"led_cone": 0.0}, "led_cone"), ({"exposure": float("nan")}, "exposure"),
    ({"wet": 1.5}, "wet"), ({"texture_size": 0.0}, "texture_size"),
    ({"tint": (1.0, -1.0, 1.0)}, "tint"), ({"wet_offset": (0.0, float("inf"), 0.0)},
                                           "wet_offset"),
])
def test_camera_settings_out_of_their_range_are_refused(kw, name):
    with pytest.raises(ValueError, match=f"CameraParams.{name} must be"):
        CameraParams(**kw)


def test_camera_settings_at_their_edges_render_and_traced_ones_pass():
    """The edges still build a camera; a 179 deg FoV still looks forward (a 2 pi one put
    every ray behind). Traced values (domain randomisation under vmap) are not checked."""
    wide = CameraParams(width=1, height=1, fov=math.radians(179.0), read_noise=0.0,
                        shot_noise=0.0, dust=0.0, led_power=0.0, wet=1.0)
    assert float(pixel_rays(wide)[0, 0, 0]) > 0.99  # the one pixel looks ahead
    assert np.all(np.asarray(pixel_rays(CameraParams(width=8, height=6)))[..., 0] > 0)
    gammas = jax.vmap(lambda g: CameraParams().replace(gamma=g).gamma)(jnp.array([-1.0, 2.2]))
    np.testing.assert_array_equal(gammas, np.float32([-1.0, 2.2]))
    image = expose(CameraParams(gamma=2.2), jnp.full((2, 2, 3), 0.3), jax.random.key(0))
    assert 0 < int(np.asarray(image).mean()) < 255


@pytest.mark.parametrize("u", [[0.5], [0.5, 0.5, 0.9], 0.5, np.zeros((4, 3))])
def test_decode_refuses_coordinates_that_are_not_one_per_gain(u):
    """One coordinate used to set both gains (JAX clamps the index), a third was dropped."""
    with pytest.raises(ValueError, match=r"lidar has 2 gains .* shape \(\.\.\., 2\)"):
        space.decode(params_class("lidar")(), u)
    batch = space.decode(params_class("lidar")(), np.full((4, 2), 0.5))
    assert batch.theta_geom.shape == (4,)


@pytest.mark.parametrize("n0, n1", [(2.5, 2), (-2, 3), (0, 3), (3, True)])
def test_grid_points_need_whole_positive_counts(n0, n1):
    with pytest.raises(ValueError, match="grid_points: n[01] must be a whole number >= 1"):
        space.grid_points(n0, n1)
    assert space.grid_points(np.int64(2), 3).shape == (6, 2)


@pytest.mark.parametrize("method, kw", [
    ("lidar", {"theta_geom": None}), ("depth", {"omega": None}),
    ("lidar", {"centre_sector": None}), ("lidar", {"centre_sector": (None, None)}),
])
def test_a_setting_of_none_is_refused_by_name(method, kw):
    name = next(iter(kw))
    with pytest.raises(ValueError, match=f"Params.{name} must be"):
        params_class(method)(**kw)


@pytest.mark.parametrize("settings", [[1, 2], None, "x", 3.0])
def test_settings_must_be_a_dict(settings):
    with pytest.raises(TypeError, match="settings of method lidar must be a dict"):
        params_from_settings("lidar", settings)
    assert params_from_settings("lidar", {"theta_geom": 2.0}).theta_geom == 2.0


def test_clutter_needs_room_after_its_start():
    """A 3 m tunnel with clutter put every pipe and crate past its end (x 3.25-3.98 m)."""
    from jaxheading.sim.tunnel import CLUTTER_LENGTH

    with pytest.raises(ValueError, match="clutter needs a tunnel of at least 6.5 m"):
        TunnelSpec(length=3.0, clutter=4)
    assert TunnelSpec(length=3.0).clutter == 0 and TunnelSpec(length=CLUTTER_LENGTH, clutter=4)


def test_a_family_curvature_is_a_bend_its_tunnels_reach():
    """The curvature a family is binned by is the S's peak, a quarter wavelength in: a
    1e6 m wavelength in 30 m put it (and a 7.6e9 m amplitude) far past the tunnel's end."""
    from jaxheading.sim.families import Family, curvature_of, draw

    with pytest.raises(ValueError, match="quarter wavelength: s_wavelength up to 1e"):
        Family("f", {"curvature": 0.3, "s_wavelength": 1e6, "length": 30, "width": 3})
    family = Family("g", {"curvature": 0.1, "s_wavelength": [20, 40], "length": 30,
                          "width": 3})
    spec = draw(family, 1).spec
    line = tunnel_meta(spec)
    assert curvature_of(spec) == pytest.approx(0.1)
    peak = np.abs(np.gradient(np.arctan2(line.tangent[:, 1], line.tangent[:, 0]), line.s))
    assert peak.max() == pytest.approx(0.1, rel=0.15)  # the flown centreline bends so


@pytest.mark.parametrize("spec", ["mjolkudd", None, {"length": 30.0}])
def test_make_world_names_what_it_needs(spec):
    from jaxheading.sim.world import make_world

    with pytest.raises(TypeError, match="make_world needs a TunnelSpec"):
        make_world(spec)
