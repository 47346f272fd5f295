"""`jaxheading sweep`, `tune` and `train-cnn`: tuning the gains and training the CNN."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from jaxheading.app.common import (
    DATA,
    CliError,
    add_weights,
    at_most,
    check_report_out,
    count,
    frame_size,
    positive,
    report_dir,
    seed,
)
from jaxheading.app.flags import add_setting_flags, settings_from_flags
from jaxheading.runtime import jsonio, schema
from jaxheading.train.limits import NUMBERS


def _experiment_settings(args, defaults: dict) -> dict:
    """--config FILE, then the flags given on the command line, over the defaults."""
    settings = {}
    if args.config:
        where = f"--config {args.config}"
        try:
            settings = jsonio.loads(Path(args.config).read_text())
        except (OSError, UnicodeDecodeError, ValueError) as err:
            raise CliError(where, f"cannot read it as JSON ({err})") from None
        if not isinstance(settings, dict):
            raise CliError(where, f"expected a JSON object of settings (a report's "
                           f"config.json), got a {type(settings).__name__}")
        settings.pop("command", None)
        nulls = sorted(k for k, v in settings.items()
                       if v is None and k in defaults and defaults[k] is not None)
        if nulls:  # else dropped, and the default flown without a word
            raise CliError(where, f"{nulls[0]} is null; give a value, or leave the key out "
                           f"for the default {defaults[nulls[0]]!r}")
    for key in defaults:
        value = getattr(args, key, None)
        if value is not None:
            settings[key] = value
    method = settings.get("method", defaults["method"])
    flags = settings_from_flags(args, method) if method in schema.method_names() else {}
    if flags and isinstance(settings.get("estimator", {}), dict):  # else check_settings says
        settings["estimator"] = {**settings.get("estimator", {}), **flags}
    from jaxheading.train.tune import check_settings

    return check_settings(settings, defaults)


def _run_experiment(args, name: str) -> int:
    """Settings from --config and the flags, checked before anything compiles, then run."""
    from jaxheading.train import tune

    defaults = tune.TUNE_DEFAULTS if name == "tune" else tune.SWEEP_DEFAULTS
    try:
        settings = _experiment_settings(args, defaults)
        cluster = _distributed_spec(args)
    except ValueError as err:
        raise CliError(name, err) from None
    problem = check_report_out(settings["out"], name)
    if problem:
        raise CliError("--out", problem)
    if settings.get("weights"):  # read once now: a bad file is a data error, before compiling
        from jaxheading.cnn import load_model

        try:
            load_model(settings["weights"])
        except ValueError as err:
            raise CliError(None, err, DATA) from None  # names the file
    if name == "tune":
        try:
            tune.run_tune(settings)
        except ValueError as err:  # what the checks above could not see: one line
            raise CliError("tune", err, DATA) from None
        return 0
    share = {}
    if cluster is not None:
        import jax

        jax.distributed.initialize(**cluster)  # before any other JAX use: it sets the devices
        share = dict(process_index=jax.process_index(), process_count=jax.process_count())
        # under Slurm or Open MPI, JAX gives a process one GPU unless JAX_LOCAL_DEVICE_IDS
        # says otherwise: show what each process got
        local = jax.local_devices()
        print(f"jaxheading sweep: process {share['process_index']} of {share['process_count']}"
              f", {len(local)} local devices ({local[0].device_kind})", file=sys.stderr)
    try:
        tune.run_sweep_report(settings, **share)
    except ValueError as err:  # OUT holds another sweep: refused before anything is written
        raise CliError("sweep", err, DATA) from None
    return 0


def _distributed_spec(args) -> dict | None:
    """`jax.distributed.initialize` arguments from the sweep's flags; None for one process.

    The three flags go together; `--distributed` alone is {} (JAX reads Slurm, Open MPI or
    JAX_COORDINATOR_ADDRESS from the environment itself). ValueError names a bad flag.
    """
    flags = {"--coordinator": getattr(args, "coordinator", None),
             "--num-processes": getattr(args, "num_processes", None),
             "--process-id": getattr(args, "process_id", None)}
    given = [flag for flag, value in flags.items() if value is not None]
    if not given:
        return {} if getattr(args, "distributed", False) else None
    if len(given) < len(flags):
        raise ValueError(f"{', '.join(flags)} go together; got only {', '.join(given)}")
    address, count, index = flags.values()
    host, _, port = address.rpartition(":")
    if not host or not (port.isascii() and port.isdigit()) or not 0 < int(port) < 65536:
        raise ValueError(f"--coordinator must look like HOST:PORT, got {address!r}")
    if count < 1:
        raise ValueError(f"--num-processes must be >= 1, got {count}")
    if not 0 <= index < count:
        raise ValueError(f"--process-id must be in 0..{count - 1}, got {index}")
    return {"coordinator_address": address, "num_processes": count, "process_id": index}


def _add_distributed_args(parser):
    """One sweep over several processes (one per node): see README, "Scaling out"."""
    group = parser.add_argument_group("several processes (jax.distributed)")
    group.add_argument("--coordinator", metavar="HOST:PORT",
                       help="process 0's address, the same for every process")
    group.add_argument("--num-processes", type=int, metavar="P", help="processes in all")
    group.add_argument("--process-id", type=int, metavar="I", help="this process, 0..P-1")
    group.add_argument("--distributed", action="store_true",
                       help="jax.distributed.initialize() from the environment (Slurm, "
                            "Open MPI, JAX_COORDINATOR_ADDRESS)")


def _chunk(text: str):
    """`--chunk`: auto, or an integer (its range is checked with the other settings)."""
    if text == "auto":
        return text
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected auto or an integer, got {text!r}") from None


def _widths(text: str) -> tuple[int, ...]:
    try:
        return tuple(int(w) for w in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected filters per block such as 32,64, got "
                                         f"{text!r}") from None


def _train_cnn_settings(args):
    """TrainSettings: CPU-sized defaults (or --paper's recipe), then the flags."""
    import dataclasses

    from jaxheading.cnn import Architecture
    from jaxheading.train.cnn_data import DataSettings
    from jaxheading.train.cnn_train import CPU_DEFAULTS, GPU_DEFAULTS, TrainSettings

    base = {} if args.paper else dict(GPU_DEFAULTS if args.gpu else CPU_DEFAULTS)
    flags = {k: getattr(args, k) for k in ("epochs", "steps", "batch", "images", "seed", "lr",
                                           "decay", "eval_images", "label", "family",
                                           "precision", "mirror")}
    base.update({k: v for k, v in flags.items() if v is not None})
    n_train = args.tunnels or len(base.get("train_seeds", TrainSettings.train_seeds))
    n_test = args.test_tunnels or len(base.get("test_seeds", TrainSettings.test_seeds))
    if base.get("family", ""):  # seeds from the family's own train and held-out ranges
        from jaxheading.sim.families import load_family, seeds

        fam = load_family(base["family"])
        base["train_seeds"] = tuple(seeds(fam, "train", n_train))
        base["test_seeds"] = tuple(seeds(fam, "heldout", n_test))
    else:  # the random tunnels random:100 on, random:900 on held out
        base["train_seeds"] = tuple(range(100, 100 + n_train))
        base["test_seeds"] = tuple(range(900, 900 + n_test))
    data = base.get("data", DataSettings())
    if args.render:
        data = dataclasses.replace(data, width=args.render[0], height=args.render[1])
    if args.randomise is not None:
        data = dataclasses.replace(data, randomise=args.randomise)
    base["data"] = data
    arch = Architecture()
    if args.widths:
        arch = dataclasses.replace(arch, widths=args.widths)
    if args.dense:
        arch = dataclasses.replace(arch, dense=args.dense)
    base["arch"] = arch
    return TrainSettings(**base)


def cmd_train_cnn(args) -> int:
    """Train the heading CNN on sim frames; write weights, curves and a runtime bundle."""
    import datetime

    from tqdm import tqdm

    try:
        settings = _train_cnn_settings(args)
    except ValueError as err:
        raise CliError("train-cnn", err) from None
    from jaxheading import __version__
    from jaxheading.cnn import CnnParams
    from jaxheading.export import export_bundle
    from jaxheading.io import InputError
    from jaxheading.runtime.bundle import BundleError
    from jaxheading.train import cnn_train

    out = Path(args.out)
    n_eval = settings.eval_images * (1 if settings.images else 2)
    bars = {"data": tqdm(total=settings.images + n_eval, desc="render frames", unit="frame",
                         disable=None),  # None: no bars off a terminal
            "step": tqdm(total=settings.epochs * settings.steps, desc="train", unit="step",
                         disable=None)}
    failure = None
    try:
        budget = None if args.minutes is None else 60.0 * args.minutes
        result = cnn_train.train(settings, out, lambda kind, n: bars[kind].update(n),
                                 log=tqdm.write, data_dir=args.data, real_dir=args.real,
                                 max_seconds=budget)
    except InputError as err:  # a file the run reads (a --real image): a data error
        failure = CliError(None, err, code=DATA)
    except ValueError as err:
        failure = CliError("train-cnn", err)
    except cnn_train.TrainingDiverged as err:
        failure = CliError(f"train-cnn: {out}", err, code=DATA)
    except cnn_train.CheckpointUnreadable as err:  # names the checkpoint
        failure = CliError(None, err, code=DATA)
    finally:
        for bar in bars.values():
            bar.close()
    if failure:  # after the bars are closed, so the message stands on a line of its own
        raise failure
    summary = result["summary"]
    provenance = {"command": "train-cnn", "settings": settings.to_dict(),
                  "created": datetime.datetime.now(datetime.timezone.utc).isoformat(
                      timespec="seconds"),
                  "jaxheading_version": __version__, "metrics": summary["final"]}
    try:
        export_bundle(out / "bundle", CnnParams(size=result["model"].arch.size),
                      model=result["model"], provenance=provenance)
    except BundleError as err:  # names the bundle and the weight at fault
        raise CliError(None, err, DATA) from None
    final = summary["final"] or {}
    nan = float("nan")
    pursuit = (f", vs the pursuit target MAE {final.get('test_pursuit_mae', nan):.4f}"
               if settings.label == "pursuit" else "")
    print(f"held-out tunnels: vs label (i) MAPE {final.get('test_mape', nan):.2f}% "
          f"(paper validation 12.9%) and MAE {final.get('test_mae', nan):.4f}, "
          f"vs truth (ii) MAE {final.get('test_truth_mae', nan):.4f}{pursuit}")
    print(f"{summary['images_per_second']} images/s; weights, curves and bundle in {out}/")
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
    parser.add_argument("--tunnels", "--tunnel", metavar="T", dest="tunnels",
                        help="a tunnel family (mixed, mjolkudd-like, mine790-like, "
                             "random:A-B, or a .json of ranges): "
                             "tuned on its train seeds, judged on held-out ones; or one tunnel "
                             "(a preset, random:SEED or a .json of TunnelSpec fields). Default: "
                             "tune mixed, sweep mjolkudd")
    parser.add_argument("--objective", choices=("mean", "cvar10"),
                        help="mean episode cost (default), or cvar10: the mean of the worst "
                             "10%% of episodes (robust)")
    parser.add_argument("--method", help=f"{', '.join(schema.method_names())} "
                        f"(default lidar)")
    add_weights(parser)
    parser.add_argument("--seed", type=seed)
    parser.add_argument("--out", metavar="DIR", help="report folder")
    parser.add_argument("--episodes", type=int, help="episodes per candidate")
    parser.add_argument("--eval-episodes", type=int, dest="eval_episodes",
                        help="episodes for the before/after evaluation")
    parser.add_argument("--duration", type=float, help="s per episode (0: fly the tunnel)")


def _limited(key: str):
    """An argparse type: an integer within train.limits.NUMBERS[key], as TrainSettings
    checks it (README, "Failure behaviour")."""
    _, least, most, _ = NUMBERS[key]
    return at_most(most, least)


def add_parsers(sub) -> None:
    tc = sub.add_parser("train-cnn", help="train the heading CNN on rendered tunnel frames")
    recipe = tc.add_mutually_exclusive_group()
    recipe.add_argument("--paper", action="store_true",
                        help="the paper's recipe (label (i), 200 epochs x 150 steps, streamed "
                             "640x480 frames, 16 tunnels): GPU-sized; the default is CPU-sized "
                             "(~10 min)")
    recipe.add_argument("--gpu", action="store_true",
                        help="the transfer recipe for a GPU: the truth label, streamed "
                             "domain-randomised frames of the mixed family, 64 tunnels")
    tc.add_argument("--minutes", type=positive,
                    help="stop after the epoch that passes this much training time; "
                         "the checkpoint lets a later run go on")
    tc.add_argument("--epochs", type=count)
    tc.add_argument("--steps", type=count, help="steps per epoch")
    tc.add_argument("--batch", type=_limited("batch"),
                    help=f"at most {NUMBERS['batch'][2]}")
    tc.add_argument("--images", type=_limited("images"),
                    help="pool of N rendered frames; 0 streams fresh frames every step")
    tc.add_argument("--label", choices=schema.CNN_LABELS,
                    help="truth: the geometric target, where the tunnel goes (the default); "
                         "paper: label (i), method a's centroid, with the paper's MAPE loss; "
                         "pursuit: the centreline point 2 m ahead, a steering target")
    tc.add_argument("--precision", choices=schema.CNN_PRECISIONS,
                    help="the training step's compute dtype: float32 (the default) or "
                         "bfloat16, mixed precision for GPUs (convs and matmuls in bf16; "
                         "weights, optimizer, loss and the exported bundle stay float32; "
                         "slow on CPUs, which emulate bf16)")
    tc.add_argument("--family", metavar="F",
                    help="tunnel family of the frames (mixed, mjolkudd-like, ..., or a .json); "
                         "'' for the random tunnels random:SEED")
    tc.add_argument("--tunnels", type=_limited("cnn_tunnels"),
                    help="training tunnels (the family's train seeds, or random:100 on)")
    tc.add_argument("--test-tunnels", type=_limited("cnn_tunnels"), dest="test_tunnels",
                    help="held-out tunnels (the family's held-out seeds, or random:900 on)")
    tc.add_argument("--eval-images", type=_limited("eval_images"),
                    dest="eval_images")
    tc.add_argument("--render", type=frame_size, metavar="WxH", help="frame size before resizing")
    tc.add_argument("--randomise", action=argparse.BooleanOptionalAction,
                    help="domain randomisation of every frame (sim.randomise's ranges: lights, "
                         "walls, dust, sensor, blur, FoV, pitch and roll)")
    tc.add_argument("--mirror", action=argparse.BooleanOptionalAction,
                    help="flip half the training frames left-right, and their targets "
                         "(on in the CPU and --gpu recipes, off in --paper's)")
    tc.add_argument("--widths", type=_widths,
                    help="conv filters per block, e.g. 32,64 (the default)")
    tc.add_argument("--dense", type=count, help="dense units (default 128)")
    tc.add_argument("--lr", type=positive)
    tc.add_argument("--decay", type=float)
    tc.add_argument("--seed", type=seed)
    tc.add_argument("--data", metavar="DIR", help="train on .npz shards from this folder")
    tc.add_argument("--real", metavar="DIR", help="add real images, labelled by method a")
    tc.add_argument("--out", default="reports/cnn", metavar="DIR", type=report_dir("train-cnn"))
    tc.set_defaults(func=cmd_train_cnn)

    sweep = sub.add_parser("sweep", help="grid sweep over a method's gains (resumable)")
    _add_experiment_args(sweep)
    sweep.add_argument("--cells", help="grid size, e.g. 8x8 (default)")
    sweep.add_argument("--chunk", type=_chunk,
                       help="episodes per batch, or auto (the default): what fits in 60%% of "
                            "the free memory, leaving at least 8 chunks; printed")
    _add_distributed_args(sweep)
    add_setting_flags(sweep, gains=False, title="estimator settings held fixed")
    sweep.set_defaults(func=cmd_sweep)

    tune = sub.add_parser("tune", help="tune a method's gains (the main job)")
    _add_experiment_args(tune)
    tune.add_argument("--search", choices=("cmaes", "grad"), help="default cmaes")
    tune.add_argument("--budget", type=int, help="search rollouts (default 192)")
    tune.add_argument("--population", type=int, help="CMA-ES population (default 8)")
    tune.add_argument("--horizon", type=float, help="gradient horizon, s (default 12)")
    tune.add_argument("--learning-rate", type=float, dest="learning_rate")
    tune.add_argument("--train-tunnels", type=int, dest="train_tunnels",
                      help="family tunnels searched on (default 32)")
    tune.add_argument("--eval-tunnels", type=int, dest="eval_tunnels",
                      help="held-out family tunnels judged on (default 16)")
    add_setting_flags(tune, gains=False, title="estimator settings held fixed")
    tune.set_defaults(func=cmd_tune)
