"""Gains judged on a bank of tunnels: per tunnel, per curvature bin, overall, worst first.

    evaluate_bank(runner, params, bank, episodes, seed) -> Evaluation

Episode j flies tunnel j % bank.size with key j of `episode_keys(seed, episodes)`, so two
gains evaluated with the same (bank, episodes, seed) fly the same episodes in the same
tunnels (common random numbers), and `fly --bundle`, `evaluate` and `tune` reproduce one
another. A `BatchRunner` built on the bank flies them (`runner_for`).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from jaxheading.output import save_figure
from jaxheading.sim.families import curvature_of
from jaxheading.train.batch import BatchRunner
from jaxheading.train.cost import DEFAULT_WEIGHTS, hard_cost, objective

__all__ = ["Evaluation", "evaluate_bank", "runner_for", "episode_index", "CURVATURE_BINS",
           "comparison_table", "plot_robustness"]

# 1/m: straight-ish (radius > 20 m), gentle, tight, very tight (radius < 5 m)
CURVATURE_BINS = (0.0, 0.05, 0.1, 0.2, math.inf)
# Metrics field -> the name `sim.metrics.aggregate` gives its mean (so tables share keys)
_METRICS = {"success": "success_rate", "crashed": "crash_rate",
            "progress_frac": "mean_progress_frac", "rms_lateral": "rms_lateral",
            "rms_yaw_rate": "rms_yaw_rate", "sign_flips_per_s": "sign_flips_per_s"}


@dataclasses.dataclass(frozen=True)
class Evaluation:
    """`overall` and `bins` (per curvature bin) and `tunnels` (one row per tunnel, its
    generator parameters and seed with the means of its episodes), as plain floats."""

    overall: dict
    bins: list
    tunnels: list

    def worst(self, n: int = 5) -> list:
        """The `n` tunnels of highest mean cost, worst first."""
        return sorted(self.tunnels, key=lambda r: -r["cost"])[:n]


def episode_index(bank, episodes: int) -> np.ndarray:
    """The tunnel of each episode: round robin over the bank."""
    return np.arange(episodes, dtype=np.int32) % bank.size


def runner_for(world, config, bank, episodes: int) -> BatchRunner:
    return BatchRunner(world, config, episodes, what="evaluation episodes",
                       tunnels=bank.tunnels)


def _summary(m: dict, cost: np.ndarray, sel) -> dict:
    row = {name: float(np.mean(m[k][sel])) for k, name in _METRICS.items()}
    row["cost"] = float(np.mean(cost[sel]))
    row["cvar10"] = float(objective(cost[sel], "cvar10"))  # mean of the worst 10%
    row["episodes"] = int(np.sum(sel))
    return row


def evaluate_bank(runner: BatchRunner, params, bank, episodes: int, seed: int,
                  weights=DEFAULT_WEIGHTS) -> Evaluation:
    """Fly `params` (a params pytree, the same for every episode) on the bank (module doc)."""
    import jax

    from jaxheading.train.sweep import episode_keys

    keys = episode_keys(seed, episodes)
    index = episode_index(bank, episodes)
    batch = jax.tree.map(lambda v: np.full((episodes,), float(v), np.float32), params)
    metrics = runner(batch, keys, index)
    m = {k: np.asarray(getattr(metrics, k), np.float64) for k in _METRICS}
    cost = np.asarray(hard_cost(metrics, weights), np.float64)
    tunnels = []
    for t, (tunnel_seed, d) in enumerate(zip(bank.seeds, bank.draws, strict=True)):
        sel = index == t
        if not sel.any():
            continue
        spec = d.spec
        tunnels.append(dict(seed=tunnel_seed, width=spec.width, height=spec.height,
                            length=spec.length, s_wavelength=spec.s_wavelength,
                            s_amplitude=spec.s_amplitude, curvature=curvature_of(spec),
                            clutter=spec.clutter, **d.sensors, **_summary(m, cost, sel)))
    curvature = np.array([curvature_of(bank.draws[i].spec) for i in index])
    bins = []
    for lo, hi in zip(CURVATURE_BINS[:-1], CURVATURE_BINS[1:], strict=True):
        sel = (curvature >= lo) & (curvature < hi)
        if sel.any():
            bins.append(dict(curvature_min=lo, curvature_max=hi, **_summary(m, cost, sel)))
    overall = _summary(m, cost, np.ones(episodes, bool))
    overall["tunnels"] = int(min(episodes, bank.size))
    return Evaluation(overall=overall, bins=bins, tunnels=tunnels)


def comparison_table(named: dict) -> str:
    """Markdown: overall and per-curvature-bin success, cost and lateral RMS of several
    `Evaluation`s (name -> Evaluation) of the same episodes."""
    names = list(named)
    head = "| curvature 1/m | episodes | " + " | ".join(
        f"{n}: success | {n}: cost | {n}: RMS m" for n in names) + " |"
    rule = "|---|---:|" + "---:|---:|---:|" * len(names)
    lines = [head, rule]

    def row(label, rows):
        cells = " | ".join(f"{r['success_rate']:.0%} | {r['cost']:.3f} | {r['rms_lateral']:.3f}"
                           for r in rows)
        lines.append(f"| {label} | {rows[0]['episodes']} | {cells} |")

    first = named[names[0]]
    for b, bin_ in enumerate(first.bins):
        hi = "∞" if math.isinf(bin_["curvature_max"]) else f"{bin_['curvature_max']:g}"
        row(f"{bin_['curvature_min']:g}–{hi}", [named[n].bins[b] for n in names])
    row("**all**", [named[n].overall for n in names])
    return "\n".join(lines)


def plot_robustness(path, named: dict, title: str):
    """Success rate and lateral RMS per tunnel against curvature and width, one colour per
    `Evaluation` (name -> Evaluation); the five worst tunnels of the last are labelled
    with their seeds."""
    from jaxheading.train.report import _pyplot

    plt = _pyplot()
    fig, axes = plt.subplots(2, 2, figsize=(10, 7), sharey="row")
    colours = ["0.55", "tab:blue", "tab:orange", "tab:green"]
    for (name, ev), colour in zip(named.items(), colours, strict=False):
        rows = ev.tunnels
        for col, key in enumerate(("curvature", "width")):
            x = [r[key] for r in rows]
            axes[0, col].scatter(x, [r["success_rate"] for r in rows], s=14, c=colour,
                                 alpha=0.7, label=name)
            axes[1, col].scatter(x, [r["rms_lateral"] for r in rows], s=14, c=colour,
                                 alpha=0.7)
    last = list(named.values())[-1]
    for r in last.worst():
        axes[0, 0].annotate(str(r["seed"]), (r["curvature"], r["success_rate"]), fontsize=7)
    axes[0, 0].set_ylabel("success rate")
    axes[1, 0].set_ylabel("lateral RMS (m)")
    axes[1, 0].set_xlabel("peak curvature (1/m)")
    axes[1, 1].set_xlabel("width (m)")
    axes[0, 0].legend(fontsize=8)
    fig.suptitle(title)
    fig.tight_layout()
    save_figure(fig, path, 110)
    plt.close(fig)
    return path
