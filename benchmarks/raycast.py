"""Before/after of the ray caster on one device: `jax.vmap(mjx.ray)` against `cast_scene`.

    python -m benchmarks.raycast [--smoke]

The same rays (a lidar scan: 360 beams; a 160x120 camera frame) from B random poses in
mjolkudd, cast against the tunnel's geoms both ways; median of repeats after a warm-up;
the distances are compared (ties at coplanar seams aside they agree to float32).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import sys
import time

with contextlib.redirect_stdout(sys.stderr):  # mujoco.mjx prints "Failed to import warp"
    from mujoco import mjx

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks._timing import machine, time_calls


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--smoke", action="store_true")
    parser.add_argument("--lidar-batch", type=int, default=1024,
                        help="scans per call (mjx.ray's compile grows with it: >2 min at 4096)")
    parser.add_argument("--camera-batch", type=int, default=256, help="160x120 frames per call")
    args = parser.parse_args(argv)
    from jaxheading.sim.camera import CameraParams, pixel_rays
    from jaxheading.sim.frames import static_data as _static_data
    from jaxheading.sim.lidar import beam_angles, sensor_pose
    from jaxheading.sim.rays import cast_scene, scene_of
    from jaxheading.sim.truth import random_pose
    from jaxheading.sim.tunnel import PRESETS, WALL_GROUP
    from jaxheading.sim.world import CAMERA_OFFSET, make_world

    world = make_world(PRESETS["mjolkudd"])
    d, scene = _static_data(world), scene_of(world)
    groups = tuple(i == WALL_GROUP for i in range(6))
    angles = beam_angles(360)
    lidar = jnp.stack([jnp.cos(angles), jnp.sin(angles), jnp.zeros_like(angles)], -1)
    small = CameraParams(width=40, height=30) if args.smoke else CameraParams()
    camera = pixel_rays(small).reshape(-1, 3)
    cases = [("lidar 360 beams", lidar, 8 if args.smoke else args.lidar_batch),
             (f"camera {small.width}x{small.height}", camera,
              2 if args.smoke else args.camera_batch)]
    rows = []
    for name, body_dirs, batch in cases:
        qpos = jax.vmap(lambda k: random_pose(world, k))(
            jax.random.split(jax.random.key(0), batch))

        def rays(q, dirs=body_dirs):
            origin, rot = sensor_pose(q, CAMERA_OFFSET)
            return origin, dirs @ rot.T

        def before(q):
            o, v = rays(q)
            t, _ = jax.vmap(lambda u: mjx.ray(world.mx, d, o, u, geomgroup=groups,
                                              bodyexclude=world.mav_body))(v)
            return jnp.where(t < 0, jnp.inf, t)

        def after(q):
            return cast_scene(scene, *rays(q))[0]

        out = {}
        for label, fn in (("mjx.ray", before), ("cast_scene", after)):
            f = jax.jit(jax.vmap(fn))
            call = lambda f=f, q=qpos: jax.block_until_ready(f(q))
            t0 = time.perf_counter()
            call()  # compile and warm up
            print(f"{name} {label}: compiled and ran once in {time.perf_counter() - t0:.1f} s",
                  file=sys.stderr, flush=True)
            t = time_calls(call, min_time=0.5, min_reps=5)["median_s"]
            out[label] = (t, np.asarray(f(qpos)))
        a, b = out["mjx.ray"][1], out["cast_scene"][1]
        both = np.isfinite(a) & np.isfinite(b)
        n_rays = batch * body_dirs.shape[0]
        rows.append({"case": name, "batch": batch, "rays": n_rays,
                     "mjx_ray_s": out["mjx.ray"][0], "cast_scene_s": out["cast_scene"][0],
                     "speedup": out["mjx.ray"][0] / out["cast_scene"][0],
                     "max_abs_diff_m": float(np.abs(a - b)[both].max()),
                     "hit_agreement": float(np.mean(np.isfinite(a) == np.isfinite(b)))})
        print(json.dumps(rows[-1]), flush=True)
    print(json.dumps(machine()))
    print("\n| case | batch | mjx.ray Grays/s | cast_scene Grays/s | speedup | max diff m |")
    print("|---|---:|---:|---:|---:|---:|")
    for r in rows:
        print(f"| {r['case']} | {r['batch']} | {r['rays'] / r['mjx_ray_s'] / 1e9:.3f} | "
              f"{r['rays'] / r['cast_scene_s'] / 1e9:.3f} | {r['speedup']:.2f} | "
              f"{r['max_abs_diff_m']:.1e} |")


if __name__ == "__main__":
    main()
