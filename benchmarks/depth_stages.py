"""Where method a spends, stage by stage, and the before/after of its K-means labels.

    python -m benchmarks.depth_stages [--smoke] [--size 640x480] [--batch 2048]

Each row is a prefix of `jaxheading.depth.depth_heading` (default params) on uint8 RGB
tunnel frames already on the device, ending in a per-image sum so that nothing but the
prefix is computed; a stage's cost is its row's time less the row before:

  dark          the dark channel (min over RGB, patch x patch min filter)
  + airlight    and the airlight as method a finds it in uint8 frames: from the uint8
                dark channel's levels, by counts, and the maxima on the uint8 frame
                (`depth._airlight_levels`)
  + depth       and the transmission's second dark channel, eq. 1 and eq. 2
  + closing     and the grey closing
  + kmeans      and the K-means (the whole method but the centroid)
  full argmin   `depth_heading` with the K-means labels by an argmin (as it was)
  full topk     `depth_heading` with the airlight by lax.top_k (as on 2026-12-21)
  full histogram  with the airlight from a scattered 256-bin histogram of the dark
                channel's levels, and masked maxima over (H, W, 3) of the float frame
                (as on 2026-12-22)
  full counts   with the airlight by counts on int32 levels, its maxima in one reduction,
                and the K-means sums over an `(n, k)` comparison (as on 2026-12-22 noon)
  full          `depth_heading` as it is: the labels by `_nearest`, one sum per cluster,
                and the airlight by counts on uint8 levels

The full rows must give identical outputs, but "full counts": its K-means sums add in
another order, and may differ in the last bits. Timing: median of
repeated calls after one untimed warm-up, each ending in block_until_ready; inputs rotate
over three batches.
"""

from __future__ import annotations

import argparse
import json
from unittest import mock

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
from jaxheading._image import as_float, level_histogram

P = depth.DepthParams()


def _float_frame(frame, fraction):
    h, w, _ = frame.shape
    return as_float(frame), max(1, int(round(fraction * h * w)))


def airlight_topk(frame, dark, fraction):
    """The airlight by lax.top_k, maxima of the float frame (as on 2026-12-21)."""
    x, n_top = _float_frame(frame, fraction)
    return x.reshape(-1, x.shape[-1])[lax.top_k(dark.ravel(), n_top)[1]].max(0)


def airlight_histogram(frame, dark, fraction):
    """The airlight from a scattered 256-bin histogram of the dark channel's levels, and
    masked maxima over (H, W, 3) of the float frame (as on 2026-12-22)."""
    x, n_top = _float_frame(frame, fraction)
    levels = jnp.round(dark * 255.0).astype(jnp.int32)
    hist = level_histogram(levels)
    at_least = jnp.cumsum(hist[::-1])[::-1]
    t = jnp.max(jnp.where(at_least >= n_top, jnp.arange(256), 0))
    wanted = n_top - (at_least[t] - hist[t])
    tie = levels == t
    per_row = tie.sum(1, dtype=jnp.int32)
    before = jnp.cumsum(per_row) - per_row
    whole = before + per_row <= wanted
    last = jnp.argmin(whole)
    row_tie = tie[last]
    rank = jnp.cumsum(row_tie) - row_tie
    left = jnp.where(whole[last], 0, wanted - before[last])
    masked_max = lambda values, take: jnp.max(
        jnp.where(take[..., None], values, -jnp.inf), axis=tuple(range(take.ndim)))
    return jnp.maximum(masked_max(x, (levels > t) | (tie & whole[:, None])),
                       masked_max(x[last], row_tie & (rank < left)))


def kmeans_broadcast(values, k, iterations):
    """`depth.kmeans_1d` with each step's sums over an `(n, k)` comparison (as it was)."""
    values = jnp.asarray(values, jnp.float32).ravel()
    lo, hi = values.min(), values.max()
    centres = lo + (hi - lo) * (jnp.arange(k, dtype=jnp.float32) + 0.5) / k

    def step(centres, _):
        mine = depth._nearest(values, centres)[:, None] == jnp.arange(k)
        count = mine.sum(0, dtype=jnp.float32)
        total = jnp.where(mine, values[:, None], 0.0).sum(0)
        return jnp.where(count > 0, total / jnp.maximum(count, 1.0), centres), None

    centres, _ = lax.scan(step, centres, None, length=iterations)
    return centres, depth._nearest(values, centres)


def airlight_counts(frame, dark, fraction):
    """The airlight by counts on int32 levels, its maxima in one reduction (as it was)."""
    n_top = max(1, int(round(fraction * frame.shape[0] * frame.shape[1])))
    levels = jnp.round(dark * 255.0).astype(jnp.int32)
    one_pass = lambda f, take: jnp.where(jnp.repeat(take, f.shape[-1], axis=1),
                                         f.reshape(f.shape[0], -1), jnp.uint8(0)
                                         ).max(0).reshape(-1, f.shape[-1]).max(0)
    with mock.patch.object(depth, "_masked_max", one_pass):
        return as_float(depth._airlight_levels(frame, levels, n_top))


def _prefix(stop: str):
    """Method a up to and including `stop`, then a sum (per image)."""
    def fn(image):
        x = as_float(image)
        dark = depth.dark_channel(x, P.patch)
        if stop == "dark":
            return dark.sum()
        light = jnp.maximum(depth._airlight(image, dark, P.airlight_fraction), 1e-3)
        if stop == "airlight":
            return light.sum()
        t = jnp.clip(1.0 - P.omega * depth.dark_channel(x / light, P.patch), P.t_min, 1.0)
        d = -jnp.log(t) / P.scattering
        if stop == "depth":
            return d.sum()
        closed = depth.grey_closing(d, P.closing_size)
        if stop == "closing":
            return closed.sum()
        centres, labels = depth.kmeans_1d(closed, P.k, P.iterations)
        return centres.sum() + labels.sum()
    return jax.vmap(fn)


def pipelines() -> dict:
    """name -> (fn, input kind 'rgb')."""
    out = {f"{'+ ' if s != 'dark' else ''}{s}": (_prefix(s), "rgb")
           for s in ("dark", "airlight", "depth", "closing", "kmeans")}

    def full_argmin(x):  # the K-means labels by an argmin, as it was
        nearest = lambda v, c: jnp.argmin(jnp.abs(v[:, None] - c[None, :]), axis=1)
        with mock.patch.object(depth, "_nearest", nearest):
            return depth.depth_heading(P, x)

    def with_airlight(airlight):
        def fn(x):
            with mock.patch.object(depth, "_airlight", airlight):
                return depth.depth_heading(P, x)
        return fn

    out["full argmin"] = (full_argmin, "rgb")
    out["full topk"] = (with_airlight(airlight_topk), "rgb")
    out["full histogram"] = (with_airlight(airlight_histogram), "rgb")
    def as_at_noon(x):
        with mock.patch.object(depth, "kmeans_1d", kmeans_broadcast), \
             mock.patch.object(depth, "_cluster_sizes", lambda labels, k: (
                 labels[:, None] == jnp.arange(k)).sum(0, dtype=jnp.int32)):
            return with_airlight(airlight_counts)(x)

    out["full counts"] = (as_at_noon, "rgb")
    out["full"] = (lambda x: depth.depth_heading(P, x), "rgb")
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
    inputs = {"rgb": [(x,) for x in rgb]}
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
    pairs = {"kmeans": ("full argmin", "full"), "airlight": ("full topk", "full"),
             "airlight counts": ("full histogram", "full"), "noon": ("full counts", "full")}
    same = {k: all(np.array_equal(a, b) for a, b in zip(
                jax.tree.leaves(results[x]), jax.tree.leaves(results[y]), strict=True))
            for k, (x, y) in pairs.items() if x in results and y in results}
    if args.out:
        with open(args.out, "w") as f:
            json.dump({"machine": env, "rows": rows, "identical": same}, f, indent=1)
    print(f"\n{env['jax_device_kind']}, jax {env['jax']}, {env['date_utc']} UTC, "
          f"{w}x{h}, batch {batch}\n")
    print("| row | images/s | us per image | stage, us per image |\n|---|---:|---:|---:|")
    last = 0.0
    for r in rows:
        us = 1e6 * r["median_s"] / batch
        stage = f"{us - last:.2f}" if r["name"].startswith(("dark", "+ ")) else ""
        last = us if stage else last
        print(f"| {r['name']} | {r['images_per_s']:,.0f} | {us:.2f} | {stage} |")
    print("\nidentical: " + json.dumps(same))
    print_profiles(rows)


if __name__ == "__main__":
    main()
