"""The per-image histogram of integer levels (method a's 768 ranks, method b's 256 grey
levels), each way it can be written, on three kinds of levels.

    python -m benchmarks.histogram [--smoke] [--size 640x480] [--batch 2048] [--bins 768]

Forms, each vmapped over the batch as the estimators batch it:
  batching dims      the row as a scatter batching dimension (commit fd97487; before it the
                     same scatter was indexed `.at[rows, levels]`): XLA writes an
                     (image, row, level) index array
  by rows N          `jaxheading._image.histogram_by_rows` with N rows per set of bins: one
                     flat scatter for the whole batch (a GPU's form; N = ROWS_PER_COUNT by
                     default)
  whole              `histogram_whole`, one set of bins per image (a CPU's form)

Levels: "closed ranks", method a's closed rank maps of the analytic tunnel frames (what
the histogram counts in method a); "dark", each image within a few levels of its own mode
(the contended case); "uniform". Every form's counts are checked against numpy's bincount
on four images. Timing: median of repeated calls after one untimed warm-up, each ending in
block_until_ready; inputs rotate over three batches.
"""

from __future__ import annotations

import argparse
import json

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from benchmarks._timing import machine, progress, rotating_call, time_calls
from benchmarks.estimators import tunnel_frames
from jaxheading import DepthParams, _image, depth


def batching_dims(levels, bins):
    """The row as the scatter's batching dimension: the form of commit fd97487."""
    dims = lax.ScatterDimensionNumbers(
        update_window_dims=(), inserted_window_dims=(1,), scatter_dims_to_operand_dims=(1,),
        operand_batching_dims=(0,), scatter_indices_batching_dims=(0,))
    counts = lax.scatter_add(jnp.zeros((levels.shape[0], bins), jnp.int32),
                             levels[..., None].astype(jnp.int32),
                             jnp.ones(levels.shape, jnp.int32), dims,
                             mode=lax.GatherScatterMode.FILL_OR_DROP)
    return counts.sum(0)


def forms(bins: int) -> dict:
    out = {"batching dims": lambda x: batching_dims(x, bins)}
    for rows in (1, 2, _image.ROWS_PER_COUNT):
        out[f"by rows {rows}"] = lambda x, r=rows: _image.histogram_by_rows(x, bins, r)
    out["whole"] = lambda x: _image.histogram_whole(x, bins)
    return {name: jax.jit(jax.vmap(f)) for name, f in out.items()}


def closed_ranks(frames):
    """Method a's closed rank maps of uint8 frames, as `depth._depth_levels` makes them."""
    return jax.jit(jax.vmap(lambda f: depth._closed_ranks(DepthParams(), f, jnp.uint16)[3]))(
        frames)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--smoke", action="store_true", help="tiny sizes (CPU check)")
    parser.add_argument("--size", default="640x480")
    parser.add_argument("--batch", type=int, default=2048)
    parser.add_argument("--bins", type=int, default=768)
    parser.add_argument("--min-time", type=float, default=0.5)
    args = parser.parse_args(argv)
    w, h = (64, 48) if args.smoke else tuple(int(v) for v in args.size.split("x"))
    batch, min_time = (4, 0.05) if args.smoke else (args.batch, args.min_time)
    env = machine()
    progress(json.dumps(env))
    rng = np.random.default_rng(0)
    frames = tunnel_frames(8 if args.smoke else 64, h, w, seed=1)
    levels = {
        "closed ranks": lambda: closed_ranks(jax.device_put(
            frames[rng.integers(0, len(frames), batch)])),
        "dark": lambda: jnp.asarray(np.clip(
            rng.integers(50, args.bins - 50, (batch, 1, 1))
            + np.round(3 * rng.standard_normal((batch, h, w))), 0, args.bins - 1), jnp.uint16),
        "uniform": lambda: jnp.asarray(rng.integers(0, args.bins, (batch, h, w)), jnp.uint16),
    }
    table = {}
    for kind, make in levels.items():
        sets = [(make(),) for _ in range(3)]
        first = np.asarray(sets[0][0][:4])
        want = np.stack([np.bincount(x.ravel(), minlength=args.bins) for x in first])
        for name, fn in forms(args.bins).items():
            exe = fn.lower(*sets[0]).compile()
            ok = np.array_equal(np.asarray(exe(*sets[0]))[:4], want)
            t = time_calls(rotating_call(exe, sets), min_time, 5)
            table[(name, kind)] = (1e3 * t["median_s"], ok)
            progress(json.dumps({"form": name, "levels": kind, "ms": 1e3 * t["median_s"],
                                 "equals_bincount": ok}))
    kinds = list(levels)
    print(f"\n{env['jax_device_kind']}, jax {env['jax']}, {env['date_utc']} UTC, "
          f"{w}x{h}, batch {batch}, {args.bins} bins: ms per batch\n")
    print("| form | " + " | ".join(kinds) + " |\n|---|" + "---:|" * len(kinds))
    for name in forms(args.bins):
        cells = [f"{table[(name, k)][0]:.2f}" + ("" if table[(name, k)][1] else " WRONG")
                 for k in kinds]
        print(f"| {name} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
