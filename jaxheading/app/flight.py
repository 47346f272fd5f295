"""`jaxheading fly` and `jaxheading tunnel`: closed-loop flights in the simulator."""

from __future__ import annotations

import json
from pathlib import Path

from jaxheading.app.common import (
    DATA,
    CliError,
    add_tunnel,
    add_weights,
    at_most,
    check_weights_flag,
    duration,
    output_dir,
    output_file,
    seed,
)
from jaxheading.app.flags import add_setting_flags, settings_from_flags
from jaxheading.runtime import schema


def _flight_setup(args):
    """(world, config, params) for `fly`: the paper's settings, then the setting flags."""
    from jaxheading.params import params_from_settings
    from jaxheading.sim.rollout import FlightConfig, tunnel_duration
    from jaxheading.sim.world import make_world

    check_weights_flag(args.method, args.weights)
    settings = settings_from_flags(args, args.method)
    cnn = None
    if args.weights:
        from jaxheading.cnn import load_model

        try:
            cnn = load_model(args.weights)
        except ValueError as err:  # BundleError too: the file is at fault, not the flags
            raise CliError(None, err, DATA) from None  # names the file
        settings["size"] = cnn.arch.size
    params = params_from_settings(args.method, settings)
    world = make_world(args.tunnel)
    duration = args.duration or tunnel_duration(world)
    config = FlightConfig(method=args.method, duration=float(duration),
                          trace=bool(args.out or args.video), avoid_walls=args.avoid_walls,
                          cnn=cnn)
    return world, config, params


def cmd_fly(args) -> int:
    """Fly N MAVs down a tunnel in closed loop and report the metrics."""
    import jax
    from tqdm import tqdm

    from jaxheading.sim import plots, video
    from jaxheading.sim.metrics import aggregate, per_drone
    from jaxheading.sim.rollout import fly_chunked, timing
    from jaxheading.train.space import gains_of

    try:
        world, config, params = _flight_setup(args)
    except ValueError as err:
        raise CliError("fly", err) from None
    n_ticks = timing(world, config)[2]
    keys = jax.random.split(jax.random.key(args.seed), args.drones)
    with tqdm(total=n_ticks, desc=f"fly {args.method} x{args.drones}", unit="tick",
              disable=True if args.json else None, leave=False) as bar:
        metrics, trace = fly_chunked(world, config, params, keys, progress=bar.update)
    summary = aggregate(metrics)
    drones = per_drone(metrics)
    gains = gains_of(params)
    if args.json:
        print(json.dumps({"tunnel": args.tunnel_text, "method": args.method,
                          "drones": args.drones, "seed": args.seed,
                          **gains, "duration": config.duration, **summary,
                          "per_drone": drones}))
    else:
        print(f"tunnel {args.tunnel_text}, method {args.method}, {args.drones} drones, "
              + ", ".join(f"{k} {v:.3g}" for k, v in gains.items()))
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
        tick_dt = timing(world, config)[3]
        plots.save_topdown(out / "topdown.png", world, trace, metrics)
        plots.save_yaw_rates(out / "yaw_rate.png", trace, tick_dt, args.method)
        plots.save_camera_strip(out / "frames.png", world, config, params, trace)
        if not args.json:
            print(f"plots written to {out}/")
    if args.video:
        with tqdm(total=n_ticks, desc="video", unit="frame", disable=True if args.json else None,
                  leave=False) as bar:
            video.write_video(args.video, world, config, params, trace, progress=bar.update)
        if not args.json:
            print(f"video written to {args.video}")
    return 0


def cmd_tunnel(args) -> int:
    """Describe a tunnel and optionally write it as MJCF for MuJoCo's viewer."""
    from jaxheading.sim.tunnel import tunnel_meta
    from jaxheading.sim.world import export_xml

    meta = tunnel_meta(args.tunnel)
    print(json.dumps(args.tunnel.to_dict()))
    print(f"centreline {meta.length:.1f} m, {len(meta.capsule_radius)} pipes, "
          f"{len(meta.box_half)} crates")
    if args.xml:
        path = export_xml(args.tunnel, args.xml)
        print(f"MJCF written to {path} (open with: python -m mujoco.viewer --mjcf={path})")
    return 0


# flag dest -> estimator setting, for `export`


def add_parsers(sub) -> None:
    fly = sub.add_parser("fly", help="fly MAVs down a simulated tunnel in closed loop")
    add_tunnel(fly)
    fly.add_argument("--method", choices=schema.method_names(), default="lidar")
    add_weights(fly)
    fly.add_argument("--drones", type=at_most(schema.RUN_LIMITS["batch"]), default=16,
                     help=f"at most {schema.RUN_LIMITS['batch']}, and what fits in memory")
    fly.add_argument("--seed", type=seed, default=0)
    fly.add_argument("--duration", type=duration, help="s (default: the tunnel at 0.5 m/s "
                     "plus 30%%)")
    fly.add_argument("--avoid-walls", action="store_true",
                     help="add the paper's potential-field lateral avoidance from the lidar")
    fly.add_argument("--json", action="store_true", help="one JSON object with the metrics")
    fly.add_argument("--out", metavar="DIR", type=output_dir,
                     help="write top-down, yaw-rate and frame plots")
    fly.add_argument("--video", metavar="FILE.mp4", type=output_file,
                     help="drone 0's camera and top-down view")
    add_setting_flags(fly)
    fly.set_defaults(func=cmd_fly, tunnel_arg=True)

    tunnel = sub.add_parser("tunnel", help="describe a tunnel; export it as MJCF")
    add_tunnel(tunnel, positional=True)
    tunnel.add_argument("--xml", metavar="FILE", type=output_file,
                        help="write the tunnel and MAV as MJCF")
    tunnel.set_defaults(func=cmd_tunnel, tunnel_arg=True)
