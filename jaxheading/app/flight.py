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
    check_report_out,
    check_weights_flag,
    duration,
    keep_inputs,
    load_cnn,
    output_dir,
    output_file,
    positive,
    report_dir,
    seed,
)
from jaxheading.app.flags import add_setting_flags, settings_from_flags
from jaxheading.output import drop_stale
from jaxheading.runtime import jsonio, schema


def _bundle_flight(args):
    """(params, cnn) of `--bundle`: exactly its settings; flags that would change them are
    refused, so the flight is the bundle's."""
    from jaxheading.export import load_flight

    if args.weights:
        raise ValueError("--bundle holds its own network: give --bundle or --weights")
    try:
        params, cnn, bundle = load_flight(args.bundle)
    except ValueError as err:  # BundleError: the file is at fault, not the flags
        raise CliError(None, err, DATA) from None  # names the file
    if args.method not in (None, bundle.method):
        raise ValueError(f"--method {args.method}, but --bundle {args.bundle} is a "
                         f"{bundle.method} bundle")
    args.method = bundle.method
    flags = settings_from_flags(args, bundle.method)
    if flags:
        raise ValueError(f"--bundle flies the bundle's own settings; drop "
                         f"{', '.join(sorted(flags))} (or `jaxheading export --bundle` a "
                         f"changed copy first)")
    return params, cnn


def _flight_setup(args):
    """(world, config, params) for `fly`: a bundle's settings (`--bundle`), or the paper's
    settings and then the setting flags."""
    from jaxheading.params import params_from_settings
    from jaxheading.sim.rollout import FlightConfig, tunnel_duration
    from jaxheading.sim.world import make_world

    if args.bundle:
        params, cnn = _bundle_flight(args)
    else:
        args.method = args.method or "lidar"
        check_weights_flag(args.method, args.weights)
        settings = settings_from_flags(args, args.method)
        cnn = None
        if args.weights:
            cnn = load_cnn(args.weights, settings)
        params = params_from_settings(args.method, settings)
    world = make_world(args.tunnel)
    duration = args.duration or tunnel_duration(world)
    config = FlightConfig(method=args.method, duration=float(duration),
                          trace=bool(args.out or args.video), cnn=cnn, **_field(args))
    return world, config, params


def _video_file(text: str) -> str:
    """--video: a writable file whose name ends in .mp4, checked before anything flies
    (ffmpeg refused other names only after the whole flight)."""
    import argparse

    if not text.lower().endswith(".mp4"):
        raise argparse.ArgumentTypeError(f"must be a .mp4 file name, got {text!r}")
    return output_file(text)


def _add_field_flags(parser) -> None:
    """--avoid-walls and --field-gain (fly and evaluate)."""
    parser.add_argument("--avoid-walls", action="store_true", dest="avoid_walls",
                        help="add a sideways push from the 2D lidar, away from the nearer "
                             "wall (the paper's section 4 navigation stack): the estimator "
                             "steers the heading, the push keeps the MAV off the walls")
    parser.add_argument("--field-law", choices=list(schema.FIELD_LAWS), dest="field_law",
                        help="inverse_square: the paper's field, 1/r^2 from the side beams; "
                             "balance: proportional to half the difference of the nearest "
                             "left and right returns, the same push at any tunnel width "
                             f"(default: {schema.FIELD_LAW}; needs --avoid-walls)")
    parser.add_argument("--field-gain", type=positive, dest="field_gain",
                        help="the law's gain: m/s per 1/m^2 (inverse_square) or 1/s (balance) "
                             "(default: FlightConfig's; needs --avoid-walls)")


def _field(args) -> dict:
    """FlightConfig keywords of the field flags."""
    for flag, value in (("--field-law", args.field_law), ("--field-gain", args.field_gain)):
        if value is not None and not args.avoid_walls:
            raise CliError(flag, "needs --avoid-walls")
    law = {} if args.field_law is None else {"field_law": args.field_law}
    named = args.field_law or schema.FIELD_LAW
    gain = {} if args.field_gain is None else {schema.FIELD_LAWS[named]: args.field_gain}
    return {"avoid_walls": args.avoid_walls, **law, **gain}


FLY_PLOTS = ("topdown.png", "yaw_rate.png", "frames.png")  # what `fly --out` writes


def cmd_fly(args) -> int:
    """Fly N MAVs down a tunnel in closed loop and report the metrics."""
    from tqdm import tqdm

    from jaxheading.sim import plots, video
    from jaxheading.sim.bank import tunnel_of
    from jaxheading.sim.metrics import aggregate, per_drone
    from jaxheading.sim.rollout import flown_duration, fly_chunked, timing
    from jaxheading.train.space import gains_of
    from jaxheading.train.sweep import episode_keys

    inputs = {"--tunnel": args.tunnel_text, "--bundle": args.bundle, "--weights": args.weights}
    if args.out:
        keep_inputs("--out", [Path(args.out) / name for name in FLY_PLOTS], inputs)
    if args.video:
        keep_inputs("--video", [args.video], inputs)
    try:
        world, config, params = _flight_setup(args)
    except ValueError as err:
        raise CliError("fly", err) from None
    n_ticks = timing(world, config)[2]
    keys = episode_keys(args.seed, args.drones)  # drone j flies episode j, as in tune/evaluate
    tunnel = tunnel_of(world, args.tunnel_sensors) if args.tunnel_sensors else None
    with tqdm(total=n_ticks, desc=f"fly {args.method} x{args.drones}", unit="tick",
              disable=True if args.json else None, leave=False) as bar:
        metrics, trace = fly_chunked(world, config, params, keys, progress=bar.update,
                                     tunnel=tunnel)
    summary = aggregate(metrics)
    drones = per_drone(metrics)
    gains = gains_of(params)
    if args.json:
        print(jsonio.dumps({"tunnel": args.tunnel_text, "method": args.method,
                          "drones": args.drones, "seed": args.seed,
                          **gains, "duration": flown_duration(world, config), **summary,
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
        topdown, yaw_rate, frames = (out / name for name in FLY_PLOTS)
        plots.save_topdown(topdown, world, trace, metrics)
        plots.save_yaw_rates(yaw_rate, trace, tick_dt, args.method)
        plots.save_camera_strip(frames, world, config, params, trace)
        if not args.json:
            print(f"plots written to {out}/")
    if args.video:
        with tqdm(total=n_ticks, desc="video", unit="frame", disable=True if args.json else None,
                  leave=False) as bar:
            video.write_video(args.video, world, config, params, trace, progress=bar.update)
        if not args.json:
            print(f"video written to {args.video}")
    return 0


def _recorded_tunnels(prov: dict, where: str):
    """The family (a `sim.families.Family`) or the tunnel (a `TunnelSpec`) that tune and
    sweep record in a provenance beside its name ("family", "tunnel_spec"), or None: a
    family file edited since, or a relative path read from another folder, must not
    change what the bundle is judged on."""
    from jaxheading.sim import families
    from jaxheading.sim.tunnel import TunnelSpec

    try:
        if prov.get("tunnels") and "family" in prov:
            return families.family_from_dict(prov["family"], str(prov["tunnels"]),
                                             "family")
        if prov.get("tunnel") and "tunnel_spec" in prov:
            if not isinstance(prov["tunnel_spec"], dict):
                raise ValueError("tunnel_spec must be an object of generator parameters")
            return TunnelSpec.from_dict(prov["tunnel_spec"])
    except (TypeError, ValueError) as err:  # free-form in a bundle: check what we act on
        raise CliError(where, f"{err}; pass --tunnels"[:300], DATA) from None
    return None


def _evaluation_plan(args, bundle):
    """(tunnels text, seed, recorded) for `evaluate`: the flags, else what the bundle's
    provenance says it was tuned on, the family or tunnel it recorded (`_recorded_tunnels`,
    None when --tunnels is given or none is recorded) and the seed its tune judged with
    (tune's seed + 1)."""
    from jaxheading.train.tune import TUNE_DEFAULTS, TUNE_SEED_MAX

    prov = bundle.provenance or {}
    where = f"{args.bundle}: provenance"
    tunnels = args.tunnels or prov.get("tunnels") or prov.get("tunnel") or \
        TUNE_DEFAULTS["tunnels"]
    if not isinstance(tunnels, str):  # free-form in a bundle: check what we act on
        raise CliError(where, f"tunnels must be a tunnel or family name, got "
                       f"{tunnels!r:.200}; pass --tunnels", DATA)
    recorded = None if args.tunnels else _recorded_tunnels(prov, where)
    seed, tuned = args.seed, prov.get("seed")
    if seed is None and tuned is not None:  # tune judged with its seed + 1
        most = TUNE_SEED_MAX  # so that seed + 1 is a --seed
        if isinstance(tuned, bool) or not isinstance(tuned, int) or not 0 <= tuned <= most:
            raise CliError(where, f"seed must be an integer in [0, {most}], got "
                           f"{tuned!r:.200} (evaluate flies seed + 1); pass --seed", DATA)
        seed = tuned + 1
    seed = 0 if seed is None else seed
    return tunnels, seed, recorded


def cmd_evaluate(args) -> int:
    """Fly a bundle (and the paper's gains) on held-out tunnels; per tunnel, per curvature
    bin and overall, with a robustness plot."""
    from jaxheading.export import load_flight
    from jaxheading.params import default_params
    from jaxheading.sim import families
    from jaxheading.sim.bank import make_bank, single_bank
    from jaxheading.sim.rollout import FlightConfig, field_gain_of
    from jaxheading.sim.tunnel import parse_tunnel
    from jaxheading.train import report
    from jaxheading.train.evaluation import (
        comparison_table,
        evaluate_bank,
        plot_robustness,
        runner_for,
    )

    try:
        params, cnn, bundle = load_flight(args.bundle)
    except ValueError as err:
        raise CliError(None, err, DATA) from None
    tunnels, seed, recorded = _evaluation_plan(args, bundle)
    if args.out:  # no output may replace the bundle or a tunnels file flown
        problem = check_report_out(args.out, "evaluate", {
            "the bundle": args.bundle, "--tunnels": tunnels if recorded is None else None})
        if problem:
            raise CliError("--out", problem)
    try:
        if isinstance(recorded, families.Family) or (recorded is None and
                                                      families.is_family(tunnels)):
            family = recorded or families.load_family(tunnels)
            bank = make_bank(family, families.seeds(family, args.split, args.eval_tunnels))
        else:
            bank = single_bank(recorded or parse_tunnel(tunnels))
    except ValueError as err:
        raise CliError("--tunnels", err) from None
    config = FlightConfig(method=bundle.method, duration=args.duration or bank.duration,
                          cnn=cnn, **_field(args))
    runner = runner_for(bank.world, config, bank, args.episodes)
    named = {}
    if not args.no_paper:
        paper = default_params(bundle.method)
        if cnn is not None:
            paper = paper.replace(size=params.size)
        named["paper"] = evaluate_bank(runner, paper, bank, args.episodes, seed)
    named["bundle"] = evaluate_bank(runner, params, bank, args.episodes, seed)
    field = (f", {config.field_law} field gain {field_gain_of(config):g}"
             if config.avoid_walls else "")
    where = (f"{args.split} tunnels of {tunnels} ({bank.size} tunnels, {args.episodes} "
             f"episodes, seed {seed}{field})")
    record = {"bundle": str(args.bundle), "method": bundle.method, "tunnels": tunnels,
              "split": args.split, "seed": seed, "episodes": args.episodes,
              "avoid_walls": config.avoid_walls,
              "field_law": config.field_law if config.avoid_walls else None,
              "field_gain": field_gain_of(config) if config.avoid_walls else None,
              **{k: {"overall": v.overall, "bins": v.bins, "worst": v.worst()}
                 for k, v in named.items()}}
    if args.json:
        print(jsonio.dumps(record))  # strict: an open bin edge (inf) is null
    else:
        print(f"{bundle.method} bundle {args.bundle} on {where}:")
        print(comparison_table(named))
        ev = named["bundle"]
        from jaxheading.sim.families import is_family, member_name

        name = ((lambda seed: member_name(tunnels, seed)) if is_family(tunnels) else
                (lambda seed: tunnels))
        print("worst tunnels: " + ", ".join(
            f"{name(r['seed'])} (cost {r['cost']:.2f})" for r in ev.worst()))
    if args.out:
        out = Path(args.out)
        report.write_json(out / "evaluation.json", record)
        drop_stale(out, "tunnels_*.csv", [f"tunnels_{name}.csv" for name in named])
        for name, ev in named.items():
            report.write_csv(out / f"tunnels_{name}.csv", ev.tunnels)
        plot_robustness(out / "robustness.png", named,
                        f"{bundle.method}: {'paper vs bundle' if len(named) > 1 else 'bundle'}"
                        f" on {args.split} tunnels of {tunnels}")
        if not args.json:
            print(f"evaluation written to {out}/")
    return 0


def cmd_tunnel(args) -> int:
    """Describe a tunnel and optionally write it as MJCF for MuJoCo's viewer."""
    from jaxheading.sim.tunnel import tunnel_meta
    from jaxheading.sim.world import export_xml

    if args.xml:
        keep_inputs("--xml", [args.xml], {"the tunnel file": args.tunnel_text})
    meta = tunnel_meta(args.tunnel)
    print(json.dumps(args.tunnel.to_dict()))
    print(f"centreline {meta.length:.1f} m, {len(meta.capsule_radius)} pipes, "
          f"{len(meta.box_half)} crates")
    if args.xml:
        try:
            path = export_xml(args.tunnel, args.xml)
        except OSError as err:  # a full disk, a device that refuses writes
            raise CliError("--xml", f"cannot write {args.xml}: {err.strerror or err}") from None
        print(f"MJCF written to {path} (open with: python -m mujoco.viewer --mjcf={path})")
    return 0


# flag dest -> estimator setting, for `export`


def add_parsers(sub) -> None:
    fly = sub.add_parser("fly", help="fly MAVs down a simulated tunnel in closed loop")
    add_tunnel(fly)
    fly.add_argument("--method", choices=schema.method_names(),
                     help="default lidar, or the bundle's")
    add_weights(fly)
    fly.add_argument("--bundle", metavar="B",
                     help="fly this exported bundle (any method) with exactly its settings")
    fly.add_argument("--drones", type=at_most(schema.RUN_LIMITS["batch"]), default=16,
                     help=f"at most {schema.RUN_LIMITS['batch']}, and what fits in memory")
    fly.add_argument("--seed", type=seed, default=0)
    fly.add_argument("--duration", type=duration, help="s (default: the tunnel at 0.5 m/s "
                     "plus 30%%)")
    _add_field_flags(fly)
    fly.add_argument("--json", action="store_true", help="one JSON object with the metrics")
    fly.add_argument("--out", metavar="DIR", type=output_dir,
                     help="write top-down, yaw-rate and frame plots")
    fly.add_argument("--video", metavar="FILE.mp4", type=_video_file,
                     help="drone 0's camera and top-down view")
    add_setting_flags(fly)
    fly.set_defaults(func=cmd_fly, tunnel_arg=True)

    ev = sub.add_parser("evaluate", help="fly a bundle on held-out tunnels of a family: "
                        "per tunnel, per curvature bin, a robustness plot")
    ev.add_argument("bundle", metavar="BUNDLE", help="an exported bundle folder")
    ev.add_argument("--tunnels", metavar="T",
                    help="a family (mixed, mjolkudd-like, mine790-like, a .json of ranges) or "
                         "one tunnel; default: what the bundle was tuned on, as its "
                         "provenance records it (not the file of that name now)")
    ev.add_argument("--split", choices=("heldout", "train"), default="heldout",
                    help="the family's seeds to fly (default heldout)")
    ev.add_argument("--eval-tunnels", type=at_most(4096), default=16, dest="eval_tunnels",
                    help="tunnels of the family (default 16)")
    ev.add_argument("--episodes", type=at_most(schema.RUN_LIMITS["batch"]), default=32,
                    help="episodes in all, round robin over the tunnels (default 32)")
    ev.add_argument("--seed", type=seed, help="episode seed (default: the bundle's tune "
                    "seed + 1, the one its tune judged with)")
    ev.add_argument("--duration", type=duration, help="s (default: the longest tunnel)")
    _add_field_flags(ev)
    ev.add_argument("--no-paper", action="store_true", dest="no_paper",
                    help="skip the paper's gains (flown on the same episodes by default)")
    ev.add_argument("--json", action="store_true", help="one JSON object")
    ev.add_argument("--out", metavar="DIR", type=report_dir("evaluate"),
                    help="write evaluation.json, per-tunnel CSVs and robustness.png")
    ev.set_defaults(func=cmd_evaluate)

    tunnel = sub.add_parser("tunnel", help="describe a tunnel; export it as MJCF")
    add_tunnel(tunnel, positional=True)
    tunnel.add_argument("--xml", metavar="FILE", type=output_file,
                        help="write the tunnel and MAV as MJCF")
    tunnel.set_defaults(func=cmd_tunnel, tunnel_arg=True)
