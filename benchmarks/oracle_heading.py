"""What heading regulation alone can do: a perfect camera estimate flown kinematically.

An ideal estimator reads the truth itself, the image x of the farthest visible centreline
point (`sim.truth`), every camera tick (20 Hz); the paper's mapping turns it into a yaw
rate, -(sx / W - 0.5) / beta clipped at the rate limit; the MAV is a unicycle at the
paper's 0.5 m/s, held 1 m above the floor, with no lag, no noise and no crash. Its lateral RMS
about the centreline is a floor for every camera method that estimates this target with
this mapping: a real estimate and the real dynamics only add to it. "would crash" counts
the flights that come closer than the MAV's radius to a surface (the unicycle flies on).
Flown on the held-out tunnels of a family, with the starts of `sim.rollout` (0.3 m offset,
0.3 rad yaw error at most). `--lookahead L` also flies the pure-pursuit target
`sim.truth.pursuit_x_in` (the centreline point L m ahead) the same way.

    python -m benchmarks.oracle_heading [--family mixed] [--tunnels 16] [--beta 2.5 1.25]
        [--lookahead 1 2 4]
"""

from __future__ import annotations

import argparse
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np

from jaxheading.rate import MAX_YAW_RATE
from jaxheading.runtime.schema import PAPER
from jaxheading.sim.bank import make_bank, pick
from jaxheading.sim.camera import CameraParams
from jaxheading.sim.families import load_family, seeds
from jaxheading.sim.metrics import locate
from jaxheading.sim.truth import centreline_of, farthest_visible_x_in, pursuit_x_in
from jaxheading.sim.tunnel import MAV_RADIUS

TICK = 1.0 / PAPER.camera_hz  # s


def fly(line, tunnel, camera, beta, start, yaw0, n_ticks, lookahead=None):
    """Lateral offsets, arc lengths and clearances to the nearest surface (n_ticks,) m of
    one oracle flight."""
    arrays = tunnel.arrays

    def tick(carry, _):
        pos, yaw, index = carry
        qpos = jnp.concatenate([pos, jnp.array([jnp.cos(yaw / 2), 0.0, 0.0, jnp.sin(yaw / 2)])])
        x, ok = (farthest_visible_x_in(line, tunnel.scene, camera, qpos) if lookahead is None
                 else pursuit_x_in(line, camera, qpos, lookahead))
        rate = jnp.clip(-(x / camera.width - 0.5) / beta, -MAX_YAW_RATE, MAX_YAW_RATE)
        rate = jnp.where(ok, rate, 0.0)
        step = PAPER.vx * TICK * jnp.array([jnp.cos(yaw), jnp.sin(yaw), 0.0])
        pos, yaw = pos + step, yaw + rate * TICK
        pos = pos.at[2].set(arrays.floor_z[index] + PAPER.altitude)  # the altitude hold
        index, s, lateral, clear, _ = locate(arrays, pos, index)
        return (pos, yaw, index), (lateral, s, clear)

    index0 = jnp.int32(10)
    return jax.lax.scan(tick, (start, yaw0, index0), None, length=n_ticks)[1]


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--family", default="mixed")
    parser.add_argument("--tunnels", type=int, default=16)
    parser.add_argument("--starts", type=int, default=4, help="per tunnel")
    parser.add_argument("--beta", type=float, nargs="+", default=[2.5, 1.25])
    parser.add_argument("--lookahead", type=float, nargs="*", default=[],
                        help="also fly pure pursuit of the centreline point this far ahead (m)")
    args = parser.parse_args(argv)
    family = load_family(args.family)
    bank = make_bank(family, seeds(family, "heldout", args.tunnels))
    camera = CameraParams()
    rng = np.random.default_rng(0)
    print("| target | beta | tunnels | flights | lateral RMS m (mean) | worst flight |"
          " flights <= 0.25 m | would crash |\n|---|---:|---:|---:|---:|---:|---:|---:|")
    targets = [None] + list(args.lookahead)
    for target, beta in [(t, b) for t in targets for b in args.beta]:
        rms, crash = [], []
        for t, world in enumerate(bank.worlds):
            line = centreline_of(world)
            tunnel = pick(bank.tunnels, t)
            meta = world.meta
            n_ticks = int((meta.length - 3.0) / (PAPER.vx * TICK))
            run = jax.jit(functools.partial(fly, line, tunnel, camera, beta, n_ticks=n_ticks,
                                            lookahead=target))
            for _ in range(args.starts):
                i = 10  # 1 m in, as `sim.rollout`'s start
                offset, yaw_err = rng.uniform(-0.3, 0.3), rng.uniform(-0.3, 0.3)
                start = meta.centre[i] + offset * meta.normal[i] + np.array([0, 0, PAPER.altitude])
                yaw0 = math.atan2(meta.tangent[i, 1], meta.tangent[i, 0]) + yaw_err
                lateral, s, clear = jax.device_get(run(jnp.asarray(start, jnp.float32),
                                                       jnp.float32(yaw0)))
                inside = s < meta.length - 3.0
                rms.append(float(np.sqrt(np.mean(lateral[inside] ** 2))))
                crash.append(bool(np.any(clear[inside] < MAV_RADIUS)))
        rms = np.asarray(rms)
        name = "farthest visible" if target is None else f"centreline {target:g} m ahead"
        print(f"| {name} | {beta:g} | {args.tunnels} | {len(rms)} | {rms.mean():.3f} | "
              f"{rms.max():.3f} | {np.mean(rms <= 0.25):.0%} | {np.mean(crash):.0%} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
