"""Where method a spends, stage by stage, and the before/after of its rank form.

    python -m benchmarks.depth_stages [--smoke] [--size 640x480] [--batch 2048]

Each row is a prefix of method a on uint8 RGB tunnel frames already on the device, as
`jaxheading.depth._depth_levels` runs it on a GPU (default params), ending in a per-image sum so
that nothing but the prefix is computed; a stage's cost is its row's time less the row
before:

  dark          the dark channel's uint8 levels (min over RGB, patch x patch min filter)
  + airlight    and the airlight from those levels (`depth._airlight_levels` on a GPU)
  + ranks       and each pixel's rank among the values of the second dark channel, and
                its patch x patch min filter
  + closing     and the grey closing of the ranks
  + histogram   and the histogram of the closed ranks
  + kmeans      and Lloyd's steps on it (the whole method but the centroid)
  full pixels   `depth._depth_pixels` on the uint8 frame: method a as it was, with the
                float32 maps and K-means steps over every pixel
  full int32    `depth._depth_levels` with the ranks in int32, as a CPU runs it
  full          `depth_heading` as it is (the ranks in uint16 on a GPU)
  window reduce_window, window parts
                one patch x patch min filter of uint16 ranks by `lax.reduce_window` and
                by `depth._window_parts` (a GPU's way for 8 and 16 bits): equal outputs

"full pixels" and "full" agree to float32 rounding (their sums add in other orders):
the script prints the largest differences. Timing: median of repeated calls after one
untimed warm-up, each ending in block_until_ready; inputs rotate over three batches.
"""

from __future__ import annotations

import argparse
import json

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from benchmarks._timing import (
    add_output_args,
    kernel_profile,
    machine,
    print_profiles,
    profile_dir,
    progress,
    rotating_call,
    time_calls,
)
from benchmarks.estimators import tunnel_frames
from jaxheading import depth
from jaxheading._image import level_histogram

P = depth.DepthParams()


def _prefix(stop: str):
    """Method a as `_depth_levels` runs it, up to and including `stop`, then a sum."""
    def fn(frame):
        levels = depth._min_filter(frame.min(-1), P.patch)
        if stop == "dark":
            return levels.sum(dtype=jnp.int32)
        light = jnp.maximum(depth._airlight(frame, levels, P.airlight_fraction), 1e-3)
        if stop == "airlight":
            return light.sum()
        ranked, rank_of = depth._ranks(light, jnp.uint16)
        dark = depth._min_filter(depth._pixel_ranks(frame, rank_of), P.patch)
        if stop == "ranks":
            return dark.sum()
        closed = depth.grey_closing(dark, P.closing_size)
        if stop == "closing":
            return closed.sum()
        counts = level_histogram(closed, ranked.size)
        if stop == "histogram":
            return counts.sum()
        centres, labels = depth.kmeans_1d(depth._depth_of(P, ranked), P.k, P.iterations,
                                          counts)
        return centres.sum() + labels.sum()
    return jax.vmap(fn)


def pipelines() -> dict:
    """name -> (fn, input kind 'rgb')."""
    out = {f"{'+ ' if s != 'dark' else ''}{s}": (_prefix(s), "rgb")
           for s in ("dark", "airlight", "ranks", "closing", "histogram", "kmeans")}
    out["full pixels"] = (jax.vmap(lambda x: depth._depth_pixels(P, x, jnp.asarray(True))),
                          "rgb")

    out["full int32"] = (jax.vmap(lambda x: depth._depth_levels(P, x, jnp.asarray(True))),
                         "rgb")
    out["full"] = (lambda x: depth.depth_heading(P, x), "rgb")
    # one 15-wide min filter (both axes) over uint16 ranks, each way `depth` can run it
    for name, form in (("window reduce_window", depth._window_xla),
                       ("window parts", depth._window_parts)):
        out[name] = (jax.vmap(lambda r, form=form: form(
            r, P.patch, lax.min, depth._extreme(r.dtype, high=True))), "ranks")
    return out


def differences(a, b) -> dict:
    """The largest differences of two DepthResults (batches), per field."""
    out = {}
    for name in ("sx", "sy", "yaw_rate", "centres", "depth", "closed"):
        x, y = (np.asarray(getattr(r, name), np.float64) for r in (a, b))
        out[name] = float(np.abs(x - y).max())
    out["valid_differs"] = int((np.asarray(a.valid) != np.asarray(b.valid)).sum())
    out["mask_pixels_differ"] = int((np.asarray(a.mask) != np.asarray(b.mask)).sum())
    return out


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--smoke", action="store_true", help="tiny sizes (CPU check)")
    parser.add_argument("--size", default="640x480")
    parser.add_argument("--batch", type=int, default=2048)
    parser.add_argument("--min-time", type=float, default=1.0)
    parser.add_argument("--rows", default="",
                        help="only the rows whose names start with one of these "
                             "comma-separated prefixes (the checks need their pairs)")
    add_output_args(parser)
    args = parser.parse_args(argv)
    w, h = (64, 48) if args.smoke else tuple(int(v) for v in args.size.split("x"))
    batch, min_time = (4, 0.05) if args.smoke else (args.batch, args.min_time)
    env = machine()
    progress(json.dumps(env))
    base = tunnel_frames(8 if args.smoke else 64, h, w, seed=1)
    pool = np.ascontiguousarray(np.concatenate([base, base[:, :, ::-1]]))
    rng = np.random.default_rng(0)
    rgb = [jax.device_put(pool[rng.integers(0, len(pool), batch)]) for _ in range(3)]
    ranks = [jax.device_put(rng.integers(0, 768, (batch, h, w)).astype(np.uint16))
             for _ in range(3)]
    inputs = {"rgb": [(x,) for x in rgb], "ranks": [(x,) for x in ranks]}
    rows, results = [], {}
    chosen = {k: v for k, v in pipelines().items()
              if not args.rows or k.startswith(tuple(args.rows.split(",")))}
    for name, (fn, kind) in chosen.items():
        progress(f"{name}: compiling")
        args_ = inputs[kind]
        exe = jax.jit(fn).lower(*args_[0]).compile()
        call = rotating_call(exe, args_)

        results[name] = jax.device_get(exe(*args_[0]))
        call()
        t = time_calls(call, min_time, 5)
        rows.append({"name": name, "size": f"{w}x{h}", "batch": batch,
                     "median_s": t["median_s"], "reps": t["reps"],
                     "images_per_s": batch / t["median_s"]})
        if name in args.profile.split(","):
            rows[-1]["kernels"] = kernel_profile(call, 5, profile_dir(args.out, name))
        progress(json.dumps(rows[-1]))
    same = {f"{x} vs full": differences(results[x], results["full"])
            for x in results if x.startswith("full ") and "full" in results}
    if {"window parts", "window reduce_window"} <= set(results):
        same["window parts equal reduce_window"] = bool(np.array_equal(
            results["window parts"], results["window reduce_window"]))
    if args.out:
        with open(args.out, "w") as f:
            json.dump({"machine": env, "rows": rows, "differences": same}, f, indent=1)
    print(f"\n{env['jax_device_kind']}, jax {env['jax']}, {env['date_utc']} UTC, "
          f"{w}x{h}, batch {batch}\n")
    print("| row | images/s | us per image | stage, us per image |\n|---|---:|---:|---:|")
    last = 0.0
    for r in rows:
        us = 1e6 * r["median_s"] / batch
        stage = f"{us - last:.2f}" if r["name"].startswith(("dark", "+ ")) else ""
        last = us if stage else last
        print(f"| {r['name']} | {r['images_per_s']:,.0f} | {us:.2f} | {stage} |")
    print("\nlargest differences: " + json.dumps(same))
    print_profiles(rows)


if __name__ == "__main__":
    main()
