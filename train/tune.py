"""The `sweep` and `tune` experiments end to end: settings in, report folder out.

Settings are plain dicts (saved as the report's `config.json`; `--config` loads one back),
so an experiment is re-run to the same numbers from its own report.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from jaxheading import methods
from jaxheading.io import overwritten_input
from jaxheading.output import drop_stale
from jaxheading.params import params_from_settings, settings_of
from jaxheading.sim import bank as _bank
from jaxheading.sim import families
from jaxheading.sim.rollout import FlightConfig
from jaxheading.sim.tunnel import parse_tunnel
from jaxheading.train import report, space
from jaxheading.train.cost import OBJECTIVES
from jaxheading.train.files import REPORTS
from jaxheading.train.limits import CELLS_MAX, NUMBERS, check_cells, check_generation, check_number

__all__ = ["TUNE_DEFAULTS", "SWEEP_DEFAULTS", "NUMBERS", "CELLS_MAX", "TUNE_SEED_MAX",
           "check_settings", "run_tune", "run_sweep_report"]

# `tunnels`: a family (sim.families: a preset or a .json of ranges), tuned on its train
# seeds and judged on its held-out ones, or one tunnel (sim.tunnel.parse_tunnel), judged on
# new episodes in it. `tunnel` is accepted for it (older reports' config.json).
TUNE_DEFAULTS = {
    "tunnels": "mixed", "method": "lidar", "search": "cmaes", "budget": 192, "seed": 0,
    "out": "reports/tune", "population": 8, "episodes": 4, "eval_episodes": 32,
    "train_tunnels": 32, "eval_tunnels": 16, "objective": "mean",
    "duration": 0.0, "horizon": 12.0, "learning_rate": 0.08, "weights": None, "estimator": {},
}
SWEEP_DEFAULTS = {
    "tunnels": "mjolkudd", "method": "lidar", "cells": "8x8", "episodes": 8, "seed": 0,
    "out": "reports/sweep", "chunk": "auto", "duration": 0.0, "eval_episodes": 32,
    "objective": "mean", "weights": None, "estimator": {},
}

# A tune judges on seed + 1, and `evaluate` flies its bundle on that seed (its --seed):
# NUMBERS' seed range, less one.
TUNE_SEED_MAX = NUMBERS["seed"][2] - 1

# Every number of a sweep or tune: train.limits.NUMBERS (README, "Failure behaviour").
_TEXTS = ("tunnels", "method", "search", "out", "cells", "objective")


def check_settings(settings: dict, defaults: dict) -> dict:
    """Defaults filled in, types and ranges checked: one ValueError naming the problem."""
    if not isinstance(settings, dict):
        raise ValueError(f"settings must be an object, got {type(settings).__name__}")
    if "tunnel" in settings:  # the older name
        settings = dict(settings)
        if settings.get("tunnels") is not None:
            raise ValueError("give tunnels or tunnel, not both")
        settings["tunnels"] = settings.pop("tunnel")
    unknown = sorted(set(settings) - set(defaults))
    if unknown:
        raise ValueError(f"unknown settings {unknown}; known: {sorted(defaults)}")
    s = {**defaults, **{k: v for k, v in settings.items() if v is not None}}
    for key in _TEXTS:
        if key in s and not isinstance(s[key], str):
            raise ValueError(f"{key} must be a string, got {s[key]!r}")
    if not isinstance(s.get("weights") or "", str):
        raise ValueError(f"weights must be a path, got {s['weights']!r}")
    for key in [k for k in NUMBERS if k in s]:
        if not (key == "chunk" and s[key] == "auto"):
            check_number(key, s[key])
    tune = "search" in defaults
    if tune and s["seed"] > TUNE_SEED_MAX:
        raise ValueError(f"seed must be an integer in [0, {TUNE_SEED_MAX}] for a tune: it "
                         f"judges on seed + 1, the seed evaluate flies its bundle on; got "
                         f"{s['seed']!r}")
    if "population" in s:
        check_generation(s["population"], s["episodes"])
    spec = methods.get(s["method"]).spec  # ValueError naming the methods
    if families.is_family(s["tunnels"]):
        family = families.load_family(s["tunnels"])  # raises with its own message
        # a sweep flies one train tunnel per episode; tune its train and held-out tunnels
        wanted = {"train": ("train_tunnels" if "train_tunnels" in s else "episodes"),
                  "heldout": "eval_tunnels"}
        for split, key in wanted.items():
            try:
                families.seeds(family, split, s.get(key, 1))
            except ValueError as err:
                raise ValueError(f"{key} {s[key]}: {err}") from None
    else:
        parse_tunnel(s["tunnels"])
    if s["objective"] not in OBJECTIVES:
        raise ValueError(f"unknown objective {s['objective']!r}; choose one of "
                         f"{list(OBJECTIVES)}")
    s["estimator"] = _fixed_settings(spec, s["estimator"])
    if bool(spec.weights) != bool(s.get("weights")):
        raise ValueError("method cnn needs --weights (a bundle, a train-cnn folder or a .npz)"
                         if s["method"] == "cnn" else "--weights applies to method cnn only")
    if "search" in s and s["search"] not in ("cmaes", "grad"):
        raise ValueError(f"unknown search {s['search']!r}; choose cmaes or grad")
    if "cells" in s:
        s["cells_shape"] = _cells(s["cells"])
    out = Path(s["out"])  # no report file may replace a file the run reads
    problem = overwritten_input([out / name for name in REPORTS["tune" if tune else "sweep"]
                                 if "*" not in name],
                                {"--tunnels": s["tunnels"], "--weights": s.get("weights")})
    if problem:
        raise ValueError(f"{problem}; give another --out")
    return s


def _fixed_settings(spec, estimator) -> dict:
    """The estimator settings a tuning run holds fixed (its gains are searched), checked."""
    if not isinstance(estimator, dict):
        raise ValueError(f"estimator must be an object of settings, got {estimator!r}")
    gains = {g.name for g in spec.gains}
    searched = sorted(gains & set(estimator))
    if searched:
        raise ValueError(f"{searched[0]} is searched by the tuner; it cannot be fixed")
    params_from_settings(spec.name, estimator, strict=True)  # names a bad key or value
    return dict(estimator)


def _cells(text) -> tuple[int, int]:
    try:
        a, b = (int(v) for v in str(text).lower().split("x"))
    except ValueError:
        raise ValueError(f"cells must look like 8x8, got {text!r}") from None
    return check_cells((a, b))


def _banks(s: dict, train_tunnels: int):
    """(train bank, held-out bank, family) of `s["tunnels"]`: for one tunnel, the same bank
    of that tunnel twice and no family (held out means new episodes in it)."""
    text = s["tunnels"]
    if not families.is_family(text):
        bank = _bank.single_bank(parse_tunnel(text))
        return bank, bank, None
    family = families.load_family(text)
    # through the module, not names bound at import: a test that swaps `make_bank` for a
    # while must not leave its stand-in here for the rest of the process
    train = _bank.make_bank(family, families.seeds(family, "train", train_tunnels))
    held = _bank.make_bank(family, families.seeds(family, "heldout", s.get("eval_tunnels", 1)))
    return train, held, family


def _config(s: dict, duration: float):
    cnn = None
    if s["method"] == "cnn":
        from jaxheading.cnn import load_model

        cnn = load_model(s["weights"])
    return FlightConfig(method=s["method"], duration=float(s["duration"]) or duration, cnn=cnn)


def _auto_chunk(s: dict, out: Path, world, config, bank, say, process_index: int,
                process_count: int) -> int:
    """`--chunk auto`: a resumed sweep keeps its chunk; a new one takes what fits in memory
    (`train.sweep.auto_chunk`), the smallest over the processes, and says so."""
    from jaxheading.runtime import jsonio
    from jaxheading.train.sweep import auto_chunk, gather_from_processes

    try:
        previous = jsonio.loads((out / "sweep.json").read_text()).get("chunk")
    except (OSError, ValueError, AttributeError):
        previous = None
    if isinstance(previous, int) and previous > 0:
        say(f"chunk auto: {previous} episodes per batch (the sweep being resumed)")
        return previous
    items = s["cells_shape"][0] * s["cells_shape"][1] * s["episodes"]
    base = params_from_settings(s["method"], s["estimator"])
    chunk, why = auto_chunk(world, config, base, items, bank=bank)
    chunk = min(gather_from_processes("jaxheading/sweep/chunk", chunk, process_index,
                                      process_count))
    say(f"chunk auto: {chunk} episodes per batch ({why})")
    return chunk


def _tunnels_record(s: dict, bank, family) -> dict:
    """What a report and a bundle's provenance say about the tunnels flown."""
    if family is None:
        return {"tunnel": s["tunnels"], "tunnel_spec": bank.draws[0].spec.to_dict()}
    return {"tunnels": s["tunnels"], "family": families.family_to_dict(family)}


def _weights_digest(model) -> str | None:
    """sha256 of a network's weights (names, shapes, bytes): part of a sweep's identity."""
    if model is None:
        return None
    import hashlib

    from jaxheading.cnn import weights_dict

    digest = hashlib.sha256()
    for name, array in sorted(weights_dict(model).items()):
        digest.update(f"{name}{array.shape}{array.dtype}".encode())
        digest.update(np.ascontiguousarray(array).tobytes())
    return digest.hexdigest()


def run_tune(s: dict, say=print) -> dict:
    """CMA-ES or Adam from the paper's gains on the train tunnels; the candidates compared on
    validation episodes in those tunnels; the paper's gains and the chosen ones judged on
    the held-out tunnels (or, for one tunnel, on new episodes in it)."""
    from tqdm import tqdm

    from jaxheading.train.cost import worst_count
    from jaxheading.train.evaluation import (
        comparison_table,
        evaluate_bank,
        plot_robustness,
        runner_for,
    )

    out = Path(s["out"])
    method = s["method"]
    train, held, family = _banks(s, s["train_tunnels"])
    world = train.world
    config = _config(s, max(train.duration, held.duration))
    prov = report.provenance(_tunnels_record(s, train, family), s["seed"])
    config_record = {"command": "tune", **{k: v for k, v in s.items() if k != "cells_shape"}}
    start = time.perf_counter()
    episodes = s["eval_episodes"]
    check = runner_for(world, config, train, episodes)  # validation: train tunnels, new keys
    final = check if held is train else runner_for(world, config, held, episodes)
    rank = "cost" if s["objective"] == "mean" else "cvar10"

    def validate(params):  # seed + 2: never searched on, never reported as held out
        return evaluate_bank(check, params, train, episodes, s["seed"] + 2).overall

    paper = params_from_settings(method, s["estimator"])  # the paper's gains
    paper_check = validate(paper)
    say(f"paper gains on {'validation episodes' if family else s['tunnels']}: cost "
        f"{paper_check['cost']:.3f}, success {paper_check['success_rate']:.0%}")
    if s["search"] == "cmaes":
        from jaxheading.train.cmaes import CmaesSettings, run_cmaes

        generations = max(1, s["budget"] // (s["population"] * s["episodes"]))
        cs = CmaesSettings(method=method, population=s["population"], episodes=s["episodes"],
                           generations=generations, seed=s["seed"])
        with tqdm(total=generations, desc="CMA-ES", unit="gen", leave=False,
                  disable=None) as bar:  # None: no bar off a terminal
            def log(h):
                bar.update(1)
                bar.write(f"gen {h['generation']:>3}  best {h['best']:.3f}  mean "
                          f"{h['mean']:.3f}  std {h['std']:.3f}  success "
                          f"{h['success_rate']:.0%}")
            best_u, mean_u, history = run_cmaes(world, config, cs, paper, progress=log,
                                                bank=train, objective_name=s["objective"])
        candidates = {"best": best_u, "mean": mean_u}
        rollouts = cs.rollouts
    else:
        from jaxheading.train.grad import GradSettings, best_iterate, run_grad

        gs = GradSettings(method=method, steps=max(1, s["budget"] // s["episodes"]),
                          episodes=s["episodes"], horizon=s["horizon"],
                          learning_rate=s["learning_rate"], seed=s["seed"])
        with tqdm(total=gs.steps, desc="Adam", unit="step", leave=False,
                  disable=None) as bar:
            def log(h):
                bar.update(1)
                bar.write(f"step {h['step']:>3}  smooth loss {h['loss']:.3f}  hard cost "
                          f"{h['hard_cost']:.3f}  |grad| {h['grad_norm']:.3g}")
            final_u, history = run_grad(world, config, gs, paper, progress=log, bank=train,
                                        objective_name=s["objective"])
        candidates = {"final": final_u, "best": best_iterate(history)}
        rollouts = gs.rollouts
    scored = {name: validate(space.decode(paper, u)) for name, u in candidates.items()}
    chosen = min(scored, key=lambda n: scored[n][rank])
    tuned = space.decode(paper, candidates[chosen])
    if scored[chosen][rank] > paper_check[rank]:  # never export something worse than the paper
        chosen, tuned = "paper", paper
    judged = {"paper": evaluate_bank(final, paper, held, episodes, s["seed"] + 1),
              "tuned": evaluate_bank(final, tuned, held, episodes, s["seed"] + 1)}
    before, after = judged["paper"].overall, judged["tuned"].overall
    elapsed = time.perf_counter() - start
    where = (f"held-out tunnels of {s['tunnels']} ({held.size} tunnels, {episodes} episodes)"
             if family else f"{s['tunnels']} ({episodes} held-out episodes)")
    table = report.before_after_table(before, after)
    tuned_dict = space.gains_of(tuned)
    worst = [dict(r, name=_member_name(s, family, r["seed"])) for r in judged["tuned"].worst()]
    summary = {"command": "tune", "search": s["search"], "method": method,
               "objective": s["objective"], "search_rollouts": rollouts,
               "eval_episodes": episodes, "judged_on": where,
               "paper_gains": space.gains_of(paper), "tuned_gains": tuned_dict,
               "flown": settings_of(tuned), "chosen": chosen, "before": before,
               "after": after, "validation": {"paper": paper_check, **scored},
               "bins": {k: v.bins for k, v in judged.items()}, "worst_tunnels": worst,
               "cvar_episodes": worst_count(episodes), "seconds": elapsed,
               "provenance": prov}
    # the whole report at the end, config.json with it: a re-run into a tune's folder that
    # is interrupted leaves the old report as it was, not its config over the old results
    if family is None:  # an earlier run on a family made it; this one makes none
        drop_stale(out, "robustness.png")
    report.write_json(out / "config.json", config_record)
    report.write_json(out / "summary.json", summary)
    report.write_csv(out / "history.csv", history)
    for name, ev in judged.items():
        report.write_csv(out / f"heldout_{name}.csv", ev.tunnels)
    key = "best" if s["search"] == "cmaes" else "loss"
    title = (f"{s['search']} on {s['tunnels']} ({method})" +
             ("" if key == "best" else ": smooth loss"))
    report.plot_convergence(out, history, key, title,
                            reference=paper_check["cost"] if key == "best" else None)
    if family is not None:
        plot_robustness(out / "robustness.png", judged, f"{method} on held-out tunnels of "
                        f"{s['tunnels']}: paper vs tuned gains")
    report.write_bundle(out, tuned, after, prov, model=config.cnn)
    say(f"judged on {where}:")
    say(table)
    if family is not None:
        say(comparison_table(judged))
        say("worst held-out tunnels (tuned gains): " + ", ".join(
            f"{r['name']} (cost {r['cost']:.2f})" for r in worst))
    axes = space.axes(method)
    say("tuned: " + ", ".join(f"{a.name} {tuned_dict[a.name]:.3f}" for a in axes) +
        f"  ({rollouts} search rollouts, {elapsed:.0f} s); report in {out}/")
    return summary


def _member_name(s: dict, family, seed: int) -> str:
    """How to fly a family's tunnel again (`sim.families.member_name`)."""
    return s["tunnels"] if family is None else families.member_name(s["tunnels"], seed)


def run_sweep_report(s: dict, say=print, process_index: int = 0,
                     process_count: int = 1) -> dict:
    """The grid sweep with its table, heatmaps, summary and bundle of the best cell.

    With several processes (`jax.distributed` initialised by the caller) each flies its
    share of the chunks, all wait for the last one, and process 0 alone writes the report
    from the chunk files in the shared OUT folder; the others return a short summary.
    """
    from tqdm import tqdm

    from jaxheading.train.sweep import (
        SweepSettings,
        check_sweep,
        gather_from_processes,
        owned_items,
        run_sweep,
        sweep_table,
    )

    out = Path(s["out"])
    # a family: episode e of every cell flies train tunnel e (as many tunnels as episodes)
    bank, _, family = _banks({**s, "eval_tunnels": 1}, s["episodes"])
    world = bank.world
    config = _config(s, bank.duration)
    record = _tunnels_record(s, bank, family)
    chunk = s["chunk"]
    if chunk == "auto":
        chunk = _auto_chunk(s, out, world, config, None if family is None else bank, say,
                            process_index, process_count)
    settings = SweepSettings(method=s["method"], tunnel=s["tunnels"], cells=s["cells_shape"],
                             episodes=s["episodes"], seed=s["seed"], chunk=chunk,
                             duration=config.duration, weights=s.get("weights"),
                             estimator=s["estimator"], tunnel_spec=record.get("tunnel_spec"),
                             weights_sha256=_weights_digest(config.cnn),
                             family=None if family is None else
                             {**record["family"], "seeds": list(bank.seeds)})
    lead = process_index == 0
    check_sweep(out, settings)  # a different sweep in OUT is refused before anything is written
    if lead:
        report.write_json(out / "config.json", {"command": "sweep", **{
            k: v for k, v in s.items() if k != "cells_shape"}})
    n_cells = settings.cells[0] * settings.cells[1]
    total = n_cells * settings.episodes
    start = time.perf_counter()
    desc = "sweep" if process_count == 1 else f"sweep {process_index}/{process_count}"
    with tqdm(total=owned_items(settings, process_index, process_count), desc=desc,
              unit="episode", leave=False, disable=None) as bar:
        mine = run_sweep(world, config, settings, out, progress=bar.update,
                         process_index=process_index, process_count=process_count,
                         bank=None if family is None else bank)
    flown_by = gather_from_processes("jaxheading/sweep/flown", mine, process_index,
                                     process_count)
    flown = sum(flown_by)
    elapsed = time.perf_counter() - start
    if not lead:
        say(f"process {process_index}/{process_count}: {mine} chunks flown now; "
            f"process 0 writes the report in {out}/")
        return {"command": "sweep", "process_index": process_index, "chunks_flown_now": mine}
    # every process says it is done: the report comes from the whole sweep or not at all
    # (ValueError naming the missing chunks), and is written only once it is all computed
    table = sweep_table(out, settings)
    axes = space.axes(s["method"])
    best = min(table, key=lambda r: r["cost" if s["objective"] == "mean" else "cvar10"])
    best_params = settings.base_params().replace(**{a.name: best[a.name] for a in axes})
    report.write_csv(out / "sweep.csv", table)
    report.plot_heatmaps(out, table, axes, settings.cells)
    prov = report.provenance(record, s["seed"])
    summary = {"command": "sweep", "method": s["method"], "cells": list(settings.cells),
               "episodes_per_cell": settings.episodes, "rollouts": total,
               "chunks_flown_now": flown, "processes": process_count,
               "chunks_flown_by_process": flown_by, "seconds": elapsed,
               "rollouts_per_s": (flown * settings.chunk) / elapsed if flown else None,
               "best": best, "identity": settings.identity, "provenance": prov}
    report.write_json(out / "summary.json", summary)
    report.write_bundle(out, best_params, best, prov, model=config.cnn)
    say("best cell: " + ", ".join(f"{a.name} {best[a.name]:.3f}" for a in axes) +
        f"  cost {best['cost']:.3f}  success {best['success_rate']:.0%}  "
        f"({total} rollouts, {flown} chunks flown now, {elapsed:.0f} s); report in {out}/")
    return summary
