"""Sweep throughput against the number of local devices, at a fixed batch per device.

    python -m benchmarks.scaling                        # N = 1, 2, 4, 8 (as many as exist)
    python -m benchmarks.scaling --per-device 256 --duration 20 --out scaling.json
    XLA_FLAGS=--xla_force_host_platform_device_count=4 \\
        python -m benchmarks.scaling --quick            # smoke test on forced CPU devices

For each N, one `BatchRunner` over `jax.devices()[:N]` flies N x `--per-device` sweep
episodes (grid gains, common episode keys) per call, exactly as `train.sweep` flies a
chunk: inputs placed with the runner's `NamedSharding`, metrics copied back to the host.
The first call compiles and is not timed; then the median call over `--min-time` s and
`--min-reps` calls. Scaling efficiency = throughput(N) / (N x throughput(1)): 1.0 is
perfect weak scaling. Forced CPU devices share the host's cores, so their efficiency
says nothing about GPUs: use that mode only to check that the script runs.
"""

from __future__ import annotations

import argparse
import json
import os
import time

import jax
import numpy as np

from benchmarks._timing import machine, progress, time_calls
from jaxheading.params import default_params
from jaxheading.sim.rollout import FlightConfig
from jaxheading.sim.tunnel import parse_tunnel
from jaxheading.sim.world import make_world
from jaxheading.train.batch import BatchRunner
from jaxheading.train.space import decode, grid_points
from jaxheading.train.sweep import episode_keys


def device_counts(available: int, wanted=(1, 2, 4, 8)) -> list[int]:
    """The wanted device counts that exist here (always at least 1)."""
    return [n for n in wanted if n <= available] or [1]


def sweep_batch(method: str, size: int, seed: int):
    """`size` sweep work items: an 8x8 grid's gains, cells slowest, on common episodes."""
    u = grid_points(8, 8)
    cell = np.arange(size) % len(u)
    keys = episode_keys(seed, size)
    return decode(default_params(method), u[cell]), keys


def measure(world, config, devices, per_device: int, min_time: float, min_reps: int,
            seed: int) -> dict:
    """Episodes/s of one runner over `devices`, compile excluded."""
    n = len(devices)
    size = n * per_device
    runner = BatchRunner(world, config, size, devices)
    gains, keys = sweep_batch(config.method, size, seed)
    t0 = time.perf_counter()
    runner(gains, keys)  # compile (and a first run): not timed
    compile_s = time.perf_counter() - t0
    timing = time_calls(lambda: runner(gains, keys), min_time, min_reps)  # returns host data
    return {"devices": n, "episodes": size, "compile_s": compile_s, **timing,
            "episodes_per_s": size / timing["median_s"]}


def add_efficiency(rows: list[dict]) -> list[dict]:
    """Scaling efficiency against the one-device row: thr(N) / (N thr(1))."""
    base = next(r for r in rows if r["devices"] == 1)["episodes_per_s"]
    return [{**r, "efficiency": r["episodes_per_s"] / (r["devices"] * base)} for r in rows]


def print_report(env: dict, rows: list[dict]) -> None:
    print("# Sweep scaling over local devices")
    print()
    print(f"- date (UTC): {env['date_utc']}")
    cpu = env["cpu_model"] or env["processor"]
    print(f"- machine: {cpu}, {env['cpu_count']} CPUs, {env['platform']}")
    print(f"- jax {env['jax']}, jaxlib {env['jaxlib']}; backend {env['jax_backend']}, "
          f"{len(env['jax_devices'])} devices ({env['jax_device_kind']})")
    if env["xla_flags"]:
        print(f"- XLA_FLAGS: {env['xla_flags']}")
    if env["loadavg_start"] is not None:
        print(f"- load average at start: {', '.join(f'{x:.2f}' for x in env['loadavg_start'])}")
    print(f"- tunnel {env['tunnel']}, method {env['method']}, {env['duration']:g} s episodes, "
          f"{env['per_device']} episodes per device per call")
    print(f"- timing: median call over >= {env['min_time']:g} s and >= {env['min_reps']} "
          f"calls, after an untimed compile call")
    print()
    print("| devices | episodes / call | median s | episodes/s | efficiency | compile s |")
    print("|---:|---:|---:|---:|---:|---:|")
    for r in rows:
        print(f"| {r['devices']} | {r['episodes']} | {r['median_s']:.3f} | "
              f"{r['episodes_per_s']:.1f} | {r['efficiency']:.2f} | {r['compile_s']:.1f} |")
    print()


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--tunnel", default="mjolkudd")
    parser.add_argument("--method", default="lidar", choices=("lidar", "depth", "contour"))
    parser.add_argument("--per-device", type=int, default=64, help="episodes per device")
    parser.add_argument("--duration", type=float, default=10.0, help="s per episode")
    parser.add_argument("--devices", default="1,2,4,8",
                        help="device counts to try, those beyond what exists are skipped")
    parser.add_argument("--min-time", type=float, default=5.0)
    parser.add_argument("--min-reps", type=int, default=3)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--quick", action="store_true",
                        help="a smoke test: straight tunnel, 2 episodes per device, 1 s, 1 rep")
    parser.add_argument("--out", metavar="FILE.json")
    args = parser.parse_args(argv)
    if args.quick:
        args.tunnel, args.per_device, args.duration = "straight", 2, 1.0
        args.min_time, args.min_reps = 0.0, 1
    env = {**machine(), "tunnel": args.tunnel, "method": args.method,
           "duration": args.duration, "per_device": args.per_device,
           "min_time": args.min_time, "min_reps": args.min_reps,
           "loadavg_start": list(os.getloadavg()) if hasattr(os, "getloadavg") else None}
    counts = device_counts(len(jax.devices()), [int(v) for v in args.devices.split(",")])
    world = make_world(parse_tunnel(args.tunnel))
    config = FlightConfig(method=args.method, duration=args.duration)
    rows = []
    for n in counts:
        progress(f"{n} device(s): {n * args.per_device} episodes per call")
        rows.append(measure(world, config, jax.devices()[:n], args.per_device, args.min_time,
                            args.min_reps, args.seed))
    rows = add_efficiency(rows)
    print_report(env, rows)
    if args.out:
        with open(args.out, "w") as handle:
            json.dump({"environment": env, "rows": rows}, handle, indent=1)
        progress(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
