"""Camera-method accuracy on held-out tunnels, drawn by two renderers, against the truth.

Frames come from random poses in the held-out tunnels of a family (default `mixed`: seeds
its training never sees), each tunnel with its own drawn sensor values. The same poses
are rendered twice: by the project's ray-cast camera ("sim") and by MuJoCo's OpenGL
renderer ("gl", `sim.gl_render`; needs EGL or OSMesa, else that column is skipped with
the reason; "gl-raw", its linear 8-bit colour with no sensor model, a camera response
nobody modelled, with `--renderers sim,gl,gl-raw`). The truth is the image x of the
farthest visible centreline point (`sim.truth`). Per method and renderer
(`sim.heldout.score`): mean |sx - truth| as a fraction of the width, the fraction on the
correct side of the image centre, the correlation with the truth, and the fraction in the
correct third (left/centre/right). The same frames mirrored left-right are scored too
(W - sx against the truth), with the asymmetry mean |sx + sx(mirrored) - W| / W: a method
that learnt which way the training tunnels turn shows it there.
Defaults are chosen on the "gl" column: the renderer nothing was tuned on.

    python -m benchmarks.accuracy [--frames 512] [--tunnels 16] [--family mixed]
        [--cnn NAME=PATH ...] [--out FILE.json]

PATH is a bundle, a train-cnn folder or a weights .npz.
"""

from __future__ import annotations

import argparse
import datetime
import json
import platform
import time

from jaxheading import _opengl

_opengl.choose()  # before MuJoCo is imported: it fixes its OpenGL backend then

import jax  # noqa: E402
import numpy as np  # noqa: E402

import jaxheading as jh  # noqa: E402
from jaxheading import methods  # noqa: E402
from jaxheading.contour import MODES  # noqa: E402
from jaxheading.sim.camera import CameraParams  # noqa: E402
from jaxheading.sim.families import draw, load_family, seeds  # noqa: E402
from jaxheading.sim.heldout import RENDERERS, frame_set, score  # noqa: E402


def estimators(cnns: dict) -> dict:
    """name -> jitted batch function images (B, H, W, 3) uint8 -> sx (B,) px."""
    out = {"depth": jax.jit(lambda im: jh.depth_heading(jh.DepthParams(), im).sx)}
    for mode in MODES:
        params = jh.ContourParams(mode=mode)
        out[f"contour:{mode}"] = jax.jit(lambda im, p=params: jh.contour_heading(p, im).sx)
    cnn = methods.get("cnn")
    for name, path in cnns.items():
        model = jh.cnn.load_model(path)
        run = jax.jit(lambda im, m=model: cnn.run(cnn.params(), im, m).sx)  # px of the frame
        out[f"cnn:{name}"] = run
    return out


def run_methods(table: dict, images: np.ndarray, batch: int) -> dict:
    """Each estimator's sx (n,) on the frames, in fixed batches (the last one padded)."""
    n = len(images)
    out = {}
    for name, fn in table.items():
        parts = []
        for i in range(0, n, batch):
            chunk = images[i:i + batch]
            pad = batch - len(chunk)
            if pad:
                chunk = np.concatenate([chunk, np.repeat(chunk[-1:], pad, 0)])
            parts.append(np.asarray(fn(chunk))[:batch - pad])
        out[name] = np.concatenate(parts)
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--frames", type=int, default=512, help="in all, round robin over tunnels")
    parser.add_argument("--tunnels", type=int, default=16, help="held-out tunnels of the family")
    parser.add_argument("--skip", type=int, default=100,
                        help="held-out seeds passed over (train-cnn tests on the first ones)")
    parser.add_argument("--family", default="mixed")
    parser.add_argument("--width", type=int, default=160)
    parser.add_argument("--height", type=int, default=120)
    parser.add_argument("--batch", type=int, default=32)
    parser.add_argument("--seed", type=int, default=0, help="of the poses and the noise")
    parser.add_argument("--renderers", default="sim,gl", help=f"of {', '.join(RENDERERS)}")
    parser.add_argument("--cnn", action="append", default=[], metavar="NAME=PATH")
    parser.add_argument("--out", help="write the figures as JSON here")
    args = parser.parse_args(argv)
    family = load_family(args.family)
    draws = [draw(family, s) for s in seeds(family, "heldout", args.skip + args.tunnels)]
    draws = draws[args.skip:]
    camera = CameraParams(width=args.width, height=args.height)
    cnns = dict(item.split("=", 1) for item in args.cnn)
    table = estimators(cnns)
    start = time.perf_counter()
    figures, skipped = {}, {}
    for renderer in args.renderers.split(","):
        if renderer.startswith("gl"):
            from jaxheading.sim.gl_render import available

            ok, why = available()
            if not ok:
                skipped[renderer] = why
                print(f"skipping the gl renderer: {why}")
                continue
        frames = frame_set(draws, camera, args.frames, args.seed, renderer, args.batch)
        sx = run_methods(table, frames["image"], args.batch)
        figures[renderer] = {name: score(v, frames["truth"], frames["truth_ok"], args.width)
                             for name, v in sx.items()}
        # the same frames mirrored: a method without a side prior answers W - sx
        flipped = run_methods(table, frames["image"][:, :, ::-1], args.batch)
        for name, v in flipped.items():
            ok = frames["truth_ok"]
            figures[renderer][name].update(
                mirrored=score(args.width - v, frames["truth"], ok, args.width)["error"],
                asymmetry=float(np.mean(np.abs(sx[name] + v - args.width)[ok]) / args.width))
        print(f"[{time.perf_counter() - start:6.1f}s] {renderer}: {args.frames} frames",
              flush=True)
    shown = list(figures)
    print(f"\n# camera methods on held-out tunnels, two renderers\n\n- date (UTC): "
          f"{datetime.datetime.now(datetime.timezone.utc):%Y-%m-%d %H:%M}\n- machine: "
          f"{platform.processor() or platform.machine()}, jax {jax.__version__} on "
          f"{jax.devices()[0].platform}\n- {args.frames} frames from random poses in "
          f"{args.tunnels} held-out `{family.name}` tunnels (seeds "
          f"{draws[0].spec.seed}..{draws[-1].spec.seed}), camera {args.width}x{args.height}, "
          f"seed {args.seed}"
          + "".join(f"\n- {r}: skipped, {why}" for r, why in skipped.items()) + "\n")
    head = " | ".join(f"{r}: error | {r}: side | {r}: corr | {r}: thirds" for r in shown)
    print(f"| method | {head} |\n|---|" + "---:|" * (4 * len(shown)))
    for name in table:
        cells = " | ".join(f"{figures[r][name]['error']:.3f} | {figures[r][name]['side']:.1%} | "
                           f"{figures[r][name]['corr']:.2f} | {figures[r][name]['thirds']:.1%}"
                           for r in shown)
        print(f"| {name} | {cells} |")
    head = " | ".join(f"{r}: mirrored error | {r}: asymmetry" for r in shown)
    print(f"\nThe frames mirrored left-right (error of W - sx against the truth) and the "
          f"asymmetry, mean |sx + sx(mirrored) - W| / W: 0 for a method with no side prior."
          f"\n\n| method | {head} |\n|---|" + "---:|" * (2 * len(shown)))
    for name in table:
        cells = " | ".join(f"{figures[r][name]['mirrored']:.3f} | "
                           f"{figures[r][name]['asymmetry']:.3f}" for r in shown)
        print(f"| {name} | {cells} |")
    frames_ok = {r: next(iter(figures[r].values()))["frames"] for r in shown}
    print(f"\nFrames with a visible centreline: {frames_ok}. "
          f"Measured in {time.perf_counter() - start:.0f} s.")
    if args.out:
        with open(args.out, "w") as handle:
            json.dump({"figures": figures, "skipped": skipped, "args": vars(args)}, handle,
                      indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
