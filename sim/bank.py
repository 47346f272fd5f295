"""Tunnels as data: one episode, one tunnel, many tunnels in one `vmap`.

The physics model is the MAV alone (`sim.world`), so a tunnel reaches the closed loop only
as arrays: a `Tunnel` holds the ray-cast `Scene`, the geometry the metrics read
(`TunnelArrays`), the finish arc length and the sensor nuisances the tunnel's family drew
for it. Padded to a common size, tunnels of different lengths stack on a leading axis
(`stack_tunnels`); a `Bank` is such a stack drawn from a family (`sim.families`), and an
episode picks its tunnel by index, so candidates that share an episode share its tunnel.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from jaxheading.pytree import pytree_dataclass
from jaxheading.sim import families as _families
from jaxheading.sim.metrics import TunnelArrays
from jaxheading.sim.rays import Scene, scene_of, scene_size

__all__ = ["Tunnel", "Bank", "tunnel_of", "stack_tunnels", "bank_of", "make_bank", "single_bank",
           "pick", "with_sensors", "camera_with"]

_FAR = 1e6  # m: where padding clutter sits, never the nearest surface


@pytree_dataclass
class Tunnel:
    """One tunnel for the closed loop (or a stack of them, with a leading axis).

    `length` is the centreline's arc length (m); `sensors` maps `sim.families.SENSOR_FIELDS`
    keys to values that replace the flight's own sensor settings ({}: none).
    """

    scene: Scene
    arrays: TunnelArrays
    length: jax.Array
    sensors: dict


def _padded_arrays(meta, samples: int, capsules: int, boxes: int) -> TunnelArrays:
    """`TunnelMeta` as device arrays padded to fixed sizes: centreline samples repeat the
    last one; padding clutter sits far away (it is never the nearest surface)."""
    n = len(meta.s)
    tail = lambda a: np.concatenate([a, np.repeat(a[-1:], samples - n, 0)])

    def far(a, count, fill):
        pad = np.broadcast_to(np.asarray(fill, np.float32), (count - len(a),) + a.shape[1:])
        return jnp.asarray(np.concatenate([a.astype(np.float32), pad]))

    eye = np.eye(3, dtype=np.float32)
    return TunnelArrays(
        s=jnp.asarray(tail(meta.s)), centre=jnp.asarray(tail(meta.centre)),
        tangent=jnp.asarray(tail(meta.tangent)), normal=jnp.asarray(tail(meta.normal)),
        half_width=jnp.asarray(tail(meta.half_width)), floor_z=jnp.asarray(tail(meta.floor_z)),
        height=jnp.float32(meta.height),
        capsule_ends=far(meta.capsule_ends, capsules, _FAR),
        capsule_radius=far(meta.capsule_radius, capsules, 0.0),
        box_centre=far(meta.box_centre, boxes, _FAR), box_rot=far(meta.box_rot, boxes, eye),
        box_half=far(meta.box_half, boxes, 0.0),
    )


def _sizes(worlds) -> dict:
    return dict(scene=tuple(int(v) for v in np.max([scene_size(w) for w in worlds], 0)),
                samples=max(len(w.meta.s) for w in worlds),
                capsules=max(len(w.meta.capsule_radius) for w in worlds),
                boxes=max(len(w.meta.box_half) for w in worlds))


def tunnel_of(world, sensors: dict | None = None, sizes: dict | None = None) -> Tunnel:
    """The world's own tunnel (padded to `sizes`, as `stack_tunnels` needs)."""
    sizes = sizes or _sizes([world])
    return Tunnel(scene=scene_of(world, sizes["scene"]),
                  arrays=_padded_arrays(world.meta, sizes["samples"], sizes["capsules"],
                                        sizes["boxes"]),
                  length=jnp.float32(world.meta.length),
                  sensors={k: jnp.float32(v) for k, v in (sensors or {}).items()})


def stack_tunnels(worlds, sensors: list[dict] | None = None) -> Tunnel:
    """Tunnels of several worlds padded to a common size, stacked on a leading axis."""
    sizes = _sizes(worlds)
    sensors = sensors or [{}] * len(worlds)
    if len({tuple(sorted(s)) for s in sensors}) > 1:
        raise ValueError("every stacked tunnel must set the same sensor keys")
    parts = [tunnel_of(w, s, sizes) for w, s in zip(worlds, sensors, strict=True)]
    return jax.tree.map(lambda *x: jnp.stack(x), *parts)


def pick(tunnels: Tunnel, index) -> Tunnel:
    """Tunnel number `index` of a stack (traced index: per episode inside a vmap)."""
    return jax.tree.map(lambda a: a[index], tunnels)


@dataclasses.dataclass(frozen=True)
class Bank:
    """Tunnels drawn from a family: its seeds, their draws, the stacked `Tunnel`s and the
    worlds (each episode's physics runs on `worlds[0].mx`, the MAV alone)."""

    family: _families.Family
    seeds: tuple
    draws: tuple
    worlds: tuple
    tunnels: Tunnel

    @property
    def size(self) -> int:
        return len(self.seeds)

    @property
    def world(self):
        return self.worlds[0]

    @property
    def duration(self) -> float:
        """Episode length (s) that flies the longest tunnel (`tunnel_duration`)."""
        from jaxheading.sim.rollout import tunnel_duration

        return max(tunnel_duration(w) for w in self.worlds)


def bank_of(draws, family=None, seeds=None) -> Bank:
    """A bank of the given `sim.families.Draw`s (tunnel specs with sensor values), built and
    stacked; `seeds` name them (default: their specs' seeds)."""
    from jaxheading.sim.world import make_world

    draws = tuple(draws)
    if not draws:
        raise ValueError("a tunnel bank needs at least one tunnel")
    worlds = tuple(make_world(d.spec) for d in draws)
    seeds = tuple(int(s) for s in (seeds or [d.spec.seed for d in draws]))
    return Bank(family=family, seeds=seeds, draws=draws, worlds=worlds,
                tunnels=stack_tunnels(worlds, [d.sensors for d in draws]))


def make_bank(family, seeds) -> Bank:
    """The family's tunnels for `seeds` (`sim.families.draw`)."""
    seeds = tuple(int(s) for s in seeds)
    return bank_of([_families.draw(family, s) for s in seeds], family, seeds)


def single_bank(spec) -> Bank:
    """A bank of one tunnel (`spec`, a `TunnelSpec`), with the flight's own sensors."""
    return bank_of([_families.Draw(spec, {})])


def with_sensors(config, sensors: dict):
    """`config` (a `FlightConfig`) with a tunnel's sensor nuisances in its camera and lidar."""
    if not sensors:
        return config
    from jaxheading.sim.rollout import camera_params

    by = _by_sensor(sensors)
    camera = camera_params(config).replace(**by["camera"]) if by["camera"] else config.camera
    return config.replace(camera=camera, lidar=config.lidar.replace(**by["lidar"]))


def camera_with(camera, sensors: dict):
    """`camera` (a `CameraParams`) with a tunnel's camera nuisances (lidar keys ignored)."""
    by = _by_sensor(sensors)["camera"]
    return camera.replace(**by) if by else camera


def _by_sensor(sensors: dict) -> dict:
    by = {"camera": {}, "lidar": {}}
    for key, value in sensors.items():
        sensor, field = _families.SENSOR_FIELDS[key]
        by[sensor][field] = value
    return by
