"""`jaxheading export` and `jaxheading replay`: runtime bundles, written and replayed."""

from __future__ import annotations

from jaxheading.app.common import DATA, CliError, output_dir
from jaxheading.app.flags import add_setting_flags, settings_from_flags
from jaxheading.runtime import jsonio, schema


def _export_settings(args) -> dict:
    """The settings given by --set KEY=VALUE (VALUE read as JSON, else a bare word)."""
    settings = {}
    for item in args.set or []:
        key, sep, text = item.partition("=")
        if not sep or not key.strip():
            raise ValueError(f"--set {item!r}: expected KEY=VALUE")
        try:
            value = jsonio.loads(text)
        except ValueError:
            value = text  # a bare word such as --set mode=paper
        name = key.strip().replace("-", "_")
        if name in settings and settings[name] != value:  # the last one won without a word
            raise ValueError(f"--set {name}={settings[name]!r} and --set {name}={value!r} "
                             f"disagree; give one")
        settings[name] = value
    return settings


def _merge_settings(flags: dict, given: dict) -> dict:
    """The settings of the setting flags and of --set together; ValueError where both name
    one setting with different values (the flag was dropped without a word)."""
    for name in sorted(set(flags) & set(given)):
        if flags[name] != given[name]:
            raise ValueError(f"--{name.replace('_', '-')} {flags[name]!r} and --set "
                             f"{name}={given[name]!r} disagree; give one")
    return {**flags, **given}


def _export(args):
    """Write the bundle `export` asks for; returns its path."""
    from jaxheading.runtime.bundle import default_estimator, read_bundle, write_bundle

    settings = _export_settings(args)
    if args.bundle:  # start from an existing bundle: its settings, weights and history
        if args.weights:
            raise ValueError("give --weights or --bundle, not both")
        try:
            source = read_bundle(args.bundle)
        except ValueError as err:  # BundleError: the file is at fault, not the flags
            raise CliError(None, err, DATA) from None
        if args.method and args.method != source.method:
            raise ValueError(f"--method {args.method}, but --bundle {args.bundle} is a "
                             f"{source.method} bundle")
        settings = _merge_settings(settings_from_flags(args, source.method), settings)
        provenance = {"command": "export", "changed": settings,
                      "source": {"bundle": str(args.bundle), **source.provenance}}
        return write_bundle(args.out, source.method, {**source.estimator, **settings},
                            source.weights, provenance)
    if not args.method:
        raise ValueError("--method is required (or --bundle B to start from a bundle)")
    settings = _merge_settings(settings_from_flags(args, args.method), settings)
    spec = schema.method(args.method)
    estimator = {**default_estimator(args.method), **settings}
    weights = None
    if spec.weights:
        if not args.weights:
            raise ValueError(f"method {args.method} needs --weights W.npz (or --bundle B)")
        from jaxheading.cnn import load_model, weights_dict

        try:
            model = load_model(args.weights, estimator["size"])
        except ValueError as err:
            raise CliError(None, err, DATA) from None  # names the file
        if settings.get("size", model.arch.size) != model.arch.size:
            raise ValueError(f"--size {settings['size']}: the network in {args.weights} takes "
                             f"{model.arch.size} px images (leave --size out to use it)")
        estimator.update(arch=model.arch.to_dict(), size=model.arch.size)
        weights = {"cnn": weights_dict(model)}
    elif args.weights:
        raise ValueError(f"--weights applies to method cnn only, not {args.method}")
    provenance = {"command": "export", "settings": settings, "weights_file": args.weights}
    return write_bundle(args.out, args.method, estimator, weights, provenance)


def cmd_export(args) -> int:
    """Write a runtime bundle: paper settings, flags over them, CNN weights if any."""
    from jaxheading.runtime.bundle import read_bundle

    try:
        path = _export(args)
    except (ValueError, TypeError) as err:  # the settings asked for: BundleError is one
        raise CliError("export", err) from None
    bundle = read_bundle(path)
    print(f"{bundle.method} bundle written to {path}/")
    for key, value in bundle.estimator.items():
        print(f"  {key:<18} {value}")
    return 0


def cmd_replay(args) -> int:
    """Run a bundle over a ROS1/ROS2 bag's scans or images; CSV and plot of the commands."""
    from tqdm import tqdm

    from jaxheading.replay import ReplayError, replay
    from jaxheading.runtime.bundle import BundleError

    try:
        with tqdm(desc="replay", unit="msg", leave=False, disable=None) as bar:
            rows = replay(args.bag, args.bundle, args.out, scan_topic=args.scan_topic,
                          image_topic=args.image_topic, clockwise=args.clockwise,
                          progress=bar.update)
    except (ReplayError, BundleError) as err:  # messages that start with the file at fault
        raise CliError(None, err, DATA) from None
    rates = [r["yaw_rate"] for r in rows]
    valid = sum(r["valid"] for r in rows)
    print(f"{len(rows)} messages on {rows[0]['topic']}, {valid} valid; yaw rate "
          f"{min(rates):+.3f} .. {max(rates):+.3f} rad/s; wrote {args.out}/yaw_rates.csv "
          f"and yaw_rates.png")
    return 0


def add_parsers(sub) -> None:
    export = sub.add_parser("export", help="write a runtime bundle (settings + CNN weights)")
    export.add_argument("--method", choices=schema.method_names(),
                        help="required unless --bundle gives it")
    export.add_argument("--out", metavar="DIR", required=True, type=output_dir,
                        help="the bundle directory")
    source = export.add_mutually_exclusive_group()
    source.add_argument("--weights", metavar="W.npz", help="CNN weights (weights_dict keys)")
    source.add_argument("--bundle", metavar="B", help="start from this bundle's settings "
                        "and weights")
    export.add_argument("--set", action="append", metavar="KEY=VALUE",
                        help="any setting, VALUE as JSON (e.g. --set patch=9)")
    add_setting_flags(export)
    export.set_defaults(func=cmd_export)

    rep = sub.add_parser("replay", help="run a bundle over a ROS1/ROS2 bag; CSV and plot")
    rep.add_argument("bag", metavar="BAG", help="a ROS1 .bag file or a ROS2 bag directory")
    rep.add_argument("--bundle", metavar="B", required=True)
    rep.add_argument("--scan-topic", default="/scan", help="LaserScan topic (lidar bundles)")
    rep.add_argument("--image-topic", default="/camera/image_raw",
                     help="Image or CompressedImage topic (camera bundles)")
    rep.add_argument("--clockwise", action="store_true",
                     help="the scans' angles are clockwise (some RPLidar drivers)")
    rep.add_argument("--out", metavar="DIR", required=True, type=output_dir)
    rep.set_defaults(func=cmd_replay)
