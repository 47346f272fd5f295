"""Closed-loop wall time against tunnel length: the same cross-section, 30 m and 600 m.

    python -m benchmarks.tunnel_length [--lengths 30,600] [--repeats 5] [--smoke]

The tunnel is mjolkudd's (3.5 x 3 m, S amplitude 1.5 m every 30 m, 2 m wall boxes)
continued to each length. Two flights per length, as in the issue that asked for culling:
the lidar method with 64 drones for 20 s and the contour camera (160x120) with 8 drones
for 10 s. Reported per flight: compile time, run time (the median of `--repeats` calls
after compiling, the lengths interleaved call by call: single calls on a shared 2-core
host spread by up to 1.5x), XLA's
memory for the compiled flight (arguments + outputs + temporaries), and the run-time
ratio of each length to the first. Markdown on stdout, progress on stderr.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import sys
import time

with contextlib.redirect_stdout(sys.stderr):  # mujoco.mjx prints "Failed to import warp"
    from mujoco import mjx  # noqa: F401

import jax
import numpy as np

from benchmarks._timing import machine, progress


def _compiled_flight(world, method: str, drones: int, duration: float):
    """(call, compile s, XLA's memory in bytes) of one jitted flight on fixed keys."""
    from jaxheading.methods import default_params
    from jaxheading.sim.rollout import FlightConfig, fly

    config = FlightConfig(method=method, duration=duration)
    params = default_params(method)
    keys = jax.random.split(jax.random.key(0), drones)
    t0 = time.perf_counter()
    compiled = jax.jit(lambda k: fly(world, config, params, k)).lower(keys).compile()
    compile_s = time.perf_counter() - t0
    m = compiled.memory_analysis()
    memory = None if m is None else int(m.argument_size_in_bytes + m.output_size_in_bytes
                                        + m.temp_size_in_bytes)
    return (lambda: jax.block_until_ready(compiled(keys))), compile_s, memory


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--lengths", default="30,600", help="tunnel lengths, m")
    parser.add_argument("--smoke", action="store_true", help="tiny flights (a test)")
    parser.add_argument("--repeats", type=int, default=5, help="timed calls per flight")
    parser.add_argument("--json", help="also write the rows here")
    args = parser.parse_args(argv)
    from jaxheading.sim.tunnel import PRESETS
    from jaxheading.sim.world import make_world

    lengths = [float(x) for x in args.lengths.split(",")]
    flights = [("lidar", 64, 20.0), ("contour", 8, 10.0)]
    if args.smoke:
        flights = [("lidar", 2, 0.5), ("contour", 1, 0.2)]
    rows, calls = [], []
    for length in lengths:
        spec = dataclasses.replace(PRESETS["mjolkudd"], length=length)
        world = make_world(spec)
        for method, drones, duration in flights:
            progress(f"{length:g} m, {method}: {drones} drones x {duration:g} s: compiling")
            call, compile_s, memory = _compiled_flight(world, method, drones, duration)
            rows.append(dict(length_m=length, method=method, drones=drones,
                             duration_s=duration, geoms=int(world.model.ngeom),
                             compile_s=compile_s, memory_bytes=memory, runs_s=[]))
            calls.append(call)
    # the lengths' calls interleaved, round by round, so that a drift of the host's speed
    # (seen at 1.5x within minutes on a shared 2-core machine) falls on every length alike
    for i in range(max(1, args.repeats)):
        for row, call in zip(rows, calls, strict=True):
            t0 = time.perf_counter()
            metrics, _ = call()
            row["runs_s"].append(time.perf_counter() - t0)
            row.update(success=int(metrics.success.sum()),
                       progress_m=float(metrics.progress.mean()))
        progress(f"round {i + 1}: " + ", ".join(f"{r['runs_s'][-1]:.1f}" for r in rows))
    for row in rows:
        row["run_s"] = float(np.median(row["runs_s"]))
    first = {r["method"]: r["run_s"] for r in rows if r["length_m"] == lengths[0]}
    env = machine()
    print(f"- date {env['date_utc']}; {env['cpu_model'] or env['processor']}, "
          f"{env['cpu_count']} cores; jax {jax.__version__} on {jax.devices()[0].platform}")
    print("\n| flight | length m | geoms | compile s | run s | ratio to first | memory MB "
          "| through |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|")
    for r in rows:
        mem = "–" if r["memory_bytes"] is None else f"{r['memory_bytes'] / 1e6:.0f}"
        print(f"| {r['method']} {r['drones']} x {r['duration_s']:g} s | {r['length_m']:g} | "
              f"{r['geoms']} | {r['compile_s']:.1f} | {r['run_s']:.1f} | "
              f"{r['run_s'] / first[r['method']]:.2f} | {mem} | {r['success']}/{r['drones']} |")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(dict(machine=env, rows=rows), f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
