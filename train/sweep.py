"""Grid sweep over a method's two gains: resumable, sharded, split over processes.

All cells x episodes are one flat list of work items flown in fixed-size chunks by a
`BatchRunner`. Each finished chunk is written at once, atomically, as its own CSV under
`OUT/chunks/`, sealed with a checksum, the run's identity and its index (`train.files`);
a sweep that is interrupted (Ctrl-C, a kill) and started again with the same settings
skips the chunks whose seal holds and whose rows are exactly their own (cell, episode)
items, flies the rest (a cut, foreign or misplaced chunk among them) and loses nothing.
The identity is a hash of the full settings, the tunnel's content and the CNN's weights
included, so a resume never mixes two tunnels. Every cell flies the same R
episodes (common random numbers).

Several processes (`jax.distributed`, one per node) share one sweep without talking to each
other while they fly: chunk `c` belongs to process `c % P`, which flies it on its own local
devices into the same (shared) OUT folder. Ownership is a pure function of the chunk index,
so a process that died leaves only its own chunks missing, and any later run, with any P,
flies exactly those. `gather_from_processes` is the one barrier, after the flying.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import os
import uuid
from pathlib import Path

import jax
import numpy as np

from jaxheading.params import params_from_settings
from jaxheading.runtime import jsonio
from jaxheading.sim.rollout import FlightConfig, Metrics
from jaxheading.train import space
from jaxheading.train.batch import BatchRunner
from jaxheading.train.cost import DEFAULT_WEIGHTS, hard_cost, objective
from jaxheading.train.files import identity, sealed, unseal, write_atomic
from jaxheading.train.limits import check_cells, check_number
from jaxheading.train.space import grid_points

__all__ = ["SweepSettings", "run_sweep", "sweep_table", "episode_keys", "chunk_slices",
           "auto_chunk",
           "chunk_owner", "owned_items", "missing_chunks", "gather_from_processes", "check_sweep",
           "chunk_path"]

METRIC_FIELDS = [f.name for f in dataclasses.fields(Metrics)]
BARRIER_TIMEOUT_S = 7 * 24 * 3600  # a finished process may wait long for the slowest one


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
    weights: str | None = None  # method cnn: the network flown (a resume must match)
    estimator: dict = dataclasses.field(default_factory=dict)  # settings off the defaults
    tunnel_spec: dict | None = None  # the tunnel's content (a file's text can change)
    weights_sha256: str | None = None  # method cnn: a digest of the network's weights
    family: dict | None = None  # a tunnel family's ranges and seeds (episode e: tunnel e)

    def __post_init__(self):
        """ValueError naming a field out of its range (`train.limits`, as the flags)."""
        check_cells(self.cells)
        for name in ("episodes", "seed", "chunk", "duration"):
            check_number(name, getattr(self, name))
        if not isinstance(self.estimator, dict):
            raise ValueError(f"estimator must be an object of settings, got {self.estimator!r}")
        self.base_params()  # ValueError naming an unknown method or a bad setting

    @property
    def identity(self) -> str:
        """What makes a resume the same sweep: a hash of every field."""
        return identity(_as_json(self))

    def base_params(self):
        """The params every cell flies, its gains aside: the defaults with `estimator`."""
        return params_from_settings(self.method, self.estimator, strict=True)


def episode_keys(seed: int, episodes: int):
    """The R episode keys every candidate shares."""
    return jax.random.split(jax.random.fold_in(jax.random.key(seed), 0x5EED), episodes)


def _work_items(settings: SweepSettings):
    """(cell index, episode index) for every item, cells slowest."""
    n_cells = settings.cells[0] * settings.cells[1]
    cell = np.repeat(np.arange(n_cells), settings.episodes)
    episode = np.tile(np.arange(settings.episodes), n_cells)
    return cell, episode


AUTO_CHUNK_SHARE = 0.6  # of the free memory an automatic chunk may take
AUTO_CHUNKS = 8  # past 64 episodes, an automatic chunk leaves this many: progress, resume


def auto_chunk(world, config: FlightConfig, params, items: int, devices=None,
               probe: int = 64, bank=None) -> tuple[int, str]:
    """(episodes per chunk, why) for a sweep of `items` episodes of `params` (a params
    pytree: its structure is compiled): what fits in
    AUTO_CHUNK_SHARE of the free memory of each device (from a `probe`-sized batch's
    compiled need), at most max(64, items / AUTO_CHUNKS) (rounded up to the devices), at
    least one per device."""
    from jaxheading.memory import free_bytes, needed_bytes
    from jaxheading.runtime.schema import RUN_LIMITS

    devices = list(devices or jax.local_devices())
    runner = BatchRunner(world, config, probe, devices, what="episodes per chunk",
                         tunnels=None if bank is None else bank.tunnels)
    compiled = runner.compile(params)
    need = needed_bytes(compiled)
    free = free_bytes(devices[0])
    n_dev = len(devices)
    per_chunk = max(min(items, 64), -(-items // AUTO_CHUNKS))  # small sweeps: one batch
    spread = -(-per_chunk // n_dev) * n_dev
    if need is None or free is None:
        return min(spread, probe), "memory unknown: the probe size"
    per_episode = need / (runner.size / n_dev)  # one device's share
    if devices[0].platform == "cpu":  # the CPU devices share the host's RAM
        per_episode *= n_dev
    fits = int(AUTO_CHUNK_SHARE * free / per_episode) * (1 if devices[0].platform == "cpu"
                                                          else n_dev)
    chunk = max(n_dev, min(fits, spread, RUN_LIMITS["batch"]))
    return chunk, (f"{per_episode / 1e6:.2f} MB per episode, {free / 1e9:.1f} GB free on "
                   f"{devices[0].device_kind}: {fits} fit; {items} episodes in at least "
                   f"{AUTO_CHUNKS} chunks")


def chunk_slices(settings: SweepSettings) -> list[slice]:
    """The fixed chunks of the flat work list; chunk c is `items[chunk_slices(s)[c]]`."""
    n_items = settings.cells[0] * settings.cells[1] * settings.episodes
    return [slice(start, min(start + settings.chunk, n_items))
            for start in range(0, n_items, settings.chunk)]


def chunk_owner(chunk: int, process_count: int) -> int:
    """The process that flies a chunk: round robin, so the shares differ by at most one."""
    return chunk % process_count


def owned_items(settings: SweepSettings, process_index: int = 0, process_count: int = 1) -> int:
    """How many work items a process is responsible for (flown now or found on disk)."""
    return sum(s.stop - s.start for c, s in enumerate(chunk_slices(settings))
               if chunk_owner(c, process_count) == process_index)


def chunk_path(out, chunk: int) -> Path:
    return Path(out) / "chunks" / f"chunk_{chunk:05d}.csv"


def _seal(settings: SweepSettings, chunk: int) -> str:
    """What chunk `chunk`'s seal names: this sweep and this index."""
    return f"{settings.identity}/{chunk}"


def _read_chunk(out, settings: SweepSettings, chunk: int) -> list[dict] | None:
    """Chunk `chunk`'s rows, or None if it is absent, cut, changed, another sweep's or
    another chunk's: its seal must name this sweep and this index, and its rows must be
    exactly its own (cell, episode) items, in order."""
    try:
        body = unseal(chunk_path(out, chunk).read_text(), _seal(settings, chunk))
    except (OSError, UnicodeDecodeError):
        return None
    if body is None:
        return None
    rows = list(csv.DictReader(io.StringIO(body)))
    cell, episode = _work_items(settings)
    items = chunk_slices(settings)[chunk]
    mine = [(str(c), str(e)) for c, e in zip(cell[items], episode[items], strict=True)]
    return rows if [(r.get("cell"), r.get("episode")) for r in rows] == mine else None


def missing_chunks(out, settings: SweepSettings) -> list[int]:
    """Indices of the chunks not (yet) on disk whole, for this sweep."""
    return [c for c in range(len(chunk_slices(settings)))
            if _read_chunk(out, settings, c) is None]


def _write_chunk(out, chunk: int, rows: list[dict], settings: SweepSettings):
    text = io.StringIO()
    writer = csv.DictWriter(text, fieldnames=list(rows[0]), lineterminator="\n")
    writer.writeheader()
    writer.writerows(rows)
    write_atomic(chunk_path(out, chunk), sealed(text.getvalue(), _seal(settings, chunk)))


def _as_json(settings: SweepSettings) -> dict:
    mine = dataclasses.asdict(settings)
    mine["cells"] = list(settings.cells)
    return json.loads(json.dumps(mine))


def check_sweep(out: Path, settings: SweepSettings):
    """Write OUT/sweep.json, or check the one there: a resume must be the same sweep.

    Several processes may start a sweep at the same moment: the file is written whole under
    a private name and linked into place (atomic, and only the first link wins), so nobody
    reads half a file and identical settings from a second writer are accepted.
    """
    meta = out / "sweep.json"
    mine = {**_as_json(settings), "identity": settings.identity}
    if not meta.exists():
        out.mkdir(parents=True, exist_ok=True)
        tmp = out / f".sweep.json.{uuid.uuid4().hex}.tmp"  # unique across hosts, unlike a pid
        tmp.write_text(json.dumps(mine, indent=1))
        try:
            os.link(tmp, meta)
        except FileExistsError:
            pass  # another process was first: compared below
        except OSError:  # a filesystem without hard links: replace is atomic, not exclusive
            os.replace(tmp, meta)
        tmp.unlink(missing_ok=True)
    try:
        theirs = jsonio.loads(meta.read_text())
    except (OSError, UnicodeDecodeError, ValueError) as err:
        raise ValueError(f"{meta}: not a sweep's record ({err}); use another --out") from None
    if theirs != mine:
        raise ValueError(f"{out} holds a different sweep ({theirs}); use another --out")


def run_sweep(world, config: FlightConfig, settings: SweepSettings, out, weights=DEFAULT_WEIGHTS,
              progress=None, max_chunks: int | None = None, devices=None,
              process_index: int = 0, process_count: int = 1, bank=None):
    """Fly every missing chunk of the sweep that this process owns; return the number flown.

    With `bank` (a `sim.bank.Bank`), episode e flies tunnel e % bank.size in every cell.

    With `process_count` P > 1 this process flies only the chunks c with c % P ==
    `process_index`, on `devices` (default: its local devices; never another process's, so
    the rollout needs no cross-process collective). It returns without waiting for the
    others: see `gather_from_processes`. `max_chunks` stops early (as an interruption
    would); `progress(n_episodes)` is called after each owned chunk, also for chunks found
    on disk.
    """
    if not (isinstance(process_count, int) and process_count >= 1
            and isinstance(process_index, int) and 0 <= process_index < process_count):
        raise ValueError(f"need 0 <= process_index < process_count, got {process_index} "
                         f"and {process_count}")
    out = Path(out)
    check_sweep(out, settings)
    (out / "chunks").mkdir(exist_ok=True)
    for c in range(len(chunk_slices(settings))):  # refused before anything is flown
        if chunk_path(out, c).is_dir():
            raise ValueError(f"{chunk_path(out, c)} is a folder where the sweep writes a "
                             f"chunk file; remove it or use another --out")
    cell, episode = _work_items(settings)
    u = grid_points(*settings.cells)
    keys = episode_keys(settings.seed, settings.episodes)
    base = settings.base_params()
    axes = space.axes(settings.method)
    devices = devices or jax.local_devices()
    runner = None
    flown = 0
    for c, items in enumerate(chunk_slices(settings)):
        if chunk_owner(c, process_count) != process_index:
            continue
        if _read_chunk(out, settings, c) is not None:
            if progress:
                progress(len(cell[items]))
            continue
        if max_chunks is not None and flown >= max_chunks:
            break
        runner = runner or BatchRunner(world, config, settings.chunk, devices,
                                       what="episodes per chunk",
                                       tunnels=None if bank is None else bank.tunnels)
        candidates = space.decode(base, u[cell[items]])
        index = None if bank is None else episode[items] % bank.size
        metrics = runner(candidates, keys[episode[items]], index)
        cost = np.asarray(hard_cost(metrics, weights))
        rows = []
        for j, (ci, ei) in enumerate(zip(cell[items], episode[items], strict=True)):
            row = {"cell": int(ci), "episode": int(ei)}
            if bank is not None:
                row["tunnel_seed"] = int(bank.seeds[ei % bank.size])
            row.update({a.name: float(getattr(candidates, a.name)[j]) for a in axes})
            row.update({f: float(getattr(metrics, f)[j]) for f in METRIC_FIELDS})
            row["cost"] = float(cost[j])
            rows.append(row)
        _write_chunk(out, c, rows, settings)  # whole or absent
        flown += 1
        if progress:
            progress(len(rows))
    return flown


def gather_from_processes(name: str, value: int, process_index: int, process_count: int,
                          timeout_s: float = BARRIER_TIMEOUT_S) -> list[int]:
    """A barrier of all the processes; returns every process's `value`, by process index.

    It goes through the `jax.distributed` coordination service (the TCP link each process
    holds to the coordinator), not a device collective such as `multihost_utils.
    sync_global_devices`: nothing compiles, no accelerator is involved, and nothing times
    out while a finished process waits (a CPU gloo collective gives up when the processes
    reach it more than 30 s apart). A process that dies meanwhile is caught by the
    service's heartbeat, which stops the others with an error.
    """
    if process_count == 1:
        return [value]
    from jax._src import distributed  # the coordination client has no public handle yet

    client = distributed.global_state.client
    if client is None:
        raise RuntimeError("process_count > 1 needs jax.distributed.initialize() first")
    client.key_value_set(f"{name}/{process_index}", str(int(value)))
    client.wait_at_barrier(name, int(timeout_s * 1000))
    return [int(client.blocking_key_value_get(f"{name}/{i}", 60_000))
            for i in range(process_count)]


def sweep_table(out, settings: SweepSettings) -> list[dict]:
    """Per cell: gains, episodes, success rate, mean cost and metrics (from the chunk files).

    Only from the whole sweep: ValueError if a chunk is missing or not whole (running the
    sweep again flies it), so every cell has all its episodes, each once.
    """
    chunks = [_read_chunk(out, settings, c) for c in range(len(chunk_slices(settings)))]
    missing = [c for c, rows in enumerate(chunks) if rows is None]
    if missing:
        raise ValueError(f"{len(missing)} chunks are missing or not whole in {out}/chunks "
                         f"(first {missing[0]}); running the sweep again flies them (with "
                         f"several processes: is {out} on a filesystem they all share?)")
    rows = [row for chunk in chunks for row in chunk]
    axes = [a.name for a in space.axes(settings.method)]
    by_cell: dict[int, list[dict]] = {}
    for row in rows:
        by_cell.setdefault(int(row["cell"]), []).append(row)
    table = []
    for cell in sorted(by_cell):
        group = by_cell[cell]
        mean = lambda key: float(np.mean([float(r[key]) for r in group]))  # noqa: B023
        costs = [float(r["cost"]) for r in group]
        entry = {"cell": cell, **{a: float(group[0][a]) for a in axes},
                 "episodes": len(group), "success_rate": mean("success"),
                 "crash_rate": mean("crashed"), "cost": mean("cost"),
                 "cvar10": float(objective(np.asarray(costs), "cvar10"))}
        for key in ("progress_frac", "rms_lateral", "rms_yaw_rate", "sign_flips_per_s",
                    "min_clearance"):
            entry[key] = mean(key)
        table.append(entry)
    return table
