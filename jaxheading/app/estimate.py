"""`jaxheading estimate` and `jaxheading demo`: the estimators on files and on an analytic scene."""

from __future__ import annotations

import argparse
import math
from pathlib import Path

from jaxheading.app.common import (
    DATA,
    CliError,
    add_weights,
    check_weights_flag,
    load_cnn,
    output_dir,
    seed,
)
from jaxheading.app.flags import add_setting_flags, settings_from_flags
from jaxheading.runtime import jsonio, schema


def _estimators(args):
    """(params, estimate(params, reading)) for the chosen method; imports JAX."""
    import jax

    from jaxheading import methods
    from jaxheading.params import params_from_settings

    estimator = methods.get(args.method)
    settings = settings_from_flags(args, args.method)
    model = None
    if estimator.spec.weights:
        model = load_cnn(args.weights, settings)  # the network fixes its input size
    params = params_from_settings(args.method, settings)
    run = jax.jit(lambda p, reading: estimator.run(p, reading, model))
    return params, run


def _image_record(path, image, result, method):
    h, w = image.shape[:2]
    sy = float(result.sy) if hasattr(result, "sy") else h / 2  # the CNN gives sx only
    record = {
        "file": str(path), "method": method,
        "sx": float(result.sx) / w, "sy": sy / h, "sx_px": float(result.sx), "sy_px": sy,
        "yaw_rate": float(result.yaw_rate), "valid": bool(result.valid),
    }
    if method == "contour":
        record["threshold"] = int(result.threshold)
    return record


def _scan_record(path, result):
    return {
        "file": str(path), "method": "lidar", "sx": None, "sy": None, "sx_px": None,
        "sy_px": None, "yaw_rate": float(result.yaw_rate), "valid": bool(result.valid),
        "heading": float(result.heading), "n_beams": int(result.n_beams),
    }


def _overlay_names(paths, method: str, folder=None) -> list[str]:
    """One overlay file name per input, STEM_METHOD.png, unique within the batch: where two
    inputs share a stem (a/x.png, b/x.png) the folder's name goes in front, then a count.
    In `folder` no name is an input's own file: x.png's overlay never overwrites an input
    x_contour.png (a count goes after it)."""
    stems = [p.stem for p in paths]
    inputs = {p.resolve() for p in paths}
    clash = (lambda n: folder is not None
             and (Path(folder) / f"{n}_{method}.png").resolve() in inputs)
    names, taken = [], set()
    for p in paths:
        base = p.stem if stems.count(p.stem) == 1 else f"{p.parent.name or 'input'}_{p.stem}"
        name, i = base, 2
        while name in taken or clash(name):
            name, i = f"{base}-{i}", i + 1
        taken.add(name)
        names.append(f"{name}_{method}.png")
    return names


def _estimate_one(args, params, estimate, path: Path, overlay_name: str):
    import numpy as np

    from jaxheading import io, overlay
    from jaxheading.runtime.conventions import scan_limits

    if args.method == "lidar":
        scan = io.load_scan(path)
        # the file's limits under the runtime's rule: untrustworthy ones give way to params'
        lo, hi = scan_limits(scan.get("range_min"), scan.get("range_max"), params.range_min,
                             params.range_max, np)
        p = params.replace(range_min=float(lo), range_max=float(hi))
        if p.median_window > scan["ranges"].size:
            raise io.InputError(f"median window {p.median_window} is longer than the "
                                f"{scan['ranges'].size}-beam scan")
        result = estimate(p, (scan["ranges"], scan["angles"]))
        record = _scan_record(path, result)
        if args.overlay:
            record["overlay"] = str(Path(args.overlay) / overlay_name)
            overlay.save_lidar_overlay(record["overlay"], scan["ranges"], scan["angles"],
                                       result, p.range_max)
        return record
    image = io.load_image(path)
    result = estimate(params, image)
    record = _image_record(path, image, result, args.method)
    if args.overlay and args.method != "cnn":
        depth = args.method == "depth"
        save = overlay.save_depth_overlay if depth else overlay.save_contour_overlay
        record["overlay"] = str(Path(args.overlay) / overlay_name)
        save(Path(record["overlay"]), image, result)
    return record


def _print_table(records):
    print(f"{'file':<40} {'sx':>6} {'sy':>6} {'yaw rate':>9} {'valid':>5}")
    for r in records:
        sx = "-" if r["sx"] is None else f"{r['sx']:.3f}"
        sy = "-" if r["sy"] is None else f"{r['sy']:.3f}"
        print(f"{r['file'][-40:]:<40} {sx:>6} {sy:>6} {r['yaw_rate']:>+9.4f} {str(r['valid']):>5}")


def cmd_estimate(args) -> int:
    from tqdm import tqdm

    from jaxheading.io import InputError

    try:
        check_weights_flag(args.method, args.weights)
        params, estimate = _estimators(args)
    except ValueError as err:
        raise CliError("estimate", err) from None
    failed, records = 0, []
    quiet = args.json or len(args.inputs) < 4
    paths = [Path(name) for name in args.inputs]
    names = _overlay_names(paths, args.method, args.overlay)
    bar = tqdm(list(zip(paths, names, strict=True)), desc=f"estimate {args.method}",
               disable=True if quiet else None, unit="file")  # None: no bar off a terminal
    for path, name in bar:
        try:
            record = _estimate_one(args, params, estimate, path, name)
        except Exception as err:  # one bad input never stops the others
            known = isinstance(err, (InputError, ValueError, TypeError, OSError))
            failed += 1
            CliError(path, err if known else f"{type(err).__name__}: {err} (an internal "
                     "error; please report it)", DATA).report()
            continue
        if args.json:
            print(jsonio.dumps(record), flush=True)
        else:
            records.append(record)
    if records:
        _print_table(records)
    return DATA if failed else 0


def cmd_demo(args) -> int:
    """Render the analytic tunnel, run every estimator on it and compare the turn directions."""
    import jax

    import jaxheading as jh
    from jaxheading import overlay, synthetic

    yaw = math.radians(args.yaw)
    image = synthetic.tunnel_frame(yaw=yaw, offset=args.offset, seed=args.seed)
    ranges, angles = synthetic.tunnel_scan(yaw=yaw, offset=args.offset, noise=0.01,
                                           seed=args.seed)
    truth_x = synthetic.vanishing_point_x(image.shape[1], yaw=yaw)
    results = {
        "depth": jax.jit(jh.depth_heading)(jh.DepthParams(), image),
        "contour": jax.jit(jh.contour_heading)(jh.ContourParams(), image),
        "lidar": jax.jit(jh.lidar_heading)(jh.LidarParams(), ranges, angles),
    }
    print(f"MAV yawed {args.yaw:+.1f} deg (+ = left), {args.offset:+.2f} m off the axis "
          f"(+ = left); the tunnel's far end is at x = {truth_x:.0f} px of 640.")
    print(f"{'method':<8} {'sx px':>7} {'yaw rate':>9}  turns")
    for name, r in results.items():
        sx = "-" if name == "lidar" else f"{float(r.sx):.1f}"
        rate = float(r.yaw_rate)
        turn = ("none: no valid reading" if not bool(r.valid) else
                "left" if rate > 0 else "right" if rate < 0 else "straight")
        print(f"{name:<8} {sx:>7} {rate:>+9.4f}  {turn}")
    out = Path(args.out)
    overlay.save_depth_overlay(out / "demo_depth.png", image, results["depth"])
    overlay.save_contour_overlay(out / "demo_contour.png", image, results["contour"])
    overlay.save_lidar_overlay(out / "demo_lidar.png", ranges, angles, results["lidar"],
                               jh.LidarParams().range_max)
    print(f"overlays written to {out}/")
    return 0


def _within(limit: float, unit: str):
    """An argparse type: a number within +-limit."""

    def parse(text: str) -> float:
        try:
            value = jsonio.number(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
        if not abs(value) <= limit:  # NaN too
            raise argparse.ArgumentTypeError(f"must be within +-{limit:g} {unit}, got {text}")
        return value

    parse.__name__ = "number"
    return parse


def add_parsers(sub) -> None:
    est = sub.add_parser("estimate", help="yaw-rate commands from image or scan files")
    est.add_argument("method", choices=schema.method_names())
    est.add_argument("inputs", nargs="+", metavar="INPUT",
                     help="PNG/JPEG images, or .npz/.csv/.json scans for lidar")
    est.add_argument("--json", action="store_true", help="one JSON object per input line")
    est.add_argument("--overlay", metavar="DIR", type=output_dir,
                     help="write overlay PNGs here (STEM_METHOD.png, unique per input)")
    add_weights(est)
    add_setting_flags(est)
    est.set_defaults(func=cmd_estimate)

    demo = sub.add_parser("demo", help="all estimators on an analytic tunnel frame and scan")
    demo.add_argument("--yaw", type=_within(89.0, "deg"), default=12.0,
                      help="MAV yaw off the axis, deg (within +-89)")
    demo.add_argument("--offset", type=_within(1.4, "m (the tunnel is 3.5 m wide)"),
                      default=0.3, help="lateral offset, m (within +-1.4)")
    demo.add_argument("--seed", type=seed, default=0)
    demo.add_argument("--out", type=output_dir, default="out/demo",
                      help="folder for the overlay PNGs")
    demo.set_defaults(func=cmd_demo)
