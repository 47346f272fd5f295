"""Estimator accuracy in the sim: every method against the geometric truth.

Frames come from random poses in seeded random tunnels, rendered by the MJX camera
(sim.camera, 160x120 by default). The truth is the image x of the farthest visible
centreline point (sim.truth). For each camera method and variant we report the mean
|sx - truth| (px and as a fraction of the width) and the fraction of frames whose sx is on
the same side of the image centre as the truth; for lidar, the fraction of yaw rates that
turn toward the tunnel (sign(rate) == sign(W/2 - truth)). For method b's literal paper
mode we also count the frames where the largest dark region spans the whole width, which
pins sx to the image centre.

    python -m benchmarks.accuracy [--frames 512] [--tunnels 8] [--out FILE.json]
"""

from __future__ import annotations

import argparse
import datetime
import json
import platform
import time

import jax
import jax.numpy as jnp
import numpy as np
from mujoco import mjx

import jaxheading as jh
from jaxheading.contour import MODES
from jaxheading.sim.camera import CameraParams, render
from jaxheading.sim.lidar import LidarSensor, beam_angles, lidar_scan
from jaxheading.sim.truth import farthest_visible_x, random_pose
from jaxheading.sim.tunnel import parse_tunnel
from jaxheading.sim.world import initial_data, make_world

TUNNEL_SEED0 = 1000  # held apart from the seeds CNN training draws from


def evaluate_tunnel(world, camera, n_frames: int, seed: int, batch: int):
    """Per-frame truth and estimates for `n_frames` random poses in one tunnel."""
    d = jax.jit(mjx.forward)(world.mx, initial_data(world, jnp.array([1.0, 0.0, 1.0]), 0.0))
    lidar = LidarSensor()
    angles = beam_angles(lidar.n_beams)

    def one(key):
        k_pose, k_cam, k_lidar = jax.random.split(key, 3)
        qpos = random_pose(world, k_pose)
        truth, valid = farthest_visible_x(world, camera, d, qpos)
        image, _ = render(world, camera, d, qpos, k_cam)
        out = {"truth": truth, "valid": valid,
               "depth": jh.depth_heading(jh.DepthParams(), image).sx}
        for mode in MODES:
            res = jh.contour_heading(jh.ContourParams(mode=mode), image)
            out[f"contour:{mode}"] = res.sx
            if mode == "paper":
                out["spans_width"] = (res.box[0] == 0) & (res.box[2] == camera.width - 1)
        ranges, _ = lidar_scan(world, lidar, d, qpos, k_lidar)
        out["lidar"] = jh.lidar_heading(jh.LidarParams(median_window=5), ranges, angles).yaw_rate
        return out

    run = jax.jit(jax.vmap(one))
    keys = jax.random.split(jax.random.key(seed), n_frames)
    parts = [jax.device_get(run(keys[i:i + batch])) for i in range(0, n_frames, batch)]
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


def summarise(rows: dict, width: int) -> list[dict]:
    ok = rows["valid"]
    truth = rows["truth"][ok]
    side = np.sign(truth - width / 2)
    table = []
    for name in ["depth"] + [f"contour:{m}" for m in MODES]:
        sx = rows[name][ok]
        err = np.abs(sx - truth)
        entry = {"method": name, "frames": int(ok.sum()), "mean_abs_px": float(err.mean()),
                 "mean_abs_frac": float(err.mean() / width),
                 "correct_side": float((np.sign(sx - width / 2) == side).mean())}
        if name == "contour:paper":
            entry["spans_width"] = float(rows["spans_width"][ok].mean())
        table.append(entry)
    rate = rows["lidar"][ok]
    table.append({"method": "lidar", "frames": int(ok.sum()), "mean_abs_px": None,
                  "mean_abs_frac": None, "correct_side": float((np.sign(rate) == -side).mean())})
    return table


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--frames", type=int, default=512, help="in all, split over tunnels")
    parser.add_argument("--tunnels", type=int, default=8)
    parser.add_argument("--width", type=int, default=160)
    parser.add_argument("--height", type=int, default=120)
    parser.add_argument("--batch", type=int, default=32)
    parser.add_argument("--out", help="write the table as JSON here")
    args = parser.parse_args(argv)
    camera = CameraParams(width=args.width, height=args.height)
    per = -(-args.frames // args.tunnels)
    start = time.perf_counter()
    rows = []
    for i in range(args.tunnels):
        world = make_world(parse_tunnel(f"random:{TUNNEL_SEED0 + i}"))
        rows.append(evaluate_tunnel(world, camera, per, seed=i, batch=args.batch))
        print(f"[{time.perf_counter() - start:6.1f}s] tunnel random:{TUNNEL_SEED0 + i}: "
              f"{per} frames", flush=True)
    merged = {k: np.concatenate([r[k] for r in rows]) for k in rows[0]}
    table = summarise(merged, args.width)
    print(f"\n# estimator accuracy in the sim\n\n- date (UTC): "
          f"{datetime.datetime.now(datetime.timezone.utc):%Y-%m-%d %H:%M}\n- machine: "
          f"{platform.processor() or platform.machine()}, jax {jax.__version__} on "
          f"{jax.devices()[0].platform}\n- {len(merged['valid'])} frames "
          f"({int(merged['valid'].sum())} with a visible centreline) from random poses in "
          f"{args.tunnels} random tunnels (seeds {TUNNEL_SEED0}..), camera "
          f"{args.width}x{args.height}\n")
    print("| method | frames | mean abs sx - truth (px) | (fraction of width) | correct side |"
          " box spans width |")
    print("|---|---:|---:|---:|---:|---:|")
    for e in table:
        px = "-" if e["mean_abs_px"] is None else f"{e['mean_abs_px']:.1f}"
        frac = "-" if e["mean_abs_frac"] is None else f"{e['mean_abs_frac']:.3f}"
        spans = f"{e['spans_width']:.1%}" if "spans_width" in e else ""
        print(f"| {e['method']} | {e['frames']} | {px} | {frac} | {e['correct_side']:.1%} | "
              f"{spans} |")
    print(f"\nMeasured in {time.perf_counter() - start:.0f} s.")
    if args.out:
        with open(args.out, "w") as handle:
            json.dump({"table": table, "args": vars(args)}, handle, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
