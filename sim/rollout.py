"""The closed loop, pure and jittable: sensor -> estimator -> controller -> mjx.step.

    rollout(world, config, params, key) -> (Metrics, Trace | None)    one drone
    fly(world, config, params, keys)                                    vmapped over drones

Time is two nested `lax.scan`s: an outer one over sensor ticks (10 Hz lidar, 20 Hz
camera: the method's own sensor rate) and an inner one over the physics steps between
ticks (100 Hz). The heading method is static; `params` is the method's params pytree
(`jaxheading.methods`: LidarParams, DepthParams, ...), exactly what a bundle exports, one
per drone, so a population of candidate gains is one `vmap`.

Randomisation by PRNG key: initial lateral offset and yaw, sensor noise and dropouts.
Candidates that share a key share all of it (common random numbers).
After a crash or the end of the tunnel the physics runs on but the metrics freeze, so
shapes stay fixed.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from mujoco import mjx

import jaxheading as jh
from jaxheading import methods
from jaxheading import rate as _rate
from jaxheading.pytree import (
    check_in_range,
    check_positive,
    is_plain_number,
    pytree_dataclass,
    shown,
    static_field,
)
from jaxheading.runtime.schema import FIELD_LAW, FIELD_LAWS, PAPER, RUN_LIMITS
from jaxheading.sim import world as _world
from jaxheading.sim.bank import Tunnel, tunnel_of, with_sensors
from jaxheading.sim.camera import CameraParams
from jaxheading.sim.controller import Command, ControllerParams, control, euler_zyx
from jaxheading.sim.lidar import LidarSensor, beam_angles, lidar_scan_scene
from jaxheading.sim.metrics import locate
from jaxheading.sim.rays import EXACT
from jaxheading.sim.tunnel import LIMITS as TUNNEL_LIMITS
from jaxheading.sim.tunnel import MAV_RADIUS

__all__ = ["FlightConfig", "Metrics", "Trace", "FlightState", "rollout", "fly", "fly_chunked",
           "init_state", "advance", "finish", "timing", "tunnel_duration", "FINISH_MARGIN",
           "camera_params", "broadcast_params", "field_gain_of", "check_start",
           "flown_duration", "MAX_VX"]

FINISH_MARGIN = 1.0  # m before the open end counts as through the tunnel

# The lateral laws of `FlightConfig.avoid_walls` (schema.FIELD_LAWS), from the 2D lidar's
# side beams:
#   inverse_square  the paper's potential field [28]: field_gain m/s per 1/m^2 of the mean
#                   -sin(angle) / r^2; for an offset d in a tunnel of width w it pushes about
#                   32 d / w^3, 8x weaker at 6 m than at 3 m
#   balance         centring_gain (1/s) times half the difference of the nearest left and
#                   right returns, which is the offset itself in a straight tunnel, at any width
SIDE_BEAMS_FROM = math.radians(30)  # side beams are 30-150 deg off the nose: nearer the axis
#                                     they see the far tunnel, which says nothing of the offset
FIELD_MAX_SPEED = 0.3  # m/s sideways at most, 60% of the paper's vd,x: the heading loop leads
MAX_VX = 10.0  # m/s forward, 20x the paper's 0.5: a 10 Hz lidar would move 1 m per scan

# FlightConfig's numbers as plain Python values: field -> (lowest, highest, lowest allowed).
# The tunnel limits bound what fits any tunnel; `rollout`, `fly` and `fly_chunked` check the
# start against the tunnels they are given (`check_start`).
_RANGES = {
    "duration": (0.0, RUN_LIMITS["duration"], False),  # s; flown in whole sensor ticks
    "vx": (0.0, MAX_VX, True),  # m/s: 0 hovers
    "altitude": (0.0, TUNNEL_LIMITS["height"], False),  # m above the floor
    "start_s": (0.0, TUNNEL_LIMITS["length"], True),  # m along the centreline
    "start_spread": (0.0, TUNNEL_LIMITS["length"], True),  # m
    "max_offset": (0.0, TUNNEL_LIMITS["width"] / 2, True),  # m either side of the centreline
    "max_yaw": (0.0, math.pi, True),  # rad either side of the tangent
}


def tunnel_duration(world, vx: float = PAPER.vx) -> float:
    """Episode length that flies the whole tunnel at `vx` with 30% to spare, whole seconds."""
    return float(math.ceil(1.3 * float(world.meta.length) / vx))


@pytree_dataclass
class FlightConfig:
    """Everything about an episode but the estimator's params. Sizes and the method are
    static; the estimator's own settings (median window, contour mode) are in its params.

    Every number given as a Python number must be finite and in its range (`_RANGES`,
    `yaw_sign` 1 or -1, the gains > 0), else a ValueError naming the field; `fly`,
    `fly_chunked` and `rollout` also refuse a start past the finish of their tunnels
    (`check_start`)."""

    method: str = static_field("lidar")
    duration: float = static_field(70.0)  # s, flown in whole sensor ticks (rounded up)
    trace: bool = static_field(False)  # also return per-tick traces for plots
    remat: bool = static_field(False)  # recompute each tick in the backward pass (grad)
    surrogate: bool = static_field(False)  # camera methods: soft-centroid gradient path
    vx: float = PAPER.vx  # m/s forward
    altitude: float = PAPER.altitude  # m above the floor
    start_s: float = 1.0  # m along the centreline
    start_spread: float = 0.0  # m: the start is drawn in [start_s, start_s + start_spread]
    max_offset: float = 0.5  # m, initial lateral offset drawn in +-max_offset
    max_yaw: float = 0.3  # rad, initial yaw error drawn in +-max_yaw
    yaw_sign: float = 1.0  # -1 flips the estimator's sign (the convention test)
    avoid_walls: bool = static_field(False)  # potential-field lateral push from the lidar
    # The law and its gain were chosen on the mixed family's train tunnels with method b
    # (BENCHMARKS.md, "The potential field"): inverse_square at 1, 2, 4, 8 m/s per 1/m^2
    # gave lateral RMS 0.118, 0.093, 0.076, 0.074 m (8 chatters in the 2 m tunnels), balance
    # at 1, 2, 4 1/s gave 0.078, 0.071, 0.075 m (worst tunnel 0.112, 0.090, 0.092 m)
    field_law: str = static_field(FIELD_LAW)  # a key of FIELD_LAWS
    field_gain: float = 4.0  # m/s per 1/m^2 of the inverse_square law
    centring_gain: float = 2.0  # 1/s of the balance law
    lidar: LidarSensor = LidarSensor()
    controller: ControllerParams = ControllerParams()
    camera: object = None  # sim.camera.CameraParams for camera methods (None -> default)
    cnn: object = None  # the trained jaxheading.cnn.HeadingCNN (a pytree) for method cnn

    def __post_init__(self):
        spec = methods.get(self.method).spec  # ValueError for an unknown method
        if spec.weights and self.cnn is None:
            raise ValueError("the cnn method needs a trained network: FlightConfig(cnn=model), "
                             "or --weights/--bundle on the command line")
        for name, kind in (("lidar", LidarSensor), ("controller", ControllerParams),
                           ("camera", CameraParams)):
            value = getattr(self, name)
            if not (isinstance(value, kind) or (name == "camera" and value is None)):
                raise ValueError(f"FlightConfig.{name} must be a {kind.__name__}"
                                 f"{' or None' if name == 'camera' else ''}, got "
                                 f"{type(value).__name__}")
        for name in ("trace", "remat", "surrogate", "avoid_walls"):  # "no" would be truthy
            if not isinstance(getattr(self, name), (bool, np.bool_)):
                raise ValueError(f"FlightConfig.{name} must be True or False, got "
                                 f"{shown(getattr(self, name))}")
        if self.field_law not in FIELD_LAWS:
            raise ValueError(f"field_law must be one of {', '.join(FIELD_LAWS)}, "
                             f"got {self.field_law!r}")
        for name in ("field_gain", "centring_gain", "yaw_sign"):
            if isinstance(getattr(self, name), (bool, str, bytes)):
                raise ValueError(f"FlightConfig.{name} must be a number, got "
                                 f"{getattr(self, name)!r}")
        check_positive("FlightConfig", field_gain=self.field_gain,
                       centring_gain=self.centring_gain)  # a negative gain pulls to the wall
        for name, (lo, hi, lo_ok) in _RANGES.items():
            check_in_range("FlightConfig", name, getattr(self, name), lo, hi, lo_ok)
        if is_plain_number(self.yaw_sign) and self.yaw_sign not in (1, -1):
            raise ValueError(f"FlightConfig.yaw_sign must be 1 or -1, got {self.yaw_sign!r}")
        if not is_plain_number(self.duration):  # static: a Python number, never traced
            raise ValueError(f"FlightConfig.duration must be a number of seconds, got "
                             f"{self.duration!r}")


def check_start(world, config: FlightConfig, tunnel: Tunnel | None = None) -> None:
    """ValueError unless every start (start_s + start_spread at most) lies before the finish
    (FINISH_MARGIN short of the end) of `tunnel`, or of each tunnel of a stack (None: the
    world's own), and its altitude below the ceiling: a start past the finish would count
    as through the tunnel at once, one above the ceiling as a crash. Traced lengths or
    starts (under jit) go unchecked."""
    length = world.meta.length if tunnel is None else tunnel.length
    last = config.start_s + config.start_spread
    if isinstance(length, jax.core.Tracer) or not is_plain_number(last):
        return
    shortest = float(np.min(np.asarray(length)))
    if not last < shortest - FINISH_MARGIN:
        raise ValueError(f"FlightConfig.start_s + start_spread ({last:g} m) must lie before "
                         f"the finish, {FINISH_MARGIN:g} m short of the end of the "
                         f"{shortest:g} m tunnel")
    # and inside its cross-section: above the ceiling every drone crashed at the first tick
    height = world.meta.height if tunnel is None else tunnel.arrays.height
    if is_plain_number(config.altitude) and not isinstance(height, jax.core.Tracer):
        lowest = float(np.min(np.asarray(height)))
        if not config.altitude < lowest - MAV_RADIUS:
            raise ValueError(f"FlightConfig.altitude ({config.altitude:g} m) must lie below "
                             f"the ceiling of the {lowest:g} m high tunnel, less the MAV's "
                             f"{MAV_RADIUS:g} m radius")


@pytree_dataclass
class Metrics:
    """Per drone. Times in s, lengths in m, rates in rad/s."""

    crashed: jax.Array
    reached_end: jax.Array
    success: jax.Array  # reached the end without crashing
    progress: jax.Array  # m along the centreline from the start
    progress_frac: jax.Array  # of the distance from the start to the finish
    time: jax.Array  # until crash or finish (else the duration)
    rms_lateral: jax.Array
    min_clearance: jax.Array
    rms_yaw_rate: jax.Array  # of the commanded rate
    sign_flips_per_s: jax.Array  # commanded yaw-rate sign changes per second
    rms_heading_error: jax.Array  # body heading vs the centreline tangent
    # Smooth twins for gradients: accumulated over the whole horizon, never frozen by a
    # crash, so no hard termination sits on the gradient path.
    soft_wall: jax.Array  # integral of softplus(margin - clearance) dt (m s)
    smooth_progress: jax.Array  # arc length at the end of the horizon, fraction
    smooth_lateral: jax.Array  # RMS lateral offset over the horizon
    smooth_oscillation: jax.Array  # RMS change of the yaw-rate command per tick (rad/s)


@pytree_dataclass
class Trace:
    """Per sensor tick: position, yaw, commanded rate, arc length, lateral offset, clearance."""

    pos: jax.Array
    quat: jax.Array
    yaw: jax.Array
    yaw_rate: jax.Array
    s: jax.Array
    lateral: jax.Array
    clearance: jax.Array
    alive: jax.Array


def _sensor_hz(config: FlightConfig) -> float:
    lidar = methods.get(config.method).sensor == "lidar"
    return config.lidar.rate_hz if lidar else PAPER.camera_hz


def camera_params(config: FlightConfig):
    """The flight's camera model (`sim.camera.CameraParams()` when the config has none)."""
    from jaxheading.sim.camera import CameraParams

    return config.camera if config.camera is not None else CameraParams()


def _heading_command(scene, config, params, qpos, key):
    """(yaw rate, lateral velocity) commands from this tick's sensor reading."""
    k_lidar, k_cam = jax.random.split(key)
    estimator = methods.get(config.method)
    vy = jnp.float32(0.0)
    if estimator.sensor == "lidar" or config.avoid_walls:
        ranges, _ = lidar_scan_scene(scene, config.lidar, qpos, k_lidar)
        angles = beam_angles(config.lidar.n_beams)
        if config.avoid_walls:
            vy = _potential_field(config, ranges, angles)
    if estimator.sensor == "lidar":
        rate = estimator.run(params, (ranges, angles)).yaw_rate
    else:
        from jaxheading.sim.camera import expose, render_scene_linear

        camera = camera_params(config)
        linear, _ = render_scene_linear(scene, camera, qpos)
        image = expose(camera, lax.stop_gradient(linear), k_cam)
        rate = estimator.run(params, image, config.cnn).yaw_rate
        if config.surrogate:
            if config.cnn is not None:  # the network itself, on the unquantised frame
                soft = _soft_cnn_rate(camera, params, config.cnn, linear)
            else:
                soft = _soft_dark_rate(camera, params, linear, image)
            rate = rate + soft - lax.stop_gradient(soft)
    return config.yaw_sign * rate, vy


def _soft_dark_rate(camera, params, linear, image):
    """Differentiable surrogate of the camera methods, used only for the gradient.

    The soft centroid of the dark class: each pixel weighs sigmoid((t - I) / tau), with I
    the noise-free linear grey level, t the frame's Otsu threshold taken back to linear
    units (held constant) and tau = t / 4; its x maps to a rate like the real estimate.
    """
    grey = linear.mean(-1)
    threshold = jh.otsu_threshold(image).astype(jnp.float32) / 255.0
    t = lax.stop_gradient(jnp.maximum(threshold, 1e-3) ** camera.gamma)
    weight = jax.nn.sigmoid((t - grey) / (0.25 * t))
    xs = jnp.arange(camera.width, dtype=jnp.float32) + 0.5
    sx = (weight * xs[None, :]).sum() / jnp.maximum(weight.sum(), 1e-6)
    return _rate.centroid_to_yaw_rate(sx, camera.width, params.beta, params.max_yaw_rate)


def _soft_cnn_rate(camera, params, model, linear):
    """The CNN's rate on the noise-free frame before rounding to uint8: differentiable in
    the pose through the rendering (method c's surrogate)."""
    from jaxheading.cnn import preprocess_grey

    encoded = jnp.power(jnp.clip(linear, 1e-8, 1.0), 1.0 / camera.gamma)
    grey = 255.0 * jnp.matmul(encoded, jnp.array([0.299, 0.587, 0.114], jnp.float32),
                             precision=EXACT)
    sx = model(preprocess_grey(grey, model.arch.size)[None])[0]
    return _rate.centroid_to_yaw_rate(sx, 1.0, params.beta, params.max_yaw_rate)


def field_gain_of(config: FlightConfig) -> float:
    """The gain of the config's field law, in that law's unit."""
    return getattr(config, FIELD_LAWS[config.field_law])


def _potential_field(config, ranges, angles):
    """Lateral velocity (+y, left) away from the nearer wall, by `config.field_law`."""
    r = jnp.where(ranges > 0, ranges, config.lidar.range_max)  # a miss: nothing near
    sin = jnp.sin(angles)
    side = jnp.abs(sin) > math.sin(SIDE_BEAMS_FROM)
    if config.field_law == "balance":
        left = jnp.where(side & (sin > 0), r, jnp.inf).min()
        right = jnp.where(side & (sin < 0), r, jnp.inf).min()
        push = config.centring_gain * 0.5 * (left - right)
    else:
        push = config.field_gain * jnp.where(side, -sin / (r * r), 0.0).sum() / side.sum()
    return jnp.clip(push, -FIELD_MAX_SPEED, FIELD_MAX_SPEED)


@pytree_dataclass
class FlightState:
    """One drone between sensor ticks: MJX data, tick count, PRNG key and running sums."""

    d: mjx.Data
    tick: jax.Array
    key: jax.Array
    s0: jax.Array
    acc: dict


def timing(world, config: FlightConfig):
    """(physics dt, physics steps per tick, ticks per episode, tick dt, finish arc length)."""
    dt = float(world.model.opt.timestep)
    sensor_hz = _sensor_hz(config)
    steps_per_tick = max(1, int(round(1.0 / (sensor_hz * dt))))
    n_ticks = int(math.ceil(config.duration * sensor_hz))
    finish_s = float(world.meta.length) - FINISH_MARGIN
    return dt, steps_per_tick, n_ticks, steps_per_tick * dt, finish_s


def flown_duration(world, config: FlightConfig) -> float:
    """Seconds an episode of `config` flies: `duration` rounded up to whole sensor ticks."""
    _, _, n_ticks, tick_dt, _ = timing(world, config)
    return round(n_ticks * tick_dt, 9)  # 700 ticks of 0.1 s: 70.0, not 70.00000000000001


def _own(world, tunnel: Tunnel | None) -> Tunnel:
    return tunnel_of(world) if tunnel is None else tunnel


def init_state(world, config: FlightConfig, key, tunnel: Tunnel | None = None) -> FlightState:
    """The MAV at the start with a random lateral offset and yaw error drawn from `key`, in
    `tunnel` (None: the world's own)."""
    t = _own(world, tunnel).arrays
    k_off, k_yaw, k_start, k_run = jax.random.split(key, 4)
    offset = config.max_offset * jax.random.uniform(k_off, (), minval=-1.0, maxval=1.0)
    yaw_err = config.max_yaw * jax.random.uniform(k_yaw, (), minval=-1.0, maxval=1.0)
    start_s = config.start_s + config.start_spread * jax.random.uniform(k_start, ())
    spacing = float(world.meta.s[1] - world.meta.s[0])  # the same in every tunnel
    i0 = jnp.clip(jnp.round(start_s / spacing).astype(jnp.int32), 0, t.s.shape[0] - 1)
    start = t.centre[i0] + offset * t.normal[i0] + jnp.array([0, 0, config.altitude])
    heading0 = jnp.arctan2(t.tangent[i0, 1], t.tangent[i0, 0])
    d = mjx.forward(world.mx, _world.initial_data(world, start, heading0 + yaw_err))
    _, s0, *_ = locate(t, start, i0)
    zero = jnp.float32(0.0)
    acc = dict(
        alive=jnp.bool_(True), crashed=jnp.bool_(False), reached=jnp.bool_(False),
        time=zero, s_max=s0, lat2=zero, n=zero, min_clear=jnp.float32(jnp.inf),
        rate2=zero, flips=zero, ticks=zero, head2=zero, soft=zero, last_rate=zero,
        index=i0, s_last=s0, lat2_all=zero, drate2=zero, prev_cmd=zero,
    )
    return FlightState(d=d, tick=jnp.int32(0), key=k_run, s0=s0, acc=acc)


def advance(world, config: FlightConfig, params, state: FlightState, n_ticks: int,
            tunnel: Tunnel | None = None):
    """Fly `n_ticks` sensor ticks in `tunnel` (None: the world's own): (state, Trace of
    n_ticks rows or None)."""
    tunnel = _own(world, tunnel)
    config = with_sensors(config, tunnel.sensors)
    scene, arrays = tunnel.scene, tunnel.arrays
    dt, steps_per_tick, _, _, _ = timing(world, config)
    finish_s = tunnel.length - FINISH_MARGIN

    def physics_step(carry, _):
        d, acc, cmd = carry
        qpos, qvel = d.qpos, d.qvel
        index, s, lateral, clear, tangent = locate(arrays, qpos[:3], acc["index"])
        floor = arrays.floor_z[index]
        ctrl = control(config.controller, qpos[:7], qvel[:6], floor, cmd)
        d = mjx.step(world.mx, d.replace(ctrl=ctrl))
        alive = acc["alive"]
        crashed = alive & (clear < MAV_RADIUS)
        reached = alive & ~crashed & (s >= finish_s)
        live = alive.astype(jnp.float32)
        _, _, yaw = euler_zyx(qpos[3:7])
        delta = yaw - jnp.arctan2(tangent[1], tangent[0])
        head_err = jnp.arctan2(jnp.sin(delta), jnp.cos(delta))
        acc = dict(
            acc, alive=alive & ~crashed & ~reached, crashed=acc["crashed"] | crashed,
            reached=acc["reached"] | reached, time=acc["time"] + live * dt,
            s_max=jnp.where(alive, jnp.maximum(acc["s_max"], s), acc["s_max"]),
            lat2=acc["lat2"] + live * lateral**2, n=acc["n"] + live,
            min_clear=jnp.where(alive, jnp.minimum(acc["min_clear"], clear),
                                acc["min_clear"]),
            head2=acc["head2"] + live * head_err**2,
            # smooth crash proxy: softplus of the intrusion past a 0.2 m margin, unmasked
            soft=acc["soft"] + dt * jax.nn.softplus(10.0 * (MAV_RADIUS + 0.2 - clear)) / 10.0,
            index=index, s_last=s, lat2_all=acc["lat2_all"] + lateral**2,
        )
        return (d, acc, cmd), None

    def tick(state: FlightState, _):
        d, acc = state.d, state.acc
        tick_key = jax.random.fold_in(state.key, state.tick)
        rate, vy = _heading_command(scene, config, params, d.qpos[:7], tick_key)
        cmd = Command(vx=config.vx, vy=vy, altitude=config.altitude, yaw_rate=rate)
        live = acc["alive"].astype(jnp.float32)
        flip = (rate * acc["last_rate"] < 0).astype(jnp.float32)
        acc = dict(acc, rate2=acc["rate2"] + live * rate**2, ticks=acc["ticks"] + live,
                   flips=acc["flips"] + live * flip,
                   last_rate=jnp.where(rate != 0, rate, acc["last_rate"]),
                   drate2=acc["drate2"] + (rate - acc["prev_cmd"]) ** 2, prev_cmd=rate)
        row = None
        if config.trace:
            _, s, lateral, clear, _ = locate(arrays, d.qpos[:3], acc["index"])
            row = Trace(pos=d.qpos[:3], quat=d.qpos[3:7], yaw=euler_zyx(d.qpos[3:7])[2],
                        yaw_rate=rate, s=s, lateral=lateral, clearance=clear,
                        alive=acc["alive"])
        (d, acc, _), _ = lax.scan(physics_step, (d, acc, cmd), None, length=steps_per_tick)
        return state.replace(d=d, acc=acc, tick=state.tick + 1), row

    if config.remat:  # keep only each tick's carry for the backward pass
        tick = jax.checkpoint(tick)
    return lax.scan(tick, state, None, length=n_ticks)


def finish(world, config: FlightConfig, state: FlightState,
           tunnel: Tunnel | None = None) -> Metrics:
    """The episode's metrics from the running sums (`tunnel` as in `advance`)."""
    _, steps, _, tick_dt, _ = timing(world, config)
    finish_s = _own(world, tunnel).length - FINISH_MARGIN
    acc, s0 = state.acc, state.s0
    n = jnp.maximum(acc["n"], 1.0)
    ticks = jnp.maximum(acc["ticks"], 1.0)
    progress = acc["s_max"] - s0
    reached, crashed = acc["reached"], acc["crashed"]
    return Metrics(
        crashed=crashed, reached_end=reached, success=reached & ~crashed, progress=progress,
        progress_frac=jnp.clip(progress / (finish_s - s0), 0.0, 1.0), time=acc["time"],
        rms_lateral=jnp.sqrt(acc["lat2"] / n), min_clearance=acc["min_clear"],
        rms_yaw_rate=jnp.sqrt(acc["rate2"] / ticks),
        sign_flips_per_s=acc["flips"] / (ticks * tick_dt),
        rms_heading_error=jnp.sqrt(acc["head2"] / n), soft_wall=acc["soft"],
        smooth_progress=(acc["s_last"] - s0) / (finish_s - s0),
        # + 1e-12 inside the roots: their gradient at exactly 0 would be NaN
        smooth_lateral=jnp.sqrt(acc["lat2_all"] / jnp.maximum(state.tick * steps, 1) + 1e-12),
        smooth_oscillation=jnp.sqrt(acc["drate2"] / jnp.maximum(state.tick, 1) + 1e-12),
    )


def _check_params(config: FlightConfig, params) -> None:
    expected = methods.get(config.method).params
    if not isinstance(params, expected):
        raise TypeError(f"method {config.method} flies {expected.__name__}, got "
                        f"{type(params).__name__}")


def rollout(world, config: FlightConfig, params, key, tunnel: Tunnel | None = None):
    """One drone's episode in `tunnel` (a `sim.bank.Tunnel`; None: the world's own):
    (Metrics, Trace or None). Pure; jit and vmap it (over tunnels too)."""
    _check_params(config, params)
    check_start(world, config, tunnel)
    tunnel = _own(world, tunnel)
    n_ticks = timing(world, config)[2]
    state = init_state(world, config, key, tunnel)
    state, trace = advance(world, config, params, state, n_ticks, tunnel)
    return finish(world, config, state, tunnel), trace


def broadcast_params(params, n: int):
    """`params` with every traced (scalar) setting repeated along a leading (n,) axis;
    ValueError for one that is neither one value nor one per drone."""
    def per_drone(path, g):
        g = jnp.asarray(g, jnp.float32)
        if g.shape not in ((), (n,)):
            raise ValueError(f"setting {jax.tree_util.keystr(path).lstrip('.')} has shape "
                             f"{g.shape}: give one value, or one per drone ({n},) as the keys")
        return jnp.broadcast_to(g, (n,))
    return jax.tree_util.tree_map_with_path(per_drone, params)


def fly(world, config: FlightConfig, params, keys, tunnels: Tunnel | None = None):
    """`rollout` vmapped over drones: params leaves, keys and `tunnels` (a stacked
    `sim.bank.Tunnel`, one per drone; None: all in the world's own) carry a leading (N,)
    axis. Scalar settings are broadcast to every drone.
    """
    check_start(world, config, tunnels)
    params = broadcast_params(params, keys.shape[0])
    axis = 0 if tunnels is not None else None
    return jax.vmap(lambda p, k, t: rollout(world, config, p, k, t),
                    in_axes=(0, 0, axis))(params, keys, _own(world, tunnels))


def fly_chunked(world, config: FlightConfig, params, keys, chunk_s: float = 5.0,
                progress=None, check_memory: bool = True, tunnels: Tunnel | None = None,
                tunnel: Tunnel | None = None):
    """`fly` run as jitted chunks of `chunk_s` seconds, calling `progress(ticks)` after each.
    `tunnels` (stacked, one per drone) or `tunnel` (one for all) replace the world's own.
    `chunk_s` must be a finite number > 0 (ValueError otherwise); one longer than the
    flight flies it in one chunk.

    Same numbers as `fly` (per-tick keys are folded from the tick count); this is what the
    CLI uses to show a progress bar. Returns (Metrics, Trace or None) on the host.
    With `check_memory`, a flight that cannot fit raises `jaxheading.memory.
    MemoryLimitError` once its chunk is compiled, before any drone's state is allocated.
    """
    from jaxheading.memory import check_fits

    _check_params(config, params)
    if not (is_plain_number(chunk_s) and 0 < chunk_s < math.inf):
        raise ValueError(f"chunk_s must be a finite number of seconds > 0, got {chunk_s!r}")
    if tunnels is not None and tunnel is not None:
        raise ValueError("give tunnels (one per drone) or tunnel (one for all), not both")
    check_start(world, config, tunnels if tunnels is not None else tunnel)
    n = keys.shape[0]
    params = broadcast_params(params, n)
    n_ticks = timing(world, config)[2]
    chunk = max(1, min(n_ticks, int(round(chunk_s * _sensor_hz(config)))))
    axis = 0 if tunnels is not None else None  # None: one tunnel shared by every drone
    tunnels = _own(world, tunnels if tunnels is not None else tunnel)
    init = jax.jit(jax.vmap(lambda k, t: init_state(world, config, k, t), in_axes=(0, axis)))
    shapes = jax.eval_shape(init, keys, tunnels)
    runners = {}  # ticks per call -> compiled vmapped advance (at most two sizes)

    def runner(size):
        if size not in runners:
            runners[size] = jax.jit(jax.vmap(
                lambda g, st, t: advance(world, config, g, st, size, t),
                in_axes=(0, 0, axis))).lower(params, shapes, tunnels).compile()
        return runners[size]

    if check_memory:  # the trace of every tick stays on the host, and is copied once
        trace = runner(chunk).out_info[1]
        row = sum(x.size * x.dtype.itemsize for x in jax.tree.leaves(trace)) / chunk
        check_fits(runner(chunk), n, "drones", host_extra=int(2 * row * n_ticks))
    state = init(keys, tunnels)
    rows, done = [], 0
    while done < n_ticks:
        size = min(chunk, n_ticks - done)
        state, row = runner(size)(params, state, tunnels)
        rows.append(row)
        done += size
        if progress is not None:
            progress(size)
    metrics = jax.jit(jax.vmap(lambda st, t: finish(world, config, st, t),
                               in_axes=(0, axis)))(state, tunnels)
    trace = None
    if config.trace:
        trace = jax.tree.map(lambda *parts: np.concatenate(parts, axis=1), *rows)
    return jax.device_get(metrics), trace
