"""Report folders of the tuning commands: provenance, tables, plots and the gains bundle.

A report folder holds `config.json` (the full settings: `--config` on it re-runs the
experiment), `summary.json` (results and provenance: tunnel, seeds, package versions,
devices, date), CSV tables, PNG plots and `bundle/`, the tuned gains as a runtime bundle
(`jaxheading.runtime.bundle`: `bundle/manifest.json`, loaded on the MAV by
`HeadingRuntime.from_bundle`).
"""

from __future__ import annotations

import datetime
import importlib.metadata
import platform
from pathlib import Path

import numpy as np

from jaxheading.output import save_figure, write_atomic, write_csv
from jaxheading.runtime import jsonio

__all__ = ["provenance", "write_json", "write_csv", "write_bundle", "plot_heatmaps",
           "plot_convergence", "before_after_table"]

_PACKAGES = ("jaxheading", "jax", "jaxlib", "mujoco", "mujoco-mjx", "evosax", "optax", "numpy")


def provenance(tunnels: dict, seed: int) -> dict:
    """Date, versions and devices, with `tunnels` (what was flown: a tunnel and its spec, or
    a family and its ranges) and the run's seed."""
    import jax

    versions = {}
    for name in _PACKAGES:
        try:
            versions[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            versions[name] = None
    return {
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        **tunnels, "seed": seed,
        "versions": versions, "python": platform.python_version(),
        "devices": [str(d) for d in jax.devices()], "platform": jax.devices()[0].platform,
    }


def write_json(path, data) -> Path:
    """`data` as strict JSON (`runtime.jsonio.dumps`: NaN and inf as null, NumPy as Python)."""
    return write_atomic(path, jsonio.dumps(data, indent=1))


def write_bundle(out, params, metrics: dict, prov: dict, model=None) -> Path:
    """`OUT/bundle/`: the runtime bundle of the flown `params`; returns its manifest.

    The bundle holds exactly the settings that were flown (`jaxheading.export`); the gains
    and the metrics go into the provenance beside `prov` (tunnel, seed, versions, devices).
    A learned method carries its network, `model`.
    """
    from jaxheading import __version__
    from jaxheading.export import export_bundle
    from jaxheading.train.space import gains_of

    provenance = {**prov, "created": prov.get("date") or datetime.datetime.now(
                      datetime.timezone.utc).isoformat(timespec="seconds"),
                  "jaxheading_version": __version__, "gains": gains_of(params),
                  "metrics": metrics}
    path = export_bundle(Path(out) / "bundle", params, model=model, provenance=provenance)
    return path / "manifest.json"


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_heatmaps(out, table: list[dict], axes, cells) -> list[Path]:
    """Success-rate and cost heatmaps over the grid, the best (lowest-cost) cell starred."""
    plt = _pyplot()
    n0, n1 = cells
    a0 = sorted({r[axes[0].name] for r in table})
    a1 = sorted({r[axes[1].name] for r in table})
    paths = []
    best = min(table, key=lambda r: r["cost"])
    for key, cmap, label in (("success_rate", "viridis", "success rate"),
                             ("cost", "magma_r", "mean cost (lower is better)")):
        grid = np.full((n0, n1), np.nan)
        for r in table:
            grid[a0.index(r[axes[0].name]), a1.index(r[axes[1].name])] = r[key]
        fig, ax = plt.subplots(figsize=(6, 5))
        image = ax.imshow(grid.T, origin="lower", cmap=cmap, aspect="auto")
        fig.colorbar(image, ax=ax, label=label)
        ax.set_xticks(range(n0), [f"{v:.2g}" for v in a0], rotation=45)
        ax.set_yticks(range(n1), [f"{v:.2g}" for v in a1])
        ax.set_xlabel(axes[0].name)
        ax.set_ylabel(axes[1].name)
        ax.plot(a0.index(best[axes[0].name]), a1.index(best[axes[1].name]), "*", ms=18,
                mfc="cyan", mec="k", label=f"best: cost {best['cost']:.3f}")
        ax.legend(loc="upper right", fontsize=8)
        ax.set_title(label)
        fig.tight_layout()
        path = save_figure(fig, Path(out) / f"heatmap_{key}.png", 100)
        plt.close(fig)
        paths.append(path)
    return paths


def plot_convergence(out, history: list[dict], key: str, title: str, reference=None) -> Path:
    """Cost against rollouts spent (CMA-ES generations or gradient steps)."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(6, 4))
    x = [h["rollouts"] for h in history]
    if key == "best":
        ax.plot(x, [h["best"] for h in history], "o-", label="generation best")
        ax.plot(x, [h["mean"] for h in history], ".--", label="generation mean")
        ax.plot(x, [h["best_so_far"] for h in history], "k-", lw=1, label="best so far")
    else:
        ax.plot(x, [h[key] for h in history], "o-", label=key)
    if reference is not None:
        ax.axhline(reference, color="grey", ls=":", label=f"paper gains: {reference:.3f}")
    ax.set_xlabel("rollouts")
    ax.set_ylabel("cost")
    ax.set_title(title)
    ax.legend(fontsize=8)
    fig.tight_layout()
    path = save_figure(fig, Path(out) / "convergence.png", 100)
    plt.close(fig)
    return path


def before_after_table(before: dict, after: dict) -> str:
    rows = [("success rate", "success_rate", "{:.0%}"), ("crash rate", "crash_rate", "{:.0%}"),
            ("mean progress", "mean_progress_frac", "{:.0%}"),
            ("lateral RMS (m)", "rms_lateral", "{:.3f}"),
            ("yaw-rate RMS (rad/s)", "rms_yaw_rate", "{:.3f}"),
            ("sign flips / s", "sign_flips_per_s", "{:.3f}"), ("cost", "cost", "{:.3f}")]
    lines = [f"{'':<22}{'paper gains':>14}{'tuned gains':>14}"]
    for label, key, fmt in rows:
        lines.append(f"{label:<22}{fmt.format(before[key]):>14}{fmt.format(after[key]):>14}")
    return "\n".join(lines)
