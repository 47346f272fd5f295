"""`jaxheading paper`: the paper's field trials (section 4) re-run in the simulator.

Each method flies its trial's site (`schema.PAPER.trials`: a, b and d in mjolkudd, c in
mine790, and c once more in mjolkudd for the width comparison) with the paper's settings:
the 20 Hz camera, beta 1.25 (a) and 2.5 (b, c) from the schema, the lidar's median filter,
method b as published (`--contour-mode paper`) and the CNN of `--weights`. Writes

    OUT/yaw_rates.png      Figs 8, 10, 12, 13: the command against time, one panel each
    OUT/fig07_depth.png    Fig. 7: frames with the far-cluster centroid and the depth map
    OUT/fig09_contour.png  Fig. 9: frames with the darkest contour and its centre
    OUT/fig11_cnn.png      Fig. 11: the CNN's sx (blue) beside the centroid method's (red)
    OUT/paper.json         every figure's numbers, the statistics and the statements
    OUT/report.md          the statements table, the CNN against the paper's, the settings

and prints the statements table. The default is CPU-sized (the sim's default camera, one
drone, mine790's first 100 s); `--full` flies the paper's 640x480 camera, 8 drones and the
whole tunnels.
"""

from __future__ import annotations

import json
import time
from concurrent.futures import ThreadPoolExecutor, as_completed
from pathlib import Path

from jaxheading.app.common import (
    DATA,
    USAGE,
    CliError,
    add_weights,
    count,
    duration,
    frame_size,
    report_dir,
    seed,
)
from jaxheading.output import drop_stale, write_atomic
from jaxheading.runtime import jsonio, schema
from jaxheading.runtime.schema import PAPER

FULL_DRONES = 8
TRAIN_HINT = ("train one with `jaxheading train-cnn --out reports/cnn` (CPU-sized, ~11 min on "
              "2 free cores) and pass `--weights reports/cnn/bundle`")


class _Usage(ValueError):
    """A bad argument: exit code 2."""


def _methods(text) -> list[str]:
    """--methods: names or the paper's letters, comma separated, in the paper's order."""
    if text is None:
        return [t.method for t in PAPER.trials]
    by_letter = {t.letter: t.method for t in PAPER.trials}
    chosen = set()
    for word in (w.strip() for w in text.split(",")):
        name = by_letter.get(word, word)
        if name not in schema.METHODS:
            raise _Usage(f"unknown method {word!r} in --methods; expected some of "
                         f"{', '.join(by_letter.values())} (or {', '.join(by_letter)})")
        chosen.add(name)
    return [t.method for t in PAPER.trials if t.method in chosen]


def _plan(args):
    """(methods, cnn model or None, notes) from the arguments; _Usage or ValueError (data)."""
    methods = _methods(args.methods)
    notes = []
    if "cnn" in methods and not args.weights:
        if args.methods is not None:
            raise _Usage(f"method cnn needs --weights (a CNN bundle): {TRAIN_HINT}")
        methods.remove("cnn")
        notes.append(f"c) cnn skipped: no CNN bundle given; {TRAIN_HINT}")
    if args.weights and "cnn" not in methods:
        raise _Usage("--weights is the CNN's, and method cnn is not in --methods")
    model = None
    if "cnn" in methods:
        from jaxheading.cnn import load_model

        model = load_model(args.weights)  # ValueError naming the file: a data error
    return methods, model, notes


def _flights(methods):
    """(key, method, site) of every flight: the trials, and c also in mjolkudd."""
    out = [(t.method, t.method, t.site) for t in PAPER.trials if t.method in methods]
    if "cnn" in methods:
        out.insert([k for k, *_ in out].index("cnn") + 1, ("cnn@mjolkudd", "cnn", "mjolkudd"))
    return out


def _params(method, model, contour_mode):
    import dataclasses

    from jaxheading.params import default_params

    params = default_params(method)
    if method == "contour":
        params = dataclasses.replace(params, mode=contour_mode)
    if method == "cnn":
        params = dataclasses.replace(params, size=model.arch.size)
    return params


def _span(method) -> float:
    """The yaw-rate axis of the method's figure: its trial's (the lidar's), else the command
    limit 0.5 / beta (the centroid spans half the image either way)."""
    axis = PAPER.trial(method).axis
    return axis if axis is not None else 0.5 / schema.METHODS[method].setting("beta").default


def _fly(key, method, site, world, sizes, model, args):
    """One flight: its config, params, trace arrays, per-drone and mean statistics."""
    import jax
    import numpy as np

    from jaxheading.sim import paper_stats
    from jaxheading.sim.camera import CameraParams
    from jaxheading.sim.frames import tick_dt, trace_arrays, true_scans
    from jaxheading.sim.lidar import beam_angles
    from jaxheading.sim.metrics import aggregate
    from jaxheading.sim.rollout import FlightConfig, fly_chunked, tunnel_duration

    duration = args.duration or tunnel_duration(world)
    if not (args.duration or args.full):
        duration = min(duration, PAPER.figure_duration)
    config = FlightConfig(method=method, duration=float(duration), trace=True,
                          camera=CameraParams(width=sizes["camera"][0],
                                              height=sizes["camera"][1]),
                          cnn=model if method == "cnn" else None)
    params = _params(method, model, args.contour_mode)
    keys = jax.random.split(jax.random.key(args.seed), sizes["drones"])
    metrics, trace = fly_chunked(world, config, params, keys)
    tr = trace_arrays(trace)
    dt = tick_dt(world, config)
    meta = world.meta
    angles = np.asarray(beam_angles(config.lidar.n_beams))
    per_drone = []
    for i in range(sizes["drones"]):
        n = paper_stats.alive_ticks(tr["alive"][i])
        side = paper_stats.open_side(true_scans(world, config, tr, i, np.arange(n)), angles,
                                     config.lidar.range_max)
        per_drone.append(paper_stats.drone_stats(tr, i, dt, _span(method),
                                                 (meta.s, meta.half_width), side))
    return dict(key=key, method=method, site=site, world=world, config=config, params=params,
                trace=tr, dt=dt, duration=float(duration), metrics=aggregate(metrics),
                per_drone=per_drone, stats=paper_stats.mean_stats(per_drone))


def _rate_panels(flights):
    from jaxheading.sim import paper_stats

    out = []
    for f in flights:
        trial = PAPER.trial(f["method"])
        alive = [f["trace"]["yaw_rate"][i, :s["ticks"]] for i, s in enumerate(f["per_drone"])]
        context = f["site"] != trial.site
        title = (f"{trial.letter}) {f['method']} in {f['site']}" + (
            " (not in the paper: the width comparison)" if context
            else f", cf. Fig. {trial.rate_figure}"))
        out.append(dict(title=title, dt=f["dt"], rates=alive, axis=_span(f["method"]),
                        guides=(paper_stats.INNER_SPAN,) if f["method"] == "depth" else ()))
    return out


def _frame_figures(flights, out: Path, seed: int) -> dict:
    """Figs 7, 9, 11 from the trial flights; {figure name: (path, records)}."""
    from jaxheading.params import default_params
    from jaxheading.sim.frames import tunnel_name
    from jaxheading.sim.plots import save_paper_frames

    figures = {}
    for f in flights:
        trial = PAPER.trial(f["method"])
        if trial.frame_figure is None or f["key"] != f["method"]:
            continue
        compare = (default_params("depth"), "depth") if f["method"] == "cnn" else None
        marks = {"depth": "red: far-cluster centroid; right: the depth map",
                 "contour": "red: the darkest contour and its box centre",
                 "cnn": "blue: the CNN's sx; red: the centroid method (a), both at its height"}
        title = (f"cf. Fig. {trial.frame_figure}: {trial.letter}) {f['method']} in "
                 f"{tunnel_name(f['world'].spec)}, drone 0\n{marks[f['method']]}")
        name = f"fig{trial.frame_figure:02d}_{f['method']}"
        path, records = save_paper_frames(out / f"{name}.png", f["world"], f["config"],
                                          f["params"], f["trace"], title, seed=seed,
                                          n_frames=3 if f["method"] == "depth" else 4,
                                          compare=compare)
        figures[name] = (path, records)
    return figures


def _cnn_summary(weights, model) -> dict:
    """The CNN's figures beside the paper's (2.2.3): from the bundle's provenance or a
    train-cnn folder's settings.json and summary.json; None where not recorded."""
    settings, final = {}, {}
    path = Path(weights)
    try:
        if (path / "manifest.json").exists():
            from jaxheading.runtime.bundle import read_bundle

            provenance = read_bundle(path).provenance
            settings, final = provenance.get("settings", {}), provenance.get("metrics") or {}
        elif path.is_dir():
            if (path / "settings.json").exists():
                settings = jsonio.loads((path / "settings.json").read_text())
            if (path / "summary.json").exists():
                final = jsonio.loads((path / "summary.json").read_text()).get("final") or {}
    except (OSError, ValueError):
        pass
    data = settings.get("data") or {}
    images = settings.get("images")
    streamed = images == 0 and all(k in settings for k in ("epochs", "steps", "batch"))
    label = settings.get("label", "paper")  # runs before --label existed trained on (i)
    return dict(
        label=label,  # the training loss is a MAPE against (i) only for the paper's label
        mape_train=final.get("train_loss") if label == "paper" else None,
        mape_validation=final.get("val_mape"),
        mape_held_out=final.get("test_mape"),
        images=(settings["epochs"] * settings["steps"] * settings["batch"] if streamed
                else images), images_streamed=bool(streamed),
        epochs=settings.get("epochs"), steps=settings.get("steps"),
        render=[data["width"], data["height"]] if "width" in data else None,
        input=model.arch.size, label_size=data.get("label_size"),
        paper=dict(mape_train=PAPER.cnn_mape_train, mape_validation=PAPER.cnn_mape_validation,
                   images=PAPER.cnn_images, tunnel_length=PAPER.cnn_tunnel_length,
                   epochs=PAPER.cnn_epochs, steps=PAPER.cnn_steps,
                   render=[PAPER.image_width, PAPER.image_height],
                   input=schema.ARCH_DEFAULT["size"], label_size=PAPER.cnn_label_size))


def _cnn_rows(cnn) -> list[tuple[str, str, str]]:
    def show(value, spec="") -> str:
        if value is None:
            return "not recorded"
        if isinstance(value, list):
            return "x".join(str(v) for v in value)
        return format(value, spec)

    p = cnn["paper"]
    images = show(cnn["images"], ",") + (" (streamed)" if cnn["images_streamed"] else "")
    trained_on = {"paper": "label (i)", "truth": "the geometric truth (ii)",
                  "pursuit": "the pursuit target (iii)"}
    return [
        ("trained on", "label (i), method a's centroid",
         trained_on.get(cnn["label"], str(cnn["label"]))),
        ("MAPE, training (%)", show(p["mape_train"]),
         show(cnn["mape_train"], ".1f") if cnn["label"] == "paper" else "- (not label (i))"),
        ("MAPE, validation 30% (%)", show(p["mape_validation"]),
         show(cnn["mape_validation"], ".1f")),
        ("MAPE, held-out tunnels (%)", "-", show(cnn["mape_held_out"], ".1f")),
        ("images", f"{p['images']:,} ({p['tunnel_length']:g} m of tunnel)", images),
        ("epochs x steps", f"{p['epochs']} x {p['steps']}",
         f"{show(cnn['epochs'])} x {show(cnn['steps'])}"),
        ("camera frame (px)", show(p["render"]), show(cnn["render"])),
        ("network input (px)", f"{p['input']}x{p['input']} grey",
         f"{cnn['input']}x{cnn['input']} grey"),
        ("label frame (px)", f"{p['label_size']}x{p['label_size']}",
         show(cnn["label_size"]) + ("" if cnn["label_size"] is None
                                    else f"x{cnn['label_size']}")),
    ]


def _table_text(rows, width: int = 100) -> str:
    """The statements as blocks: the paper's words, then the measure, value and verdict."""
    import textwrap

    wrap = lambda text, indent: textwrap.fill(text, width, initial_indent=indent,
                                              subsequent_indent="    ")
    blocks = []
    for r in rows:
        trial = PAPER.trial(r["flight"])
        lines = [wrap(f"{r['id']}  {trial.letter}) {r['flight']} in {trial.site}, Fig. "
                      f"{r['figure']}: \"{r['paper']}\"", ""),
                 wrap(f"{r['measure']}: {r['measured']}", "    "),
                 wrap(f"-> {r['verdict'].upper()}" + (f" (criterion: {r['criterion']})"
                      if r["verdict"] != "not measured" else ""), "    ")]
        if r["verdict"] == "disagrees":
            lines.append(wrap(f"likely cause: {r['cause'] or 'not established'}", "    "))
        blocks.append("\n".join(lines))
    return "\n\n".join(blocks)


def _report_md(rows, cnn, notes, setup, flights) -> str:
    out = ["# The paper's field trials, re-run in the simulator", "",
           "Written by `jaxheading paper`. " + setup, ""]
    out += [f"- {n}" for n in notes] + ([""] if notes else [])
    out += ["## Statements", "",
            "| id | fig. | the paper says | measure | measured | criterion | verdict |",
            "| --- | --- | --- | --- | --- | --- | --- |"]
    cell = lambda text: str(text).replace("|", "\\|")  # a bar would end the cell
    for r in rows:
        out.append(f"| {r['id']} | {r['figure']} | \"{cell(r['paper'])}\" | "
                   f"{cell(r['measure'])} | {cell(r['measured'])} | {cell(r['criterion'])} | "
                   f"**{r['verdict']}** |")
    disagree = [r for r in rows if r["verdict"] == "disagrees"]
    if disagree:
        out += ["", "## Where the simulator disagrees with the paper", ""]
        out += [f"- **{r['id']}** (\"{r['paper']}\"): measured {r['measured']}. "
                f"Likely cause: {r['cause'] or 'not established.'}" for r in disagree]
    if cnn is not None:
        out += ["", "## The CNN against the paper's (section 2.2.3)", "",
                "| | paper | this CNN |", "| --- | --- | --- |"]
        out += [f"| {a} | {b} | {c} |" for a, b, c in _cnn_rows(cnn)]
    out += ["", "## Flights", "",
            "Every statistic for every flight (drone means; `paper.json` has them per drone). "
            "`toward open` is d1's measure, also for the camera methods.", "",
            "| flight | site | s | drones | crashed | progress m | within +-0.2 | "
            "median abs rate | flips/s | flips/s beyond +-0.01 | wall Spearman | toward open |",
            "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for f in flights:
        m, st = f["metrics"], f["stats"]
        out.append(f"| {f['key']} | {f['site']} | {f['duration']:g} | {len(f['per_drone'])} | "
                   f"{m['crash_rate']:.0%} | {m['mean_progress']:.1f} | "
                   f"{st['share_within_inner']:.3f} | "
                   f"{st['median_abs']:.4f} | {st['sign_flips_per_s']:.2f} | "
                   f"{st['sign_flips_deadband_per_s']:.2f} | {st['wall_spearman']:+.2f} | "
                   f"{st['toward_open']:.3f} |")
    return "\n".join(out) + "\n"


def _rounded(value):
    """Strict JSON data (`jsonio.plain`'s) with its floats rounded to 6 digits."""
    if isinstance(value, dict):
        return {k: _rounded(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_rounded(v) for v in value]
    return round(value, 6) if isinstance(value, float) else value


def cmd_paper(args) -> int:
    """Re-run the paper's field trials; figures, paper.json, report.md and the table."""
    try:
        methods, model, notes = _plan(args)
    except _Usage as err:
        raise CliError("paper", err, USAGE) from None
    except ValueError as err:
        raise CliError("paper", err, DATA) from None
    from tqdm import tqdm

    from jaxheading.sim import paper_stats
    from jaxheading.sim.camera import CameraParams
    from jaxheading.sim.plots import save_rate_panels
    from jaxheading.sim.tunnel import PRESETS
    from jaxheading.sim.world import make_world

    camera = CameraParams()
    default_camera = ((PAPER.image_width, PAPER.image_height) if args.full
                      else (camera.width, camera.height))
    sizes = dict(camera=args.camera or default_camera,
                 drones=args.drones or (FULL_DRONES if args.full else 1))
    w, h = sizes["camera"]
    setup = (f"Camera {w}x{h} at {PAPER.camera_hz:g} Hz"
             + ("" if (w, h) == (PAPER.image_width, PAPER.image_height) else
                f" (the paper's is {PAPER.image_width}x{PAPER.image_height}: this run is "
                "smaller; `--full` flies the paper's size)")
             + f", {sizes['drones']} drone(s) per flight, seed {args.seed}, method b in "
             f"mode `{args.contour_mode}`; "
             + (f"every flight {args.duration:g} s." if args.duration else
                "the whole tunnels." if args.full else
                "mjolkudd whole, mine790 its first "
                f"{PAPER.figure_duration:g} s (the figures' axis; `--full` flies it all)."))
    print(f"jaxheading paper: {setup}")
    for note in notes:
        print(f"jaxheading paper: {note}")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    plan = _flights(methods)
    started = time.perf_counter()
    worlds = {site: make_world(PRESETS[site]) for site in dict.fromkeys(s for *_, s in plan)}
    with tqdm(total=len(plan) + 1, desc="paper", unit="flight") as bar:
        # Two flights at a time: one compiles while the other flies (XLA compiles on one
        # core), which on a 2-core CPU nearly halves the wall time.
        with ThreadPoolExecutor(max_workers=2) as pool:
            running = [pool.submit(_fly, key, method, site, worlds[site], sizes, model, args)
                       for key, method, site in plan]
            for done in as_completed(running):
                bar.set_postfix_str(f"{done.result()['key']} flown")
                bar.update(1)
        flights = [f.result() for f in running]
        bar.set_postfix_str("figures")
        rate_png = save_rate_panels(out / "yaw_rates.png", _rate_panels(flights),
                                    PAPER.figure_duration)
        frame_figs = _frame_figures(flights, out, args.seed)
        bar.update(1)
    stats = {f["key"]: f["stats"] for f in flights}
    spans = {m: _span(m) for m in schema.METHODS}
    rows = paper_stats.statements(stats, spans)
    cnn = _cnn_summary(args.weights, model) if model is not None else None
    figures = {}
    for f in flights:
        trial = PAPER.trial(f["method"])
        name = (f"fig{trial.rate_figure:02d}" if f["key"] == f["method"]
                else f"{f['key'].replace('@', '_')}_rates")
        figures[name] = dict(flight=f["key"], file=rate_png.name, dt=f["dt"],
                             axis=_span(f["method"]),
                             yaw_rate=[f["trace"]["yaw_rate"][i, :s["ticks"]].round(5)
                                       for i, s in enumerate(f["per_drone"])])
    for name, (path, records) in frame_figs.items():
        figures[name.split("_")[0]] = dict(file=path.name, frames=records)
    drop_stale(out, "fig*.png", [path.name for path, _ in frame_figs.values()])
    record = dict(
        settings=dict(camera=[w, h], camera_hz=PAPER.camera_hz, drones=sizes["drones"],
                      seed=args.seed, full=bool(args.full), contour_mode=args.contour_mode,
                      weights=args.weights, methods=methods),
        notes=notes, statements=rows, cnn=cnn, figures=figures,
        flights={f["key"]: dict(method=f["method"], site=f["site"], duration=f["duration"],
                                dt=f["dt"], metrics=f["metrics"], stats=f["stats"],
                                per_drone=f["per_drone"]) for f in flights},
        seconds=round(time.perf_counter() - started, 1))
    write_atomic(out / "paper.json", json.dumps(_rounded(jsonio.plain(record)), indent=1))
    write_atomic(out / "report.md", _report_md(rows, cnn, notes, setup, flights))
    print("\nThe paper's statements against the simulator (criteria fixed beforehand):\n")
    print(_table_text(rows))
    if cnn is not None:
        print("\nThe CNN against the paper's:")
        for a, b, c in _cnn_rows(cnn):
            print(f"  {a:<28} paper {b:<28} here {c}")
    print(f"\nfigures, paper.json and report.md in {out}/ ({record['seconds']:.0f} s)")
    return 0


def add_parsers(sub) -> None:
    paper = sub.add_parser("paper", help="re-run the paper's field trials in the simulator: "
                           "its figures and statements against the measured numbers")
    paper.add_argument("--out", type=report_dir("paper"), default="reports/paper", metavar="DIR")
    paper.add_argument("--full", action="store_true",
                       help=f"GPU sizes: the paper's {PAPER.image_width}x{PAPER.image_height} "
                            f"camera, {FULL_DRONES} drones, whole tunnels (default: "
                            "CPU-sized, the sim's default camera, 1 drone, flights of at most "
                            f"{PAPER.figure_duration:g} s)")
    paper.add_argument("--methods", metavar="M,M",
                       help=f"some of {', '.join(t.method for t in PAPER.trials)} or their "
                            "letters a-d (default: all; cnn needs --weights)")
    add_weights(paper)
    paper.add_argument("--drones", type=count, help="drones per flight")
    paper.add_argument("--duration", type=duration, help="s per flight (default: the tunnel "
                       "at 0.5 m/s plus 30%%)")
    paper.add_argument("--camera", type=frame_size, metavar="WxH", help="camera frame size")
    paper.add_argument("--contour-mode", dest="contour_mode",
                       choices=schema.CONTOUR_MODES, default="paper",
                       help="method b's variant (default paper: the method as published)")
    paper.add_argument("--seed", type=seed, default=0)
    paper.set_defaults(func=cmd_paper)
