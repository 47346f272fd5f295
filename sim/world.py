"""The MAV (a 1.5 kg quadrotor on a free joint) in a tunnel, as MuJoCo and MJX models.

The MAV is a body with a free joint and four actuators on its centre site: collective
thrust along body z and three body torques, each behind a first-order lag
(`filterexact`, `ACTUATOR_LAG` s) that stands in for motor and ESC dynamics. Nothing
collides (contype = conaffinity = 0 everywhere): crashes are judged from the geometry in
`sim.metrics`, so gradients never see contact forces.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from pathlib import Path

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from jaxheading.output import write_atomic
from jaxheading.runtime.schema import PAPER
from jaxheading.sim.tunnel import TunnelMeta, TunnelSpec, build_tunnel, tunnel_meta

__all__ = ["World", "make_world", "build_world_spec", "export_xml", "MAV_MASS", "TIMESTEP"]

MAV_MASS = PAPER.mass  # kg (paper section 3.1)
TIMESTEP = 0.01  # s: 100 Hz physics
ACTUATOR_LAG = 0.03  # s, motor + ESC time constant
THRUST_MAX = 2.0 * MAV_MASS * 9.81  # N: thrust-to-weight 2
TORQUE_MAX = (1.0, 1.0, 0.3)  # N m, roll, pitch, yaw
ARM = 0.18  # m, centre to rotor
LIDAR_OFFSET = (0.0, 0.0, 0.10)  # RPLidar on top, m in the body frame
CAMERA_OFFSET = (0.12, 0.0, 0.0)  # forward camera at the nose
LED_OFFSETS = ((0.10, 0.15, -0.02), (0.10, -0.15, -0.02))  # 10 W bars on the front arms
MAV_GROUP = 2


def _add_mav(mj: mujoco.MjSpec, start_pos=(1.0, 0.0, 1.0)):
    body = mj.worldbody.add_body(name="mav", pos=list(start_pos))
    body.add_freejoint(name="mav_free")
    box = mujoco.mjtGeom.mjGEOM_BOX
    body.add_geom(name="mav_hull", type=box, size=[0.08, 0.06, 0.04], mass=MAV_MASS - 0.3,
                  material="mav", contype=0, conaffinity=0, group=MAV_GROUP)
    for i, angle in enumerate((45, 135, 225, 315)):
        a = math.radians(angle)
        tip = [ARM * math.cos(a), ARM * math.sin(a), 0.0]
        body.add_geom(name=f"mav_arm{i}", type=mujoco.mjtGeom.mjGEOM_CAPSULE,
                      fromto=[0, 0, 0] + tip, size=[0.012, 0, 0], mass=0.075, material="mav",
                      contype=0, conaffinity=0, group=MAV_GROUP)
    body.add_site(name="mav_centre")
    body.add_site(name="lidar", pos=list(LIDAR_OFFSET))
    body.add_site(name="camera", pos=list(CAMERA_OFFSET))
    for i, offset in enumerate(LED_OFFSETS):
        body.add_site(name=f"led{i}", pos=list(offset))
    gears = {"thrust": [0, 0, 1, 0, 0, 0], "roll": [0, 0, 0, 1, 0, 0],
             "pitch": [0, 0, 0, 0, 1, 0], "yaw": [0, 0, 0, 0, 0, 1]}
    limits = {"thrust": (0.0, THRUST_MAX), "roll": (-TORQUE_MAX[0], TORQUE_MAX[0]),
              "pitch": (-TORQUE_MAX[1], TORQUE_MAX[1]), "yaw": (-TORQUE_MAX[2], TORQUE_MAX[2])}
    for name, gear in gears.items():
        mj.add_actuator(name=name, target="mav_centre", trntype=mujoco.mjtTrn.mjTRN_SITE,
                        gear=gear, dyntype=mujoco.mjtDyn.mjDYN_FILTEREXACT,
                        dynprm=[ACTUATOR_LAG] + [0.0] * 9, ctrllimited=True,
                        ctrlrange=list(limits[name]))


def build_world_spec(spec: TunnelSpec | None) -> mujoco.MjSpec:
    """MjSpec of the tunnel with the MAV hovering 1 m above the floor, 1 m in; with
    `spec=None`, the MAV alone (the physics model: sensors cast against `sim.rays`)."""
    mj = build_tunnel(spec) if spec is not None else mujoco.MjSpec()
    mj.add_material(name="mav").rgba = [0.1, 0.1, 0.1, 1.0]
    mj.option.timestep = TIMESTEP
    mj.option.integrator = mujoco.mjtIntegrator.mjINT_EULER
    # The free joint's 6x6 mass matrix factored by MJX's sparse LDL (gathers and
    # scatter-adds over its stored entries), not cuSOLVER's batched dense Cholesky: on a
    # GPU mjx.step went from 106 to 82 ms per 200 steps of 65,536 drones (BENCHMARKS.md,
    # "the lidar's median by ranks"). MuJoCo C solves the same system either way.
    mj.option.jacobian = mujoco.mjtJacobian.mjJAC_SPARSE
    mj.option.gravity = [0.0, 0.0, -9.81]
    _add_mav(mj)
    return mj


@jax.tree_util.register_static
@dataclasses.dataclass(frozen=True, eq=False)
class World:
    """Everything static about one simulated tunnel: models, geometry, ids.

    `mx` (the MJX model of the MAV alone) is what the jitted rollout steps: the tunnel
    reaches the sensors as a `sim.rays.Scene`, so the physics state does not grow with
    the tunnel. `model` (MuJoCo C, tunnel and MAV) is for the scene's arrays, reference
    checks, export and viewing; the MAV's ids are the same in both. Hashed by identity:
    a World is a jit constant.
    """

    spec: TunnelSpec
    model: mujoco.MjModel
    mx: mjx.Model
    meta: TunnelMeta
    mav_body: int
    lidar_site: int
    camera_site: int
    led_sites: tuple

    @property
    def wall_geoms(self) -> np.ndarray:
        return np.nonzero(self.model.geom_bodyid == 0)[0]


def check_materials(model: mujoco.MjModel) -> None:
    """mjx.ray indexes `mat_rgba[geom_matid]` and fails on a model without materials."""
    if model.nmat == 0 or np.any(model.geom_matid[model.geom_bodyid == 0] < 0):
        raise ValueError("every tunnel geom needs a material: mjx.ray fails without one")


@functools.lru_cache(maxsize=1)
def _mav_model() -> mujoco.MjModel:
    return build_world_spec(None).compile()


def make_world(spec: TunnelSpec) -> World:
    """Compile the tunnel + MAV and put it on the JAX device."""
    if not isinstance(spec, TunnelSpec):  # a preset's name or a dict failed deep inside
        raise TypeError(f"make_world needs a TunnelSpec (sim.tunnel.PRESETS[name], "
                        f"TunnelSpec.from_dict(d)), got {type(spec).__name__}")
    model = build_world_spec(spec).compile()
    check_materials(model)
    mav = _mav_model()
    name = lambda kind, n: mujoco.mj_name2id(model, kind, n)
    site = mujoco.mjtObj.mjOBJ_SITE
    return World(
        spec=spec, model=model, meta=tunnel_meta(spec),
        # this process's own device: in a multi-process run jax.devices()[0] may not be
        mx=mjx.put_model(mav, device=jax.local_devices()[0]),
        mav_body=name(mujoco.mjtObj.mjOBJ_BODY, "mav"), lidar_site=name(site, "lidar"),
        camera_site=name(site, "camera"),
        led_sites=tuple(name(site, f"led{i}") for i in range(len(LED_OFFSETS))),
    )


def initial_data(world: World, pos, yaw) -> mjx.Data:
    """MJX data with the MAV at world `pos` (3,) and heading `yaw`, hover thrust applied."""
    d = mjx.make_data(world.mx)
    half = 0.5 * yaw
    quat = jnp.array([jnp.cos(half), 0.0, 0.0, jnp.sin(half)])
    qpos = d.qpos.at[:3].set(pos).at[3:7].set(quat)
    hover = jnp.zeros(world.mx.nu).at[0].set(MAV_MASS * 9.81)
    return d.replace(qpos=qpos, act=hover, ctrl=hover)


def export_xml(spec: TunnelSpec, path, with_mav: bool = True) -> Path:
    """Write the tunnel (and the MAV at its start) as MJCF for MuJoCo's viewer."""
    mj = build_world_spec(spec) if with_mav else build_tunnel(spec)
    return write_atomic(path, mj.to_xml())
