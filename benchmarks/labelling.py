"""Before/after of method b's connected-component labelling on one device, stage by stage.

    python -m benchmarks.labelling [--smoke] [--sizes 640x480,128x128] [--batches 256,2048]

Method b is grey -> 256-bin histogram -> Otsu -> dark mask -> labels -> largest region ->
box. Per (size, batch) this times, on uint8 RGB tunnel frames already on the device:

  otsu before    grey levels, histogram (one scatter-add per pixel into 256 bins, as it
                 was) and Otsu's threshold
  otsu after     the same with `jaxheading.contour._histogram`: one row of bins per image
                 row, then summed (the same counts, ~H times fewer updates per address)
  label before   `label_components` as it was (every pixel scatters to its root every
                 round, background to a sentinel, then path compression to convergence),
                 on the frames' dark masks
  label pixels   the pixel-level union-find with only pixels that see a smaller label
                 scattering and `jumps` pointer jumps per round (jumps 1, 2, 4)
  label xla      `jaxheading.contour._label_xla`: the same over 2x2 blocks, 4x fewer
                 nodes, all images of the batch in each round (jumps 1, 2 = the default, 4)
  label kernel   `jaxheading.contour.label_components` with the block union-find kernel of
                 `jaxheading.label_kernel` (compiled on a GPU, interpreted elsewhere)
  roots bB wW    (--roots) that kernel alone at B blocks per program and W warps
  full before    `contour_heading(mode="paper")` with the histogram, labelling and areas as
                 they were
  full xla       `contour_heading(mode="paper")` with the XLA labelling and areas
  full kernel    `contour_heading(mode="paper")` with the kernel's

With --loop-batch B it also flies method b's closed loop (mjolkudd, 160x120 camera at
20 Hz, 2 s episodes, B drones) with the XLA labelling and with the kernel: drone-steps/s.

Every newer output is compared with its "before" on the timed batch (labels, box, area,
mask, threshold and sx must be identical). Timing: median of repeated calls after one
untimed warm-up, each ending in block_until_ready; inputs rotate over several batches.
"""

from __future__ import annotations

import argparse
import json
from concurrent.futures import ThreadPoolExecutor
from functools import partial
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
from jaxheading import contour, label_kernel
from jaxheading._image import grey_levels

PAPER = contour.ContourParams(mode="paper")


# ---------------------------------------------------------------- "before": as it was

def _neighbour_min(labels, mask, fill):
    """The smallest label among each pixel's 8 neighbours and itself; `fill` off the mask."""
    best = labels
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            if dy or dx:
                best = jnp.minimum(best, contour._shift(labels, dy, dx, fill))
    return jnp.where(mask, best, fill)


def label_before(mask):
    """`jaxheading.contour.label_components` before the change (its neighbour minimum is
    `_neighbour_min`, shared with `label_pixels`)."""
    h, w = mask.shape
    n = h * w
    background = jnp.int32(n)
    index = jnp.arange(n, dtype=jnp.int32).reshape(h, w)
    run_start = mask & ~contour._shift(mask, 0, 1, False)
    start = lax.cummax(jnp.where(run_start, index, -1), axis=1)
    parent = jnp.append(jnp.where(mask, start, background).ravel(), background)

    def compress(parent):
        def body(state):
            p, _ = state
            q = p[p]
            return q, jnp.any(q != p)
        return lax.while_loop(lambda s: s[1], body, (parent, True))[0]

    neighbour_min = partial(_neighbour_min, mask=mask, fill=background)

    def round_(state):
        parent, _ = state
        labels = parent[:n].reshape(h, w)
        hooked = parent.at[labels.ravel()].min(neighbour_min(labels).ravel())
        hooked = compress(hooked)
        return hooked, jnp.any(hooked != parent)

    parent = lax.while_loop(lambda s: s[1], round_, (parent, True))[0]
    return parent[:n].reshape(h, w)


def largest_before(mask):
    """`_largest_component` before the change: one area update per pixel."""
    h, w = mask.shape
    labels = label_before(mask)
    areas = jnp.zeros(h * w + 1, jnp.int32).at[labels.ravel()].add(1)[: h * w]
    best = jnp.argmax(areas).astype(jnp.int32)
    return labels == best, areas[best], contour._bounding_box(labels == best)


# ---------------------------------------------------------------- candidate: per pixel

def label_pixels(mask, jumps: int = 2):
    """Intermediate candidate: the pixel-level union-find with only pixels that see a
    smaller label scattering, and `jumps` pointer jumps per round (no block grouping)."""
    h, w = mask.shape
    n = h * w
    index = jnp.arange(n, dtype=jnp.int32).reshape(h, w)
    first = mask & ~contour._shift(mask, 0, 1, False)
    start = lax.cummax(jnp.where(first, index, -1), axis=1)  # rows start merged
    parent = jnp.append(jnp.where(mask, start, n).ravel(), n)  # entry n: the background

    neighbour_min = partial(_neighbour_min, mask=mask, fill=n)

    def round_(state):
        parent, _ = state
        labels = parent[:n].reshape(h, w)
        best = neighbour_min(labels)
        news = best < labels
        hooked = parent.at[jnp.where(news, labels, n + 1).ravel()].min(
            best.ravel(), mode="drop")
        hooked = jnp.minimum(hooked, jnp.append(best.ravel(), n))
        for _ in range(jumps):
            hooked = hooked[hooked]
        return hooked, jnp.any(hooked != parent)

    parent = lax.while_loop(lambda s: s[1], round_, (parent, True))[0]
    return parent[:n].reshape(h, w)


# ---------------------------------------------------------------- stages

def histogram_before(levels):
    return jnp.zeros(256, jnp.int32).at[levels.ravel()].add(1)


def _dark(image):
    levels = grey_levels(image)
    return levels <= contour._otsu_from_levels(levels)[0]


def pipelines(roots=()):
    """name -> (jitted fn, input kind 'rgb' or 'mask'); `roots`: (block, warps) of the
    labelling kernel to time alone."""
    def full_before(x):
        with mock.patch.object(contour, "_largest_component", largest_before), \
                mock.patch.object(contour, "_histogram", histogram_before):
            return contour.contour_heading(PAPER, x)

    out = {
        "otsu before": (jax.jit(jax.vmap(
            lambda x: contour._otsu_from_hist(histogram_before(grey_levels(x)))[0])), "rgb"),
        "otsu after": (jax.jit(jax.vmap(
            lambda x: contour._otsu_from_levels(grey_levels(x))[0])), "rgb"),
        "label before": (jax.jit(jax.vmap(label_before)), "mask"),
    }
    for jumps in (1, 2, 4):
        out[f"label pixels j{jumps}"] = (
            jax.jit(jax.vmap(partial(label_pixels, jumps=jumps))), "mask")
    for jumps in (1, 2, 4):
        out[f"label xla j{jumps}"] = (
            jax.jit(jax.vmap(partial(contour._label_xla, jumps=jumps))), "mask")
    out["label kernel"] = (
        jax.jit(jax.vmap(partial(contour.label_components, kernel="pallas"))), "mask")
    for block, warps in roots:
        out[f"roots b{block} w{warps}"] = (jax.jit(jax.vmap(partial(
            label_kernel.block_roots, interpret=jax.default_backend() != "gpu",
            block=block, warps=warps))), "mask")
    out["full before"] = (jax.jit(full_before), "rgb")
    def full(kernel):
        def fn(x):
            with mock.patch.object(label_kernel, "LABEL_KERNEL", kernel):
                return contour.contour_heading(PAPER, x)
        return jax.jit(fn)

    out["full xla"] = (full("xla"), "rgb")
    out["full kernel"] = (full("pallas"), "rgb")
    return out


def loop_rows(batch: int, min_time: float) -> list:
    """Method b's closed loop with the XLA labelling and with the kernel: drone-steps/s."""
    from benchmarks.sim import episode_steps, make_keys
    from jaxheading.params import default_params
    from jaxheading.sim.camera import CameraParams
    from jaxheading.sim.rollout import FlightConfig, fly
    from jaxheading.sim.tunnel import PRESETS
    from jaxheading.sim.world import make_world

    world = make_world(PRESETS["mjolkudd"])
    config = FlightConfig(method="contour", duration=2.0, camera=CameraParams())
    gains = default_params("contour")
    keys = [make_keys(seed, batch) for seed in range(3)]

    def lowered(kernel: str):
        with mock.patch.object(label_kernel, "LABEL_KERNEL", kernel):
            return jax.jit(lambda k: fly(world, config, gains, k)).lower(keys[0])

    progress(f"contour loop, {batch} drones: compiling with XLA and with the kernel")
    low = {"xla": lowered("xla"), "kernel": lowered("pallas")}
    with ThreadPoolExecutor(2) as ex:
        exes = dict(zip(low, ex.map(lambda lo: lo.compile(), low.values()), strict=True))
    steps = batch * episode_steps(2.0, 20.0)
    row, outs = {"loop": "contour 160x120", "batch": batch}, {}
    for name, exe in exes.items():
        call = rotating_call(exe, [(k,) for k in keys])
        outs[name] = jax.device_get(exe(keys[0]))
        call()
        row[name] = steps / time_calls(call, min_time, 3)["median_s"]
        progress(f"contour loop {name}: {row[name]:,.0f} drone-steps/s")
    row["identical"] = all(np.array_equal(a, b) for a, b in zip(
        jax.tree.leaves(outs["xla"]), jax.tree.leaves(outs["kernel"]), strict=True))
    return [row]


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--smoke", action="store_true", help="tiny sizes (CPU check)")
    parser.add_argument("--sizes", default="640x480,128x128")
    parser.add_argument("--batches", default="256,2048")
    parser.add_argument("--sets", type=int, default=3, help="input batches to rotate over")
    parser.add_argument("--min-time", type=float, default=1.0)
    parser.add_argument("--loop-batch", type=int, default=0,
                        help="also time the contour closed loop at this many drones")
    parser.add_argument("--roots", default="",
                        help="also time the labelling kernel alone at these BLOCKxWARPS, "
                             "e.g. 256x2,1024x4")
    parser.add_argument("--pipelines", default="",
                        help="only the pipelines whose names start with one of these "
                             "comma-separated prefixes (and those the checks compare with)")
    add_output_args(parser)
    args = parser.parse_args(argv)
    sizes = [tuple(int(v) for v in s.split("x")) for s in
             ("64x48,32x32" if args.smoke else args.sizes).split(",")]
    batches = [int(b) for b in ("2,8" if args.smoke else args.batches).split(",")]
    fns = pipelines([tuple(int(v) for v in r.split("x")) for r in args.roots.split(",") if r])
    if args.pipelines:  # and the "before" each kept family's check compares with
        keep = tuple(args.pipelines.split(","))
        keep += tuple(f"{name.split()[0]} before" for name in fns if name.startswith(keep))
        fns = {k: v for k, v in fns.items() if k.startswith(keep)}
    dark = jax.jit(jax.vmap(_dark))
    rng = np.random.default_rng(0)
    env = machine()
    progress(json.dumps(env))
    rows = []
    for w, h in sizes:
        base = tunnel_frames(32 if args.smoke else 64, h, w, seed=1)
        pool = np.ascontiguousarray(np.concatenate([base, base[:, :, ::-1]]))
        for batch in batches:
            sets = [jax.device_put(pool[rng.integers(0, len(pool), batch)])
                    for _ in range(args.sets)]
            masks = [dark(x) for x in sets]
            arg = {"rgb": sets, "mask": masks}
            progress(f"{w}x{h} batch {batch}: compiling {len(fns)} pipelines")
            # Trace here, one at a time (the "before" pipelines patch module attributes
            # while they trace), then compile in threads: XLA compiles without the GIL.
            lowered = {name: fn.lower(arg[kind][0]) for name, (fn, kind) in fns.items()}
            with ThreadPoolExecutor(len(fns)) as ex:
                compiled = dict(zip(lowered, ex.map(lambda lo: lo.compile(),
                                                    lowered.values()), strict=True))
            results = {}
            for name, exe in compiled.items():
                inputs = arg[fns[name][1]]
                call = rotating_call(exe, [(x,) for x in inputs])
                results[name] = jax.device_get(exe(inputs[0]))
                call()  # warm-up
                t = time_calls(call, args.min_time, 5)
                row = {"size": f"{w}x{h}", "batch": batch, "pipeline": name,
                       "median_s": t["median_s"], "reps": t["reps"],
                       "images_per_s": batch / t["median_s"]}
                if name in args.profile.split(","):
                    row["kernels"] = kernel_profile(call, 5, profile_dir(args.out, name))
                rows.append(row)
                progress(json.dumps(row))
            same = {}
            for name in results:
                if name.startswith(("label xla", "label pixels", "label kernel")):
                    same[name] = bool(np.array_equal(results[name], results["label before"]))
                if name.startswith("roots"):  # the roots, at pixel resolution, on the mask
                    r = np.repeat(np.repeat(results[name][0], 2, 1), 2, 2)[:, :h, :w]
                    m = np.asarray(masks[0])
                    same[name] = bool(np.array_equal(np.where(m, r, h * w),
                                                     results["label before"]))
            fb = results.get("full before")
            for name in [n for n in results if n.startswith("full ") and n != "full before"]:
                same[name] = all(np.array_equal(getattr(results[name], f), getattr(fb, f))
                                 for f in ("sx", "sy", "box", "area", "mask", "threshold"))
            for name in [n for n in results if n.startswith("otsu ") and n != "otsu before"]:
                same[name] = bool(np.array_equal(results[name], results["otsu before"]))
            rows.append({"size": f"{w}x{h}", "batch": batch, "identical": same})
            progress(json.dumps(rows[-1]))
            del sets, masks, compiled
    if args.loop_batch:
        rows += loop_rows(2 if args.smoke else args.loop_batch, args.min_time)
    if args.out:
        with open(args.out, "w") as f:
            json.dump({"machine": env, "rows": rows}, f, indent=1)
    print(f"\n{env['jax_device_kind']}, jax {env['jax']}, {env['date_utc']} UTC\n")
    print("| size | batch | " + " | ".join(fns) + " |")
    print("|---|---:|" + "---:|" * len(fns))
    by = {(r["size"], r["batch"], r["pipeline"]): r["images_per_s"]
          for r in rows if "pipeline" in r}
    for (w, h) in sizes:
        for b in batches:
            cells = [f"{by[(f'{w}x{h}', b, name)]:,.0f}" for name in fns]
            print(f"| {w}x{h} | {b} | " + " | ".join(cells) + " |")
    for r in rows:
        if "loop" in r:
            print(f"\ncontour loop, {r['batch']} drones: XLA {r['xla']:,.0f}, kernel "
                  f"{r['kernel']:,.0f} drone-steps/s ({r['kernel'] / r['xla']:.2f}x), same "
                  f"flights: {r['identical']}")
    print("\nimages/s; identical outputs: "
          + json.dumps([r for r in rows if "identical" in r]))
    print_profiles(rows, "pipeline")


if __name__ == "__main__":
    main()
