"""Grid sweep over a method's two gains, resumable, sharded over all devices.

All cells x episodes are one flat list of work items flown in fixed-size chunks by a
`BatchRunner`. Each finished chunk is written at once, atomically, as its own CSV under
`OUT/chunks/`; a sweep that is interrupted (Ctrl-C, a kill) and started again with the
same settings skips the chunks on disk and loses nothing. Every cell flies the same R
episodes (common random numbers).
"""

from __future__ import annotations

import csv
import dataclasses
import json
import os
from pathlib import Path

import jax
import numpy as np

from sim.rollout import FlightConfig, Metrics
from train.batch import BatchRunner
from train.cost import DEFAULT_WEIGHTS, hard_cost
from train.space import grid_points, space, to_gains

__all__ = ["SweepSettings", "run_sweep", "sweep_table", "episode_keys"]

METRIC_FIELDS = [f.name for f in dataclasses.fields(Metrics)]


@dataclasses.dataclass(frozen=True)
class SweepSettings:
    """What defines a sweep; saved as OUT/sweep.json and checked on resume."""

    method: str
    tunnel: str
    cells: tuple[int, int] = (8, 8)
    episodes: int = 8
    seed: int = 0
    chunk: int = 64  # episodes per batch: fits memory, one compile
    duration: float = 0.0  # s; 0 = long enough for the tunnel


def episode_keys(seed: int, episodes: int):
    """The R episode keys every candidate shares."""
    return jax.random.split(jax.random.fold_in(jax.random.key(seed), 0x5EED), episodes)


def _work_items(settings: SweepSettings):
    """(cell index, episode index) for every item, cells slowest."""
    n_cells = settings.cells[0] * settings.cells[1]
    cell = np.repeat(np.arange(n_cells), settings.episodes)
    episode = np.tile(np.arange(settings.episodes), n_cells)
    return cell, episode


def _write_chunk(path: Path, rows: list[dict]):
    tmp = path.with_suffix(".tmp")
    with tmp.open("w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
        handle.flush()
        os.fsync(handle.fileno())
    tmp.replace(path)  # atomic: a chunk file is either whole or absent


def _check_settings(out: Path, settings: SweepSettings):
    meta = out / "sweep.json"
    mine = dataclasses.asdict(settings)
    mine["cells"] = list(settings.cells)
    if meta.exists():
        theirs = json.loads(meta.read_text())
        if theirs != mine:
            raise ValueError(f"{out} holds a different sweep ({theirs}); use another --out")
    else:
        out.mkdir(parents=True, exist_ok=True)
        meta.write_text(json.dumps(mine, indent=1))


def run_sweep(world, config: FlightConfig, settings: SweepSettings, out, weights=DEFAULT_WEIGHTS,
              progress=None, max_chunks: int | None = None, devices=None):
    """Fly every missing chunk of the sweep into OUT/chunks; return the number flown.

    `max_chunks` stops early (as an interruption would); `progress(n_episodes)` is called
    after each chunk, also for chunks found on disk.
    """
    out = Path(out)
    _check_settings(out, settings)
    chunks_dir = out / "chunks"
    chunks_dir.mkdir(exist_ok=True)
    cell, episode = _work_items(settings)
    u = grid_points(*settings.cells)
    keys = episode_keys(settings.seed, settings.episodes)
    axes = space(settings.method)
    runner = None
    flown = 0
    for c, start in enumerate(range(0, len(cell), settings.chunk)):
        path = chunks_dir / f"chunk_{c:05d}.csv"
        items = slice(start, start + settings.chunk)
        if path.exists():
            if progress:
                progress(len(cell[items]))
            continue
        if max_chunks is not None and flown >= max_chunks:
            break
        runner = runner or BatchRunner(world, config, settings.chunk, devices)
        gains = to_gains(settings.method, u[cell[items]])
        metrics = runner(gains, keys[episode[items]])
        cost = np.asarray(hard_cost(metrics, weights))
        rows = []
        for j, (ci, ei) in enumerate(zip(cell[items], episode[items], strict=True)):
            row = {"cell": int(ci), "episode": int(ei)}
            row.update({a.name: float(getattr(gains, a.name)[j]) for a in axes})
            row.update({f: float(getattr(metrics, f)[j]) for f in METRIC_FIELDS})
            row["cost"] = float(cost[j])
            rows.append(row)
        _write_chunk(path, rows)
        flown += 1
        if progress:
            progress(len(rows))
    return flown


def sweep_table(out, settings: SweepSettings) -> list[dict]:
    """Per cell: gains, episodes, success rate, mean cost and metrics (from the chunk files)."""
    rows = []
    for path in sorted((Path(out) / "chunks").glob("chunk_*.csv")):
        with path.open() as handle:
            rows.extend(csv.DictReader(handle))
    axes = [a.name for a in space(settings.method)]
    by_cell: dict[int, list[dict]] = {}
    for row in rows:
        by_cell.setdefault(int(row["cell"]), []).append(row)
    table = []
    for cell in sorted(by_cell):
        group = by_cell[cell]
        mean = lambda key: float(np.mean([float(r[key]) for r in group]))  # noqa: B023
        entry = {"cell": cell, **{a: float(group[0][a]) for a in axes},
                 "episodes": len(group), "success_rate": mean("success"),
                 "crash_rate": mean("crashed"), "cost": mean("cost")}
        for key in ("progress_frac", "rms_lateral", "rms_yaw_rate", "sign_flips_per_s",
                    "min_clearance"):
            entry[key] = mean(key)
        table.append(entry)
    return table


def write_table(path, table: list[dict]):
    with Path(path).open("w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=list(table[0]))
        writer.writeheader()
        writer.writerows(table)
