"""A closed loop's time and where it goes: `sim.rollout.fly` on mjolkudd, timed, then its
device time by kernel (`_timing.kernel_profile`), and optionally `mjx.step` alone.

    python -m benchmarks.loop_profile [--method lidar] [--batches 65536] [--profile 65536]
                                      [--physics] [--duration 2] [--out DIR] [--hlo FILE]

The flight is `benchmarks.raycast --loops`' (2 s episodes, the same keys per batch);
each batch's per-drone progress is saved in `--out` so that two trees (a before and an
after) can be compared. `--physics` also times `mjx.step` alone on the same drones, for
as many steps as the flight. JSON lines on stdout, then the kernel table.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import sys
import time
from pathlib import Path

with contextlib.redirect_stdout(sys.stderr):  # mujoco.mjx prints "Failed to import warp"
    from mujoco import mjx

import jax
import numpy as np
from jax import lax

from benchmarks._timing import kernel_profile, print_kernel_table, time_calls
from benchmarks.sim import make_keys


def main(argv=None):
    from jaxheading.params import default_params
    from jaxheading.sim.camera import CameraParams
    from jaxheading.sim.rollout import FlightConfig, fly, init_state, timing
    from jaxheading.sim.tunnel import PRESETS
    from jaxheading.sim.world import make_world

    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--method", default="lidar", help="lidar, contour, depth, ...")
    p.add_argument("--batches", default="65536", help="comma-separated drone counts")
    p.add_argument("--profile", type=int, default=0, help="drones of the profiled call")
    p.add_argument("--physics", action="store_true", help="also time mjx.step alone")
    p.add_argument("--duration", type=float, default=2.0, help="s per episode")
    p.add_argument("--min-time", type=float, default=1.0, help="s of repeats per case")
    p.add_argument("--out", default=None, help="folder for the progress arrays")
    p.add_argument("--hlo", default=None, help="file for the compiled flight's HLO text")
    args = p.parse_args(argv)
    world = make_world(PRESETS["mjolkudd"])
    camera = {} if args.method == "lidar" else {"camera": CameraParams(width=160, height=120)}
    config = FlightConfig(method=args.method, duration=args.duration, **camera)
    _, steps_per_tick, n_ticks, _, _ = timing(world, config)
    steps = steps_per_tick * n_ticks
    flight = jax.jit(lambda k: fly(world, config, default_params(args.method), k)[0].progress)

    def timed(name, fn, arg, batch):
        t0 = time.perf_counter()
        out = jax.block_until_ready(fn(arg))
        compile_s = time.perf_counter() - t0
        t = time_calls(lambda: jax.block_until_ready(fn(arg)), min_time=args.min_time,
                       min_reps=3)["median_s"]
        print(json.dumps({"name": name, "batch": batch, "s": t, "compile_s": compile_s,
                          "drone_steps_per_s": batch * steps / t,
                          "device": jax.devices()[0].device_kind}), flush=True)
        return out

    for batch in (int(b) for b in args.batches.split(",")):
        keys = make_keys(0, batch)
        progress = timed(f"{args.method} loop", flight, keys, batch)
        if args.hlo:  # what the profile's fusion names stand for
            Path(args.hlo).write_text(flight.lower(keys).compile().as_text())
        if args.out:
            Path(args.out).mkdir(parents=True, exist_ok=True)
            np.save(Path(args.out) / f"progress_{args.method}_{batch}.npy", np.asarray(progress))
        if args.physics:
            data = jax.jit(jax.vmap(lambda k: init_state(world, config, k).d))(keys)
            step = jax.vmap(lambda d: mjx.step(world.mx, d))

            def physics(d, step=step):
                return lax.scan(lambda d, _: (step(d), None), d, None, length=steps)[0]

            physics = jax.jit(lambda d, physics=physics: physics(d).qpos.sum())
            timed("mjx.step alone", physics, data, batch)
    if args.profile:
        keys = make_keys(0, args.profile)
        rows = kernel_profile(lambda: jax.block_until_ready(flight(keys)), 1,
                              Path(args.out or "/tmp") / f"profile_{args.method}", top=25)
        print_kernel_table(rows, f"{args.method} loop, {args.profile} drones")


if __name__ == "__main__":
    main()
