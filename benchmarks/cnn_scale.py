"""Train the heading CNN at scale on one accelerator, then fly it: issue-size acceptance run.

    python -m benchmarks.cnn_scale --out DIR [--minutes 4] [--batch 256] [--drones 64]

1. `train.cnn_train.train` with the paper's recipe (MAPE, Adam 1e-3, decay 5e-6, 150
   steps per epoch, 640x480 frames streamed from 16 training tunnels on the device) for at
   most `--minutes` of training; held-out tunnels random:900.. measure it every epoch.
2. The trained CNN flies `mjolkudd` in closed loop (`--drones`, the camera at 640x480 as
   in training), beside methods a and b with the paper's gains on the same keys.
Writes DIR/cnn/ (weights, history, checkpoints) and DIR/cnn_scale.json; prints a table.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from benchmarks._timing import machine


def _fly(world, method, model, drones, seed, duration=None, size=(640, 480)):
    import jax

    from jaxheading.params import default_params
    from jaxheading.sim.camera import CameraParams
    from jaxheading.sim.metrics import aggregate
    from jaxheading.sim.rollout import FlightConfig, fly_chunked, tunnel_duration

    config = FlightConfig(method=method, duration=duration or tunnel_duration(world), cnn=model,
                          camera=CameraParams(width=size[0], height=size[1]))
    keys = jax.random.split(jax.random.key(seed), drones)
    t0 = time.perf_counter()
    metrics, _ = fly_chunked(world, config, default_params(method), keys)
    return {**aggregate(metrics), "seconds": round(time.perf_counter() - t0, 1)}


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--out", default="out/cnn_scale")
    parser.add_argument("--minutes", type=float, default=4.0)
    parser.add_argument("--batch", type=int, default=256)
    parser.add_argument("--epochs", type=int, default=200)
    parser.add_argument("--drones", type=int, default=64)
    parser.add_argument("--eval-images", type=int, default=512)
    parser.add_argument("--smoke", action="store_true", help="tiny sizes, to check the script")
    args = parser.parse_args(argv)

    from jaxheading.sim.tunnel import PRESETS
    from jaxheading.sim.world import make_world
    from jaxheading.train import cnn_train

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    settings = cnn_train.TrainSettings(epochs=args.epochs, batch=args.batch,
                                       eval_images=args.eval_images)
    if args.smoke:
        from jaxheading.cnn import Architecture
        from jaxheading.train.cnn_data import DataSettings

        settings = cnn_train.TrainSettings(
            epochs=2, steps=2, batch=4, eval_images=4, train_seeds=(100,), test_seeds=(900,),
            arch=Architecture(widths=(4, 8), dense=8), data=DataSettings(width=64, height=48))
    t0 = time.perf_counter()
    result = cnn_train.train(settings, out / "cnn", log=lambda m: print(m, flush=True),
                             max_seconds=60 * args.minutes)
    summary = result["summary"]
    report = {"machine": machine(), "settings": settings.to_dict(), "train": summary,
              "wall_train_s": round(time.perf_counter() - t0, 1)}
    (out / "cnn_scale.json").write_text(json.dumps(report, indent=1, default=str))

    world = make_world(PRESETS["mjolkudd"])
    flights = {}
    for method in ("cnn", "depth", "contour"):
        model = result["model"] if method == "cnn" else None
        flights[method] = (_fly(world, method, model, 2, 1, 1.0, (64, 48)) if args.smoke
                           else _fly(world, method, model, args.drones, seed=1))
        print(method, flights[method], flush=True)
        report["flights"] = flights
        (out / "cnn_scale.json").write_text(json.dumps(report, indent=1, default=str))

    final = summary["final"]
    print("\n| figure | value |\n|---|---:|")
    print(f"| epochs x steps x batch | {summary['epochs']} x {settings.steps} x {settings.batch} |")
    print(f"| training images/s (rendering included) | {summary['images_per_second']} |")
    for key in ("test_mape", "test_mae", "test_rmse", "test_yaw_rate_mae", "test_truth_mae",
                "test_side_agreement", "val_mape"):
        print(f"| {key} | {final.get(key, float('nan')):.4f} |")
    print(f"| label (i) vs truth (ii) MAE, held out | {summary['label_truth_mae_test']:.4f} |")
    for method, m in flights.items():
        print(f"| mjolkudd x{args.drones} {method}: success | {m['success_rate']:.3f} |")


if __name__ == "__main__":
    main()
