"""Ray casters on one device, same run: `sim.rays.cast_scene` in one pass over every geom
(brute force in XLA; the kernel's tree of bounds culls) against its culled cells, in a
30 m and a 600 m tunnel; optionally `mjx.ray`. Each with the box test in XLA and, where
asked, in the Pallas kernel (`sim.ray_kernel`).

    python -m benchmarks.raycast [--smoke] [--lengths 30,600] [--kernels xla,pallas] [--mjx]
    python -m benchmarks.raycast --box-test              # the box test alone, per variant
    python -m benchmarks.raycast --loops lidar=65536,contour=1024 --kernels xla,pallas

The tunnel is mjolkudd's cross-section continued to each length. The same rays (a lidar
scan: 360 beams; a camera frame) from B random poses, cast every way; median of repeats
after a warm-up (`--in-flight K`: K casts dispatched per wait, the time divided by K).
Distances are compared with the first caster (ties at coplanar seams aside they agree to
float32). A batch of 0 skips a case. `--box-test` times the rays x boxes test alone (every
box, or `--box-list home`), XLA against the kernel's variants (`--variants` picks some).
The camera's rays are cast in the camera's tile order (`sim.camera.TILE`; `--tile 1x1`:
rows). `--profile CASTER` prints that caster's device time by kernel per case.
`--loops` flies closed loops once per kernel with the same keys. Markdown on stdout,
progress on stderr.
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

from benchmarks._timing import kernel_profile, machine, print_kernel_table, progress, time_calls


def _casters(world, scene, body_dirs, with_mjx: bool, kernels=("xla",)) -> dict:
    """name -> function of a pose (qpos) that casts `body_dirs` from its camera."""
    from jaxheading.sim.lidar import sensor_pose
    from jaxheading.sim.rays import cast_scene, narrow_matmul
    from jaxheading.sim.tunnel import WALL_GROUP
    from jaxheading.sim.world import CAMERA_OFFSET

    def rays(q):
        origin, rot = sensor_pose(q, CAMERA_OFFSET)
        return origin, narrow_matmul(body_dirs, rot.T)  # float32: TF32 would unnormalise

    fns = {}
    for k in kernels:
        tag = "" if k == "xla" else f" ({k})"
        for route, name in (("every", "every geom"), ("cells", "culled")):
            fns[name + tag] = lambda q, k=k, r=route: cast_scene(
                scene, *rays(q), kernel=k, route=r)[0]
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


BOX_TEST_VARIANTS = {  # name -> cast_boxes keywords (None: XLA's fused test)
    "xla": None,
    "pallas (default block)": {},
    "pallas, 32 rays / 1 warp": {"block": 32},
    "pallas, every box's bounds (no groups)": {"group": 1},
    "pallas, groups of 4": {"group": 4},
    "pallas, groups of 16": {"group": 16},
    "pallas, no bounds skip": {"skip": False},
    "pallas, the nodes' bounds alone (none per box)": {"box_bounds": False},
    "pallas, 64 rays / 1 warp": {"block": 64, "warps": 1},
    "pallas, 64 rays / 2 warps": {"block": 64, "warps": 2},
    "pallas, 128 rays / 4 warps": {"block": 128, "warps": 4},
    "pallas, the tree": {"walk": "tree"},
    "pallas, the sweep": {"walk": "sweep"},
    "pallas, the sweep from the list's start": {"walk": "sweep", "from_start": True},
    "pallas, the sweep without stops (every group each way)": {"walk": "sweep", "stops": False},
}


def box_test_rows(scene, boxes, body_dirs, qpos, min_time, names=None):
    """The rays x boxes test alone (no capsules, no culling) for each variant (of `names`;
    None: all): the listed boxes `boxes` (L,) against `body_dirs` from the camera at each
    pose of `qpos`. Distances are compared with the first variant run."""
    from jaxheading.sim import ray_kernel
    from jaxheading.sim.lidar import sensor_pose
    from jaxheading.sim.rays import EXACT, _box_hits, _nearest
    from jaxheading.sim.world import CAMERA_OFFSET

    box = (scene.box_pos[boxes], scene.box_rot[boxes], scene.box_half[boxes],
           scene.live[boxes])
    origin, rot = jax.vmap(lambda q: sensor_pose(q, CAMERA_OFFSET))(qpos)
    dirs = jnp.einsum("nj,bij->bni", body_dirs, rot, precision=EXACT)

    def variant(kw):
        if kw is None:
            return lambda o, v: _nearest(_box_hits(*box, o, v))[0]
        return lambda o, v: ray_kernel.cast_boxes(*box, o, v, EXACT, **kw)[0]

    out, base = {}, None
    for name, kw in BOX_TEST_VARIANTS.items():
        if names is not None and name not in names:
            continue
        f = jax.jit(jax.vmap(variant(kw)))
        call = lambda f=f: jax.block_until_ready(f(origin, dirs))
        call()
        t = time_calls(call, min_time=min_time, min_reps=3)["median_s"]
        res = np.asarray(f(origin, dirs))
        if base is None:
            base = res
        # a hit one side misses counts as inf
        both = np.isfinite(base) & np.isfinite(res)
        diff = float(np.where(np.isfinite(base) == np.isfinite(res), np.abs(
            np.where(both, base, 0) - np.where(both, res, 0)), np.inf).max())
        out[name] = (t, diff)
        progress(f"box test {name}: {t * 1e6:.0f} us, max diff {diff:.1e} m")
    return out


def loop_rows(batches: dict, duration: float, min_time: float, kernels) -> list[dict]:
    """Closed loops on mjolkudd (`sim.rollout.fly`), once per box-test kernel, same keys:
    drone-steps/s and how far the flights differ (progress, m). The kernel is switched by
    `ray_kernel.RAY_KERNEL`, which `sim.rays` reads when a flight is traced."""
    from benchmarks.sim import make_keys
    from jaxheading.params import default_params
    from jaxheading.sim import ray_kernel
    from jaxheading.sim.camera import CameraParams
    from jaxheading.sim.rollout import FlightConfig, fly
    from jaxheading.sim.tunnel import PRESETS
    from jaxheading.sim.world import make_world

    world = make_world(PRESETS["mjolkudd"])
    rows = []
    for method, batch in batches.items():
        camera = {} if method == "lidar" else {"camera": CameraParams(width=160, height=120)}
        config = FlightConfig(method=method, duration=duration, **camera)
        keys = make_keys(0, batch)
        steps = int(round(duration / 0.01))
        progress_by = {}
        for kernel in kernels:
            ray_kernel.RAY_KERNEL = kernel
            f = jax.jit(lambda k, c=config, m=method: fly(world, c, default_params(m), k)[0])
            t0 = time.perf_counter()
            out = jax.block_until_ready(f(keys))
            compile_s = time.perf_counter() - t0
            t = time_calls(lambda f=f, k=keys: jax.block_until_ready(f(k)), min_time=min_time,
                           min_reps=3)["median_s"]
            progress_by[kernel] = np.asarray(out.progress)
            diff = float(np.abs(progress_by[kernel] - progress_by[kernels[0]]).max())
            rows.append({"loop": method, "batch": batch, "kernel": kernel,
                         "drone_steps_per_s": batch * steps / t, "seconds": t,
                         "compile_s": compile_s, "max_progress_diff_m": diff,
                         "mean_progress_m": float(progress_by[kernel].mean())})
            progress(json.dumps(rows[-1]))
    ray_kernel.RAY_KERNEL = "auto"
    return rows


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--smoke", action="store_true")
    parser.add_argument("--lengths", default="30,600", help="tunnel lengths, m")
    parser.add_argument("--lidar-batch", type=int, default=1024, help="scans per call")
    parser.add_argument("--camera-batch", type=int, default=64, help="frames per call")
    parser.add_argument("--camera", default="160x120", help="frame size WxH")
    parser.add_argument("--mjx", action="store_true",
                        help="also vmap(mjx.ray) (its compile grows with the batch)")
    parser.add_argument("--kernels", default="xla",
                        help="box-test kernels to time, of xla,pallas (the baseline is xla)")
    parser.add_argument("--box-test", action="store_true",
                        help="time the rays x boxes test alone, XLA against the kernel's "
                             "variants (GPU only)")
    parser.add_argument("--loops", default="",
                        help="closed loops to time per kernel instead, e.g. "
                             "lidar=65536,contour=1024 (2 s episodes on mjolkudd)")
    parser.add_argument("--box-list", choices=("every", "home"), default="every",
                        help="the box test's list: every box (what a GPU casts) or the "
                             "middle cell's home list")
    parser.add_argument("--variants", default="",
                        help="box-test variants to run, by name, separated by ';' "
                             "(default: all; the first run is the distances' reference)")
    parser.add_argument("--tile", default="",
                        help="order the camera's rays in tiles WxH (default: the camera's "
                             "own, sim.camera.TILE; 1x1: rows)")
    parser.add_argument("--min-time", type=float, default=1.0, help="s of repeats per case")
    parser.add_argument("--in-flight", type=int, default=1,
                        help="casts dispatched before each wait (1: every cast waited for; "
                             "more: the device's throughput without the host's gap)")
    parser.add_argument("--profile", default="",
                        help="caster whose device time by kernel to print per case, e.g. "
                             "'every geom (pallas)'")
    args = parser.parse_args(argv)
    from jaxheading.sim.camera import TILE, CameraParams, pixel_rays, to_tiles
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
    tile = tuple(int(v) for v in args.tile.split("x")) if args.tile else TILE
    camera = to_tiles(pixel_rays(small), tile)  # the order the camera casts in
    cases = [("lidar 360 beams", lidar, 8 if args.smoke else args.lidar_batch),
             (f"camera {small.width}x{small.height}", camera,
              2 if args.smoke else args.camera_batch)]
    cases = [c for c in cases if c[2] > 0]  # a batch of 0 skips the case
    if args.loops:
        batches = {k: int(v) for k, v in (x.split("=") for x in args.loops.split(","))}
        kernels = args.kernels.split(",")
        print("| loop | batch | kernel | drone-steps/s | vs first | compile s "
              "| max progress diff m |\n|---|---:|---|---:|---:|---:|---:|")
        rows = loop_rows(batches, 0.2 if args.smoke else 2.0, args.min_time, kernels)
        for r in rows:
            first = next(b for b in rows if b["loop"] == r["loop"])
            print(f"| {r['loop']} | {r['batch']} | {r['kernel']} | "
                  f"{r['drone_steps_per_s']:,.0f} | "
                  f"{r['drone_steps_per_s'] / first['drone_steps_per_s']:.2f} | "
                  f"{r['compile_s']:.0f} | {r['max_progress_diff_m']:.1e} |")
        return
    rows = []
    if args.box_test:
        print("| tunnel m | rays | boxes | variant | us per call | Grays/s | G box tests/s "
              "| vs first | max diff m |\n|---:|---|---:|---|---:|---:|---:|---:|---:|")
    for length in (float(x) for x in args.lengths.split(",")):
        world = make_world(dataclasses.replace(PRESETS["mjolkudd"], length=length))
        scene = scene_of(world)
        size = scene_size(world)
        if args.box_test:
            for name, body_dirs, batch in cases:
                qpos = jax.vmap(lambda k, w=world: random_pose(w, k))(
                    jax.random.split(jax.random.key(0), batch))
                # every box, or the home list of the middle cell (every box in a short
                # tunnel)
                boxes = (jnp.arange(size[0]) if args.box_list == "every" or size[0] <= size[3]
                         else scene.cell_boxes[size[2] // 2])
                n_rays, n_box = batch * body_dirs.shape[0], boxes.shape[0]
                res = box_test_rows(scene, boxes, body_dirs, qpos, args.min_time,
                                    args.variants.split(";") if args.variants else None)
                first = next(iter(res.values()))[0]
                for variant, (t, diff) in res.items():
                    print(f"| {length:g} | {name} x {batch} | {n_box} | {variant} | "
                          f"{t * 1e6:.0f} | {n_rays / t / 1e9:.2f} | "
                          f"{n_rays * n_box / t / 1e9:.0f} | {first / t:.2f} | "
                          f"{diff:.1e} |")
            continue
        for name, body_dirs, batch in cases:
            qpos = jax.vmap(lambda k, w=world: random_pose(w, k))(
                jax.random.split(jax.random.key(0), batch))
            fns = _casters(world, scene, body_dirs, args.mjx, args.kernels.split(","))
            out = {}
            for label, fn in fns.items():
                f = jax.jit(jax.vmap(fn))

                def call(f=f, q=qpos, k=args.in_flight):
                    for _ in range(k - 1):
                        f(q)
                    return jax.block_until_ready(f(q))

                t0 = time.perf_counter()
                call()  # compile and warm up
                progress(f"{length:g} m {name} {label}: compiled and ran once in "
                         f"{time.perf_counter() - t0:.1f} s")
                t = time_calls(call, min_time=args.min_time, min_reps=3)["median_s"]
                t /= args.in_flight
                out[label] = (t, np.asarray(f(qpos)))
                if label == args.profile:
                    table = kernel_profile(call, 3, f"/tmp/raycast_profile/{length:g}", top=12)
                    print_kernel_table(table, f"{length:g} m, {name} x {batch}, {label}")
            base = next(iter(out.values()))[1]  # the first caster is the baseline
            n_rays = batch * body_dirs.shape[0]
            for label, (t, dist) in out.items():
                both = np.isfinite(base) & np.isfinite(dist)
                diff = np.abs(base[both] - dist[both]).max(initial=0)
                rows.append({"length_m": length, "case": name, "batch": batch,
                             "in_flight": args.in_flight,
                             "boxes": size[0], "listed": size[3], "caster": label,
                             "rays_per_s": n_rays / t, "seconds": t,
                             "max_abs_diff_m": float(diff),
                             "hit_agreement": float(np.mean(np.isfinite(base)
                                                            == np.isfinite(dist)))})
                progress(json.dumps(rows[-1]))
    env = machine()
    print(f"- date {env['date_utc']}; {env['cpu_model'] or env['processor']}, "
          f"{env['cpu_count']} cores; jax {jax.__version__} on {jax.devices()[0].device_kind}")
    if args.box_test:
        return
    print("\n| tunnel m | case | batch | caster | boxes tested per ray | Mrays/s "
          "| vs first | max diff m | same hit/miss |")
    print("|---:|---|---:|---|---:|---:|---:|---:|---:|")
    for r in rows:
        base = next(b for b in rows if b["length_m"] == r["length_m"]
                    and b["case"] == r["case"])
        tested = r["listed"] if r["caster"].startswith("culled") else r["boxes"]
        print(f"| {r['length_m']:g} | {r['case']} | {r['batch']} | {r['caster']} | {tested} | "
              f"{r['rays_per_s'] / 1e6:.1f} | {r['rays_per_s'] / base['rays_per_s']:.2f} | "
              f"{r['max_abs_diff_m']:.1e} | {r['hit_agreement']:.4f} |")


if __name__ == "__main__":
    main()
