"""The `jaxheading` command line.

    jaxheading estimate {depth,contour,lidar} INPUT... [--json] [--overlay DIR]
                        [--beta B] [--theta-geom T] [--median-window N]
    jaxheading demo [--yaw DEG] [--offset M] [--out DIR]
    jaxheading fly --tunnel T --method M --drones N [--beta B] [--theta-geom G] [--seed S]
                   [--duration S] [--json] [--out DIR] [--video FILE.mp4]
    jaxheading tunnel T [--xml FILE]
    jaxheading sweep [--tunnel T] [--method M] [--cells 8x8] [--episodes R] [--out DIR] ...
    jaxheading tune [--search {cmaes,grad}] [--tunnel T] [--method M] [--budget N] ...

The top floor: it may import everything; nothing imports it. JAX loads only inside the
commands, so `jaxheading --help` is instant.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

CONTOUR_MODES = ("paper", "moments", "otsu2", "band")  # jaxheading.contour.MODES, no JAX


def _positive(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not (value > 0 and math.isfinite(value)):
        raise argparse.ArgumentTypeError(f"must be a finite number > 0, got {text}")
    return value


def _odd_window(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
    if value < 1 or value % 2 == 0:
        raise argparse.ArgumentTypeError(f"must be an odd integer >= 1, got {text}")
    return value


def _estimators(args):
    """(params, jitted estimator) for the chosen method; imports JAX."""
    import jax

    import jaxheading as jh

    if args.method == "lidar":
        params = jh.LidarParams(median_window=args.median_window)
        if args.theta_geom is not None:
            params = params.replace(theta_geom=args.theta_geom)
        return params, jax.jit(jh.lidar_heading)
    if args.method == "depth":
        params, fn = jh.DepthParams(), jh.depth_heading
    else:
        params, fn = jh.ContourParams(mode=args.contour_mode), jh.contour_heading
    if args.beta is not None:
        params = params.replace(beta=args.beta)
    return params, jax.jit(fn)


def _image_record(path, image, result, method):
    h, w = image.shape[:2]
    record = {
        "file": str(path), "method": method,
        "sx": float(result.sx) / w, "sy": float(result.sy) / h,
        "sx_px": float(result.sx), "sy_px": float(result.sy),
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


def _estimate_one(args, params, estimate, path: Path):
    from jaxheading import io, overlay

    if args.method == "lidar":
        scan = io.load_scan(path)
        p = params.replace(**{k: scan[k] for k in ("range_min", "range_max") if k in scan})
        if p.median_window > scan["ranges"].size:
            raise io.InputError(f"median window {p.median_window} is longer than the "
                                f"{scan['ranges'].size}-beam scan")
        result = estimate(p, scan["ranges"], scan["angles"])
        if args.overlay:
            overlay.save_lidar_overlay(Path(args.overlay) / f"{path.stem}_lidar.png",
                                       scan["ranges"], scan["angles"], result, p.range_max)
        return _scan_record(path, result)
    image = io.load_image(path)
    result = estimate(params, image)
    if args.overlay:
        depth = args.method == "depth"
        save = overlay.save_depth_overlay if depth else overlay.save_contour_overlay
        save(Path(args.overlay) / f"{path.stem}_{args.method}.png", image, result)
    return _image_record(path, image, result, args.method)


def _print_table(records):
    print(f"{'file':<40} {'sx':>6} {'sy':>6} {'yaw rate':>9} {'valid':>5}")
    for r in records:
        sx = "-" if r["sx"] is None else f"{r['sx']:.3f}"
        sy = "-" if r["sy"] is None else f"{r['sy']:.3f}"
        print(f"{r['file'][-40:]:<40} {sx:>6} {sy:>6} {r['yaw_rate']:>+9.4f} {str(r['valid']):>5}")


def cmd_estimate(args) -> int:
    from tqdm import tqdm

    from jaxheading.io import InputError

    if args.method != "lidar" and args.theta_geom is not None:
        print("jaxheading: --theta-geom applies to the lidar method only", file=sys.stderr)
        return 2
    if args.method == "lidar" and args.beta is not None:
        print("jaxheading: --beta applies to the camera methods only", file=sys.stderr)
        return 2
    params, estimate = _estimators(args)
    failed, records = 0, []
    quiet = args.json or len(args.inputs) < 4
    for name in tqdm(args.inputs, desc=f"estimate {args.method}", disable=quiet, unit="file"):
        path = Path(name)
        try:
            record = _estimate_one(args, params, estimate, path)
        except (InputError, ValueError, TypeError) as err:
            failed += 1
            print(f"jaxheading: {path}: {err}", file=sys.stderr)
            continue
        if args.json:
            print(json.dumps(record), flush=True)
        else:
            records.append(record)
    if records:
        _print_table(records)
    return 1 if failed else 0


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
        "lidar": jax.jit(jh.lidar_heading)(jh.LidarParams(median_window=5), ranges, angles),
    }
    print(f"MAV yawed {args.yaw:+.1f} deg (+ = left), {args.offset:+.2f} m off the axis "
          f"(+ = left); the tunnel's far end is at x = {truth_x:.0f} px of 640.")
    print(f"{'method':<8} {'sx px':>7} {'yaw rate':>9}  turns")
    for name, r in results.items():
        sx = "-" if name == "lidar" else f"{float(r.sx):.1f}"
        rate = float(r.yaw_rate)
        print(f"{name:<8} {sx:>7} {rate:>+9.4f}  {'left' if rate > 0 else 'right'}")
    out = Path(args.out)
    overlay.save_depth_overlay(out / "demo_depth.png", image, results["depth"])
    overlay.save_contour_overlay(out / "demo_contour.png", image, results["contour"])
    overlay.save_lidar_overlay(out / "demo_lidar.png", ranges, angles, results["lidar"], 12.0)
    print(f"overlays written to {out}/")
    return 0


def _count(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {text}")
    return value


def _flight_setup(args):
    """(world, config, gains) for `fly`: paper gains unless --beta/--theta-geom override."""
    from sim.rollout import FlightConfig, paper_gains, tunnel_duration
    from sim.world import make_world

    world = make_world(args.tunnel)
    duration = args.duration or tunnel_duration(world)
    config = FlightConfig(method=args.method, duration=float(duration),
                          trace=bool(args.out or args.video), avoid_walls=args.avoid_walls,
                          contour_mode=args.contour_mode)
    gains = paper_gains(args.method)
    if args.beta is not None:
        gains = gains.replace(beta=args.beta)
    if args.theta_geom is not None:
        gains = gains.replace(theta_geom=args.theta_geom)
    return world, config, gains


def cmd_fly(args) -> int:
    """Fly N MAVs down a tunnel in closed loop and report the metrics."""
    import jax
    from tqdm import tqdm

    from sim import report
    from sim.rollout import _timing, fly_chunked

    world, config, gains = _flight_setup(args)
    n_ticks = _timing(world, config)[2]
    keys = jax.random.split(jax.random.key(args.seed), args.drones)
    with tqdm(total=n_ticks, desc=f"fly {args.method} x{args.drones}", unit="tick",
              disable=args.json, leave=False) as bar:
        metrics, trace = fly_chunked(world, config, gains, keys, progress=bar.update)
    summary = report.aggregate(metrics)
    drones = report.per_drone(metrics)
    if args.json:
        print(json.dumps({"tunnel": args.tunnel_text, "method": args.method,
                          "drones": args.drones, "seed": args.seed,
                          "beta": float(gains.beta), "theta_geom": float(gains.theta_geom),
                          "duration": config.duration, **summary, "per_drone": drones}))
    else:
        print(f"tunnel {args.tunnel_text}, method {args.method}, {args.drones} drones, "
              f"beta {float(gains.beta):.3g}, theta_geom {float(gains.theta_geom):.3g}")
        for key, value in summary.items():
            print(f"  {key:<20} {value:10.4f}")
        if args.drones <= 16:
            print(f"\n  {'drone':>5} {'success':>8} {'crashed':>8} {'progress m':>11} "
                  f"{'lateral m':>10} {'flips/s':>8}")
            for i, d in enumerate(drones):
                print(f"  {i:>5} {str(bool(d['success'])):>8} {str(bool(d['crashed'])):>8} "
                      f"{d['progress']:>11.2f} {d['rms_lateral']:>10.3f} "
                      f"{d['sign_flips_per_s']:>8.3f}")
    if args.out:
        out = Path(args.out)
        tick_dt = _timing(world, config)[3]
        report.save_topdown(out / "topdown.png", world, trace, metrics)
        report.save_yaw_rates(out / "yaw_rate.png", trace, tick_dt, args.method)
        report.save_camera_strip(out / "frames.png", world, config, gains, trace)
        if not args.json:
            print(f"plots written to {out}/")
    if args.video:
        with tqdm(total=n_ticks, desc="video", unit="frame", disable=args.json,
                  leave=False) as bar:
            report.write_video(args.video, world, config, gains, trace, progress=bar.update)
        if not args.json:
            print(f"video written to {args.video}")
    return 0


def cmd_tunnel(args) -> int:
    """Describe a tunnel and optionally write it as MJCF for MuJoCo's viewer."""
    from sim.tunnel import export_xml, tunnel_meta

    meta = tunnel_meta(args.tunnel)
    print(json.dumps(args.tunnel.to_dict()))
    print(f"centreline {meta.length:.1f} m, {len(meta.capsule_radius)} pipes, "
          f"{len(meta.box_half)} crates")
    if args.xml:
        path = export_xml(args.tunnel, args.xml)
        print(f"MJCF written to {path} (open with: python -m mujoco.viewer --mjcf={path})")
    return 0


def _experiment_settings(args, defaults: dict) -> dict:
    """--config FILE, then the flags given on the command line, over the defaults."""
    settings = {}
    if args.config:
        try:
            settings = json.loads(Path(args.config).read_text())
        except (OSError, json.JSONDecodeError) as err:
            raise ValueError(f"--config {args.config}: {err}") from None
        settings.pop("command", None)
    for key in defaults:
        value = getattr(args, key, None)
        if value is not None:
            settings[key] = value
    from train.tune import check_settings

    return check_settings(settings, defaults)


def _run_experiment(args, name: str) -> int:
    """Settings from --config and the flags, checked before anything compiles, then run."""
    from train import tune

    defaults = tune.TUNE_DEFAULTS if name == "tune" else tune.SWEEP_DEFAULTS
    try:
        settings = _experiment_settings(args, defaults)
    except ValueError as err:
        print(f"jaxheading {name}: {err}", file=sys.stderr)
        return 2
    (tune.run_tune if name == "tune" else tune.run_sweep_report)(settings)
    return 0


def cmd_tune(args) -> int:
    """Tune a method's gains by CMA-ES or gradient descent; print paper vs tuned."""
    return _run_experiment(args, "tune")


def cmd_sweep(args) -> int:
    """Grid-sweep a method's two gains; resumable; heatmaps and the best cell's bundle."""
    return _run_experiment(args, "sweep")


def _add_experiment_args(parser):
    """Flags shared by sweep and tune; None means 'from --config, else the default'."""
    parser.add_argument("--config", metavar="FILE",
                        help="a report's config.json: re-run that experiment")
    parser.add_argument("--tunnel", metavar="T",
                        help="preset, random:SEED or JSON file (default mjolkudd)")
    parser.add_argument("--method", help="lidar (default), depth or contour")
    parser.add_argument("--seed", type=int)
    parser.add_argument("--out", metavar="DIR", help="report folder")
    parser.add_argument("--episodes", type=int, help="episodes per candidate")
    parser.add_argument("--eval-episodes", type=int, dest="eval_episodes",
                        help="episodes for the before/after evaluation")
    parser.add_argument("--duration", type=float, help="s per episode (0: fly the tunnel)")


def _add_tunnel(parser, positional=False):
    names = ["tunnel"] if positional else ["--tunnel"]
    kwargs = {} if positional else {"default": "mjolkudd"}
    parser.add_argument(*names, metavar="T", **kwargs,
                        help="preset (mjolkudd, mine790, straight), random:SEED, or a "
                             "JSON file of generator parameters (see README)")


def _parse_tunnel(parser, args):
    """Turn args.tunnel into a TunnelSpec (keeping the text); a bad one is a usage error."""
    from sim.tunnel import parse_tunnel

    args.tunnel_text = args.tunnel
    try:
        args.tunnel = parse_tunnel(args.tunnel)
    except ValueError as err:
        parser.error(f"argument --tunnel: {err}")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="jaxheading", description=__doc__.split("\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)

    est = sub.add_parser("estimate", help="yaw-rate commands from image or scan files")
    est.add_argument("method", choices=("depth", "contour", "lidar"))
    est.add_argument("inputs", nargs="+", metavar="INPUT",
                     help="PNG/JPEG images, or .npz/.csv/.json scans for lidar")
    est.add_argument("--json", action="store_true", help="one JSON object per input line")
    est.add_argument("--overlay", metavar="DIR", help="write overlay PNGs here")
    est.add_argument("--beta", type=_positive, help="camera gain divisor (paper 1.25 / 2.5)")
    est.add_argument("--theta-geom", type=_positive, help="lidar divisor, rad (paper pi/3)")
    est.add_argument("--contour-mode", choices=CONTOUR_MODES, default="otsu2",
                     help="method b variant: paper (the literal box centre), moments, otsu2 "
                          "(default: scored best in the sim), band")
    est.add_argument("--median-window", type=_odd_window, default=1,
                     help="lidar median filter over N neighbouring beams (odd; 1 = off)")
    est.set_defaults(func=cmd_estimate)

    demo = sub.add_parser("demo", help="all estimators on an analytic tunnel frame and scan")
    demo.add_argument("--yaw", type=float, default=12.0, help="MAV yaw off the axis, deg")
    demo.add_argument("--offset", type=float, default=0.3, help="lateral offset, m")
    demo.add_argument("--seed", type=int, default=0)
    demo.add_argument("--out", default="out/demo", help="folder for the overlay PNGs")
    demo.set_defaults(func=cmd_demo)

    fly = sub.add_parser("fly", help="fly MAVs down a simulated tunnel in closed loop")
    _add_tunnel(fly)
    fly.add_argument("--method", choices=("lidar", "depth", "contour"), default="lidar")
    fly.add_argument("--drones", type=_count, default=16)
    fly.add_argument("--beta", type=_positive, help="camera gain divisor (paper 1.25 / 2.5)")
    fly.add_argument("--theta-geom", type=_positive, help="lidar divisor, rad (paper pi/3)")
    fly.add_argument("--contour-mode", choices=CONTOUR_MODES, default="otsu2")
    fly.add_argument("--seed", type=int, default=0)
    fly.add_argument("--duration", type=_positive, help="s (default: the tunnel at 0.5 m/s "
                     "plus 30%%)")
    fly.add_argument("--avoid-walls", action="store_true",
                     help="add the paper's potential-field lateral avoidance from the lidar")
    fly.add_argument("--json", action="store_true", help="one JSON object with the metrics")
    fly.add_argument("--out", metavar="DIR", help="write top-down, yaw-rate and frame plots")
    fly.add_argument("--video", metavar="FILE.mp4", help="drone 0's camera and top-down view")
    fly.set_defaults(func=cmd_fly)

    sweep = sub.add_parser("sweep", help="grid sweep over a method's gains (resumable)")
    _add_experiment_args(sweep)
    sweep.add_argument("--cells", help="grid size, e.g. 8x8 (default)")
    sweep.add_argument("--chunk", type=int, help="episodes per batch (default 64)")
    sweep.set_defaults(func=cmd_sweep)

    tune = sub.add_parser("tune", help="tune a method's gains (the main job)")
    _add_experiment_args(tune)
    tune.add_argument("--search", choices=("cmaes", "grad"), help="default cmaes")
    tune.add_argument("--budget", type=int, help="search rollouts (default 192)")
    tune.add_argument("--population", type=int, help="CMA-ES population (default 8)")
    tune.add_argument("--horizon", type=float, help="gradient horizon, s (default 12)")
    tune.add_argument("--learning-rate", type=float, dest="learning_rate")
    tune.set_defaults(func=cmd_tune)

    tunnel = sub.add_parser("tunnel", help="describe a tunnel; export it as MJCF")
    _add_tunnel(tunnel, positional=True)
    tunnel.add_argument("--xml", metavar="FILE", help="write the tunnel and MAV as MJCF")
    tunnel.set_defaults(func=cmd_tunnel)
    return parser


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command in ("fly", "tunnel"):
        _parse_tunnel(parser, args)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
