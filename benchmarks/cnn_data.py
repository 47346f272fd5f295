"""The CNN's data path alone: `train.cnn_data.sample_batch`, frames rendered on the device
from the training tunnels, labelled (method a on the 512x512 resize) and resized to the
CNN's input, without the training step. Optionally its device time by kernel.

    python -m benchmarks.cnn_data [--smoke] [--size 640x480] [--batch 256] [--chunks 32]
                                  [--seeds 100-115] [--profile] [--hlo FILE]

The streamed training step of `benchmarks.gpu` (section 4) is this plus the step; this
script times the part that renders, to compare trees or chunk sizes. Timing: median of
repeated calls after one untimed warm-up, each ending in block_until_ready, on rotating
keys. One JSON line per chunk size on stdout, then the kernel table with --profile.
"""

from __future__ import annotations

import argparse
import json
import time

import jax

from benchmarks._timing import kernel_profile, machine, print_kernel_table, progress, time_calls


def main(argv=None):
    from jaxheading.train.cnn_data import DataSettings, sample_batch, tunnel_set

    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--smoke", action="store_true", help="tiny sizes (CPU check)")
    parser.add_argument("--size", default="640x480", help="rendered frame WxH")
    parser.add_argument("--batch", type=int, default=256)
    parser.add_argument("--chunks", default="32", help="comma-separated render chunks")
    parser.add_argument("--seeds", default="100-115", help="training tunnel seeds, A-B")
    parser.add_argument("--min-time", type=float, default=1.0)
    parser.add_argument("--profile", action="store_true", help="device time by kernel")
    parser.add_argument("--out", default="/tmp/cnn_data", help="folder for the trace")
    parser.add_argument("--hlo", default=None, help="file for the last chunk's compiled HLO")
    args = parser.parse_args(argv)
    width, height = (64, 48) if args.smoke else (int(v) for v in args.size.split("x"))
    batch = 4 if args.smoke else args.batch
    chunks = [2] if args.smoke else [int(c) for c in args.chunks.split(",")]
    first, last = (int(v) for v in args.seeds.split("-"))
    tunnels = tunnel_set(tuple(range(first, first + 2 if args.smoke else last + 1)))
    settings = DataSettings(width=width, height=height)
    keys = [jax.random.key(i) for i in range(3)]
    progress(json.dumps(machine()))
    for chunk in chunks:
        draw = jax.jit(lambda k, c=chunk: sample_batch(tunnels, settings, k, batch, chunk=c))
        t0 = time.perf_counter()
        jax.block_until_ready(draw(keys[0]))
        compile_s = time.perf_counter() - t0
        turn = iter(keys * 100_000)
        t = time_calls(lambda d=draw, k=turn: jax.block_until_ready(d(next(k))), args.min_time,
                       3)["median_s"]
        print(json.dumps({"name": "sample_batch", "size": f"{width}x{height}", "batch": batch,
                          "chunk": chunk, "s": t, "compile_s": compile_s,
                          "images_per_s": batch / t}), flush=True)
    if args.hlo:  # what the profile's fusion names stand for
        with open(args.hlo, "w") as f:
            f.write(draw.lower(keys[1]).compile().as_text())
    if args.profile:
        rows = kernel_profile(lambda: jax.block_until_ready(draw(keys[1])), 2, args.out,
                              top=30)
        print_kernel_table(rows, f"sample_batch, {batch} frames of {width}x{height}, "
                                 f"chunk {chunks[-1]}")


if __name__ == "__main__":
    main()
