"""Ray casters on one device, same run: every geom (the brute-force baseline) against the
culled cells of `sim.rays.cast_scene`, in a 30 m and a 600 m tunnel; optionally `mjx.ray`.

    python -m benchmarks.raycast [--smoke] [--lengths 30,600] [--mjx]

The tunnel is mjolkudd's cross-section continued to each length. The same rays (a lidar
scan: 360 beams; a camera frame) from B random poses, cast every way; median of repeats
after a warm-up. Distances are compared with the brute-force cast (ties at coplanar seams
aside they agree to float32). Markdown on stdout, progress on stderr.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import sys
import time

with contextlib.redirect_stdout(sys.stderr):  # mujoco.mjx prints "Failed to import warp"
    from mujoco import mjx

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks._timing import machine, progress, time_calls


def cast_every_geom(scene, origin, dirs):
    """The caster before culling: each ray against every box and capsule of the scene."""
    from jaxheading.sim.rays import _listed_hits

    boxes = jnp.arange(scene.box_pos.shape[0], dtype=jnp.int32)
    caps = jnp.arange(scene.cap_pos.shape[0], dtype=jnp.int32)
    t, _ = _listed_hits(scene, boxes, caps, origin, dirs)
    return t


def _casters(world, scene, body_dirs, with_mjx: bool) -> dict:
    """name -> function of a pose (qpos) that casts `body_dirs` from its camera."""
    from jaxheading.sim.lidar import sensor_pose
    from jaxheading.sim.rays import cast_scene
    from jaxheading.sim.tunnel import WALL_GROUP
    from jaxheading.sim.world import CAMERA_OFFSET

    def rays(q):
        origin, rot = sensor_pose(q, CAMERA_OFFSET)
        return origin, body_dirs @ rot.T

    fns = {"every geom": lambda q: cast_every_geom(scene, *rays(q)),
           "culled": lambda q: cast_scene(scene, *rays(q))[0]}
    if with_mjx:
        full = mjx.put_model(world.model)
        d = mjx.make_data(full)
        groups = tuple(i == WALL_GROUP for i in range(6))

        def by_mjx(q):
            o, v = rays(q)
            t, _ = jax.vmap(lambda u: mjx.ray(full, d, o, u, geomgroup=groups))(v)
            return jnp.where(t < 0, jnp.inf, t)

        fns["mjx.ray"] = by_mjx
    return fns


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--smoke", action="store_true")
    parser.add_argument("--lengths", default="30,600", help="tunnel lengths, m")
    parser.add_argument("--lidar-batch", type=int, default=1024, help="scans per call")
    parser.add_argument("--camera-batch", type=int, default=64, help="frames per call")
    parser.add_argument("--camera", default="160x120", help="frame size WxH")
    parser.add_argument("--mjx", action="store_true",
                        help="also vmap(mjx.ray) (its compile grows with the batch)")
    parser.add_argument("--min-time", type=float, default=1.0, help="s of repeats per case")
    args = parser.parse_args(argv)
    from jaxheading.sim.camera import CameraParams, pixel_rays
    from jaxheading.sim.lidar import beam_angles
    from jaxheading.sim.rays import scene_of, scene_size
    from jaxheading.sim.truth import random_pose
    from jaxheading.sim.tunnel import PRESETS
    from jaxheading.sim.world import make_world

    width, height = (int(v) for v in args.camera.split("x"))
    angles = beam_angles(360)
    lidar = jnp.stack([jnp.cos(angles), jnp.sin(angles), jnp.zeros_like(angles)], -1)
    small = CameraParams(width=40, height=30) if args.smoke else \
        CameraParams(width=width, height=height)
    camera = pixel_rays(small).reshape(-1, 3)
    cases = [("lidar 360 beams", lidar, 8 if args.smoke else args.lidar_batch),
             (f"camera {small.width}x{small.height}", camera,
              2 if args.smoke else args.camera_batch)]
    rows = []
    for length in (float(x) for x in args.lengths.split(",")):
        world = make_world(dataclasses.replace(PRESETS["mjolkudd"], length=length))
        scene = scene_of(world)
        size = scene_size(world)
        for name, body_dirs, batch in cases:
            qpos = jax.vmap(lambda k, w=world: random_pose(w, k))(
                jax.random.split(jax.random.key(0), batch))
            fns = _casters(world, scene, body_dirs, args.mjx)
            out = {}
            for label, fn in fns.items():
                f = jax.jit(jax.vmap(fn))
                call = lambda f=f, q=qpos: jax.block_until_ready(f(q))
                t0 = time.perf_counter()
                call()  # compile and warm up
                progress(f"{length:g} m {name} {label}: compiled and ran once in "
                         f"{time.perf_counter() - t0:.1f} s")
                t = time_calls(call, min_time=args.min_time, min_reps=3)["median_s"]
                out[label] = (t, np.asarray(f(qpos)))
            base = out["every geom"][1]
            n_rays = batch * body_dirs.shape[0]
            for label, (t, dist) in out.items():
                both = np.isfinite(base) & np.isfinite(dist)
                diff = np.abs(base[both] - dist[both]).max(initial=0)
                rows.append({"length_m": length, "case": name, "batch": batch,
                             "boxes": size[0], "listed": size[3], "caster": label,
                             "rays_per_s": n_rays / t, "seconds": t,
                             "max_abs_diff_m": float(diff),
                             "hit_agreement": float(np.mean(np.isfinite(base)
                                                            == np.isfinite(dist)))})
                progress(json.dumps(rows[-1]))
    env = machine()
    print(f"- date {env['date_utc']}; {env['cpu_model'] or env['processor']}, "
          f"{env['cpu_count']} cores; jax {jax.__version__} on {jax.devices()[0].device_kind}")
    print("\n| tunnel m | case | batch | caster | boxes tested per ray | Mrays/s "
          "| vs every geom | max diff m | same hit/miss |")
    print("|---:|---|---:|---|---:|---:|---:|---:|---:|")
    for r in rows:
        base = next(b for b in rows if b["length_m"] == r["length_m"]
                    and b["case"] == r["case"] and b["caster"] == "every geom")
        tested = r["listed"] if r["caster"] == "culled" else r["boxes"]
        print(f"| {r['length_m']:g} | {r['case']} | {r['batch']} | {r['caster']} | {tested} | "
              f"{r['rays_per_s'] / 1e6:.1f} | {r['rays_per_s'] / base['rays_per_s']:.2f} | "
              f"{r['max_abs_diff_m']:.1e} | {r['hit_agreement']:.4f} |")


if __name__ == "__main__":
    main()
