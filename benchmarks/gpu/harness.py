"""The harness of benchmarks.gpu: what every section shares.

The command line and section selection (`parse_args`, `main`: each section is the
`measure(run)` of its module), the plan of sizes (FULL, SMOKE), the time budget and the
results (`Run`: gpu.json after every row, notes, the machine header, the shared world and
MuJoCo C pool), the device helpers (compile every shape at once, the compile-result check
`check_compiled`, planned and peak memory, timing), the operation counts and floors
(`Row.set_floor`) and the Markdown table printed last.
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib
import itertools
import json
import math
import os
import sys
import time
import traceback
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import jax
import numpy as np

from benchmarks import gpu as _package
from benchmarks._timing import machine, time_calls
from benchmarks._timing import progress as _progress
from benchmarks.gpu.baselines import keep_workers_on_cpu

SECTIONS = ("ceilings", "estimators", "closed_loop", "cnn", "cmaes", "grad", "peers")
# Sections run when --sections is not given: 1-6 fill the budget; 7 (peers) is asked for.
DEFAULT_SECTIONS = "1,2,3,4,5,6"
# Share of the budget per section; unused time rolls over to the next ones. Sections 1-6
# share all of it; peers, after them, gets what they leave, and run alone (with 1) 63%.
SHARES = {"ceilings": 0.03, "estimators": 0.17, "closed_loop": 0.30, "cnn": 0.15,
          "cmaes": 0.10, "grad": 0.25, "peers": 0.60}
# Seconds a section needs at full size to be worth starting (its compile block, at least
# one row): a section is skipped when less is left, so it cannot run past the budget.
NEEDS_S = {"ceilings": 5, "estimators": 30, "closed_loop": 60, "cnn": 60, "cmaes": 40,
           "grad": 100, "peers": 60}

# ---------------------------------------------------------------- operation counts
# Operations per unit of work, each elementwise arithmetic op, compare or select counted
# as one, divided by the float32 matmul rate (which counts an FMA as two): an optimistic
# rate, so the floor stays a floor. Derivations in benchmarks/GPU_NOTES.md.

# One ray against one box (sim.rays._box_hits + _nearest): per slab axis the direction's
# local component (3 mul + 2 add), its reciprocal (1), t1, t2 (2 mul), min/max (2) and
# the near/far accumulation (2, not on the first axis): 34 float ops for three axes. The
# ~25 compares, selects and integer ops (_safe, the hit test, the min-key) are not counted.
BOX_TEST_OPS = 34
# One ray against one capsule (_capsule_hits): the side quadratic (~40) and the two end
# spheres (~25 each), float ops only. mjolkudd has none; the random CNN tunnels have some.
CAPSULE_TEST_OPS = 100
# Per camera pixel beyond the ray tests (sim.camera): normals (~20), two LEDs' irradiance
# (~60), the 20-wave albedo texture (20 x (3-term dot + sin ~10 + 2) ~ 300), radiance and
# dust (~20), the sensor's two normal draws per channel (threefry, ~50 each: ~300).
SHADE_OPS_PER_PIXEL = 700
# Method a per pixel (jaxheading.depth, as implemented): to float (6), channel min + 15x15
# separable min filter (2 + 28) twice (60), divide by l (3), transmission and log (~13),
# closing = 15x15 max + min filters (56), K-means 10 iterations x (3 distances 6, argmin 4,
# one-hot 6, its matmul 6, counts 3 = 25) + final assign (260), mask and centroid (6).
DEPTH_OPS_PER_PIXEL = 410
# Method b per pixel (jaxheading.contour, mode paper, as first written; the floor keeps this
# count after the 2x2-block labelling, so % floor moves with the time alone): grey (7),
# histogram (1), dark (1), run starts and cummax (7), then per union-find round 8
# neighbour shifts + 8 min + select (17), the hook scatter (1), the labels copy and change
# test (2) and ~4.5 path-compression passes x (gather + compare + any = 3) ~ 14: 34 per
# round; areas, argmax, box (5).
# Rounds, measured on these synthetic frames: 4-5 at 640x480, 3-4 at 128x128 (a vmapped
# batch runs its slowest image's count).
CONTOUR_ROUNDS = {"640x480": 5, "128x128": 4}
CONTOUR_OPS_FIXED, CONTOUR_OPS_PER_ROUND = 21, 34
# Method d per beam (jaxheading.lidar, median 5): invalid-return policy (10), the 5-beam
# masked median (gather 10, count 4, select 5, sort of 5 ~ 20, picks ~12: ~51), angle wrap
# and sector masks (21), cos and sin (~40), x/y and the three sector sums (20).
LIDAR_OPS_PER_BEAM = 140
# A gradient step through the rollout with remat: forward, the recomputed forward of every
# tick, and the backward (~2 forwards): ~4 forward passes.
GRAD_PASSES = 4


def ray_ops(n_box: int, n_cap: int) -> int:
    """Float ops of one ray tested against every geom of a scene of `n_box` boxes and
    `n_cap` capsules (sim.rays.scene_size)."""
    return n_box * BOX_TEST_OPS + n_cap * CAPSULE_TEST_OPS


def tested_geoms(scene) -> tuple[int, int]:
    """(boxes, capsules) one ray is tested against after culling (sim.rays' module doc):
    its origin cell's list, or every geom in a scene small enough to cast in one pass. A
    floor: rays that see far also sweep wide lists."""
    n_box, n_cap = scene.box_pos.shape[-2], scene.cap_pos.shape[-2]
    return min(n_box, scene.cell_boxes.shape[-1]), min(n_cap, scene.cell_caps.shape[-1])


def lidar_ops_per_step(n_box: int, n_cap: int) -> float:
    """Ray-test ops per physics step of one lidar drone: a 360-beam scan every 10 steps."""
    return 360 * ray_ops(n_box, n_cap) / 10


def contour_ops_per_pixel(size: str) -> int:
    return CONTOUR_OPS_FIXED + CONTOUR_OPS_PER_ROUND * CONTOUR_ROUNDS.get(size, 5)


def cnn_forward_macs(arch) -> int:
    """Multiply-accumulates of one HeadingCNN forward pass (convs, dense, head)."""
    side, cin, macs = arch.size, 1, 0
    for width in arch.widths:
        out = side - arch.kernel + 1  # 'VALID'
        macs += out * out * arch.kernel * arch.kernel * cin * width
        side, cin = out // 2, width  # 2x2 max-pool
    flat = side * side * cin
    return macs + flat * arch.dense + arch.dense


def area_resize_flops(h: int, w: int, size_h: int, size_w: int, channels: int) -> int:
    """FLOPs of rows (size_h, h) @ image (h, w) @ cols^T (w, size_w), per channel."""
    return 2 * channels * (size_h * h * w + size_h * w * size_w)


# ---------------------------------------------------------------- plan (sizes)

@dataclasses.dataclass(frozen=True)
class Plan:
    copy_elems: int  # float32 elements of the copy ceiling
    matmul_n: int
    image_sizes: tuple  # ((W, H, batches), ...)
    lidar_batches: tuple
    base_frames: int  # distinct synthetic frames per size (x2 with their mirror images)
    base_scans: int
    input_sets: int  # rotating input sets per timing
    loop_duration: float  # s per closed-loop episode
    lidar_loop_batches: tuple
    camera_loop_batches: tuple
    camera_size: tuple  # (W, H)
    c_lidar_per_worker: int  # drones per C worker in the lidar baseline
    c_camera_per_worker: int
    c_camera_duration: float
    cv_frames_per_worker: int  # frames per OpenCV worker per baseline call
    cnn_batch: int
    cnn_size: tuple  # rendered (W, H)
    cnn_seeds: tuple
    cnn_cpu_stream_batch: int
    cma_population: int
    cma_episodes: int
    cma_generations: int  # the first compiles; the others are timed
    cma_duration: float
    c_cma_per_worker: int
    grad_batch: int
    grad_cpu_batch: int  # the CPU baseline's batch (scaled to grad_batch)
    grad_horizon: float
    min_time: float
    min_reps: int


FULL = Plan(
    copy_elems=1 << 28, matmul_n=8192,
    image_sizes=((640, 480, (1, 64, 512, 2048)), (128, 128, (1, 64, 512, 2048))),
    lidar_batches=(1, 64, 512, 2048, 16384, 65536), base_frames=16, base_scans=256,
    input_sets=3, loop_duration=2.0, lidar_loop_batches=(1024, 4096, 16384, 65536),
    camera_loop_batches=(1024, 4096), camera_size=(160, 120), c_lidar_per_worker=64,
    c_camera_per_worker=4, c_camera_duration=0.25, cv_frames_per_worker=8, cnn_batch=256,
    cnn_size=(640, 480), cnn_seeds=tuple(range(100, 116)), cnn_cpu_stream_batch=16,
    cma_population=64, cma_episodes=64, cma_generations=4, cma_duration=10.0,
    c_cma_per_worker=16, grad_batch=1024, grad_cpu_batch=16, grad_horizon=20.0,
    min_time=0.5, min_reps=5,
)

SMOKE = Plan(
    copy_elems=1 << 20, matmul_n=256,
    image_sizes=((64, 48, (1, 4)), (32, 32, (1, 4))), lidar_batches=(1, 16), base_frames=4,
    base_scans=16, input_sets=2, loop_duration=0.2, lidar_loop_batches=(4,),
    camera_loop_batches=(2,), camera_size=(40, 30), c_lidar_per_worker=2,
    c_camera_per_worker=1, c_camera_duration=0.1, cv_frames_per_worker=2, cnn_batch=4,
    cnn_size=(80, 60), cnn_seeds=(100, 101), cnn_cpu_stream_batch=2, cma_population=4,
    cma_episodes=4, cma_generations=2, cma_duration=0.5, c_cma_per_worker=2, grad_batch=2,
    grad_cpu_batch=2, grad_horizon=0.5, min_time=0.02, min_reps=2,
)


# ---------------------------------------------------------------- results

@dataclasses.dataclass
class Row:
    """One measured figure. `ratio` is a speed-up over the baseline (> 1: the device wins)."""

    section: str
    item: str
    batch: int | None
    value: float | None  # the figure, in `unit`
    unit: str  # a rate ('.../s', higher is better) or 's' (a wall time)
    median_s: float | None = None  # per call
    reps: int | None = None
    compile_s: float | None = None
    baseline: str | None = None
    baseline_value: float | None = None  # same unit as value
    ratio: float | None = None
    floor_s: float | None = None  # per call
    floor_by: str | None = None  # 'bytes' or 'ops'
    of_floor: float | None = None  # floor_s / median_s
    mem_bytes: float | None = None  # planned device bytes per `mem_unit`
    mem_unit: str | None = None
    extra: dict = dataclasses.field(default_factory=dict)

    def set_floor(self, ops: float = 0.0, rate: float | None = None, nbytes: float = 0.0,
                  bandwidth: float | None = None, more_ops: tuple = ()) -> None:
        """Floor per call: the larger of operations over their rate (`ops` at `rate`, plus
        any (ops, rate) pairs in `more_ops`) and bytes over `bandwidth`."""
        parts = [(ops, rate), *more_ops]
        t_ops = sum(n / r for n, r in parts if n and r)
        t_bytes = nbytes / bandwidth if bandwidth and nbytes else 0.0
        if t_ops or t_bytes:
            self.floor_s = max(t_ops, t_bytes)
            self.floor_by = "ops" if t_ops >= t_bytes else "bytes"
            self.extra.update(floor_ops=sum(n for n, _ in parts), floor_bytes=nbytes)
            if self.median_s:
                self.of_floor = self.floor_s / self.median_s

    def set_baseline(self, name: str, value: float | None, **extra) -> None:
        self.baseline, self.baseline_value = name, value
        self.extra.update(extra)
        if value and self.value:
            self.ratio = value / self.value if self.unit == "s" else self.value / value


class Run:
    """Budget, results file, logging and what the sections share (world, C pool)."""

    def __init__(self, args, plan: Plan):
        self.args, self.plan = args, plan
        self.t0 = time.perf_counter()
        self.budget = float(args.budget_s)
        self.out = Path(args.out)
        self.out.mkdir(parents=True, exist_ok=True)
        self.path = self.out / "gpu.json"
        self.rows: list[Row] = []
        self.notes: list[str] = []
        self.ceil = {"bandwidth": None, "f32": None, "default": None}
        self.section_wall: dict[str, float] = {}
        self.env: dict = {}
        self.status = "running"
        self._world = None
        self._c_pool = None
        self._starts = None
        self._deadline = self.t0
        self.workers = os.cpu_count() or 1
        self.compile_threads = max(1, min(8, self.workers))

    # -- time
    def elapsed(self) -> float:
        return time.perf_counter() - self.t0

    def left(self) -> float:
        return self.budget - self.elapsed()

    def start_section(self, name: str, shares_so_far: float) -> None:
        self._deadline = self.t0 + self.budget * shares_so_far

    def section_left(self) -> float:
        return min(self._deadline, self.t0 + self.budget) - time.perf_counter()

    def may_start(self, first: bool, need_s: float) -> bool:
        """Start a row expected to take `need_s`? The first row of a kind only needs the
        whole budget to have room; later ones also the section's share."""
        return self.left() > need_s and (first or self.section_left() > need_s)

    # -- output
    def log(self, msg: str) -> None:
        _progress(f"[{self.elapsed():6.1f}s] {msg}")

    def note(self, section: str, msg: str) -> None:
        self.notes.append(f"{section}: {msg}")
        self.log(f"NOTE {section}: {msg}")
        self.save()

    def add(self, row: Row) -> Row:
        self.rows.append(row)
        self.save()
        return row

    def save(self) -> None:
        data = {"status": self.status, "elapsed_s": self.elapsed(), "budget_s": self.budget,
                "environment": self.env, "plan": dataclasses.asdict(self.plan),
                "ceilings": self.ceil, "section_wall_s": self.section_wall,
                "notes": self.notes, "rows": [dataclasses.asdict(r) for r in self.rows]}
        tmp = self.path.with_suffix(".json.tmp")
        tmp.write_text(json.dumps(data, indent=1, default=_json_default) + "\n")
        os.replace(tmp, self.path)

    # -- shared resources
    def world(self):
        if self._world is None:
            from jaxheading.sim.tunnel import PRESETS
            from jaxheading.sim.world import make_world

            self._world = make_world(PRESETS["mjolkudd"])
        return self._world

    def c_pool(self):
        """benchmarks/sim.py's MuJoCo C pool (one process per core), started once."""
        if self._c_pool is None:
            import benchmarks.sim as bsim
            from jaxheading.params import default_params
            from jaxheading.sim.rollout import FlightConfig
            from jaxheading.sim.tunnel import PRESETS

            self.log(f"starting {self.workers} MuJoCo C worker processes")
            pool = bsim.CBaseline(PRESETS["mjolkudd"], self.workers, "process", 16)
            cfg = FlightConfig(method="lidar", duration=1.0)
            qpos, i0 = self.starts(1)
            pool.warm(qpos, i0, bsim.lidar_task_params(cfg, default_params("lidar")),
                      float(cfg.vx), float(cfg.altitude))
            self._c_pool = pool
        return self._c_pool

    def starts(self, n: int):
        """Start states (qpos (n, 7), centreline index (n,)) for C baseline drones, drawn
        as `fly` draws them (benchmarks.sim.start_poses_np; every FlightConfig here has
        the default start distribution), computed once for the largest n asked."""
        if self._starts is None or len(self._starts[0]) < n:
            import benchmarks.sim as bsim
            from jaxheading.sim.rollout import FlightConfig

            self._starts = bsim.start_poses_np(self.world(), FlightConfig(method="lidar"),
                                               bsim.make_keys(7, max(n, 1024)))
        return self._starts[0][:n], self._starts[1][:n]

    def close(self) -> None:
        if self._c_pool is not None:
            self._c_pool.close()
            self._c_pool = None


def _json_default(x):
    if isinstance(x, (np.floating, np.integer)):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    return str(x)


# ---------------------------------------------------------------- device helpers

def compile_all(run: Run, jobs: dict) -> dict:
    """{name: (compiled, seconds) or Exception} of {name: () -> jax Lowered}.

    Tracing and lowering run here, one after the other (they hold the GIL); the XLA
    compiles then run together in `run.compile_threads` threads. Seconds = lower + compile
    wall time of that shape, the compile while the others compiled beside it.
    """
    lowered, out = {}, {}
    for name, lower in jobs.items():
        t0 = time.perf_counter()
        try:
            lowered[name] = (lower(), time.perf_counter() - t0)
        except Exception as err:  # a shape that cannot even be traced
            out[name] = err

    def one(item):
        name, (low, lower_s) = item
        t0 = time.perf_counter()
        try:
            return name, (low.compile(), lower_s + time.perf_counter() - t0)
        except Exception as err:
            return name, err

    if lowered:
        run.log(f"compiling {len(lowered)} shapes in {run.compile_threads} threads")
        t0 = time.perf_counter()
        with ThreadPoolExecutor(run.compile_threads) as pool:
            out.update(pool.map(one, lowered.items()))
        run.log(f"compiled in {time.perf_counter() - t0:.1f} s")
    return out


def planned_bytes(compiled) -> int | None:
    """Device bytes XLA assigned to one call: arguments + outputs + temporaries - aliased."""
    try:
        m = compiled.memory_analysis()
    except Exception:
        return None
    if m is None:
        return None
    return int(m.argument_size_in_bytes + m.output_size_in_bytes + m.temp_size_in_bytes
               - m.alias_size_in_bytes)


def memory_stats() -> dict:
    try:
        return jax.devices()[0].memory_stats() or {}
    except Exception:
        return {}


def check_compiled(run, section: str, what: str, result):
    """(executable, compile s, planned bytes) from a `compile_all` result, or None after
    noting why not (the compile failed, or the program does not fit the free device
    memory)."""
    if isinstance(result, Exception):
        run.note(section, f"{what}: compile failed: {result!r}"[:400])
        return None
    exe, compile_s = result
    ok, need, free = fits(exe)
    if not ok:
        run.note(section, f"{what}: needs {need / 1e9:.1f} GB, {free / 1e9:.1f} GB free; "
                          "larger batches skipped")
        return None
    return exe, compile_s, need


def fits(compiled, margin: float = 0.9) -> tuple[bool, int | None, int | None]:
    """(fits, planned bytes, free bytes): planned <= margin * (limit - in use) if known."""
    need = planned_bytes(compiled)
    stats = memory_stats()
    if need is None or "bytes_limit" not in stats:
        return True, need, None
    free = int(stats["bytes_limit"] - stats.get("bytes_in_use", 0))
    return need <= margin * free, need, free


def peak_in_use() -> int | None:
    return memory_stats().get("peak_bytes_in_use")


def is_oom(err: BaseException) -> bool:
    text = f"{type(err).__name__} {err}"
    return "RESOURCE_EXHAUSTED" in text or "out of memory" in text.lower()


def time_device(run: Run, fn, arg_sets: list, min_reps: int | None = None):
    """(timing, warm-up output): one untimed call, then calls cycling through `arg_sets`.

    Long calls (> 1 s warm) get 3 timed calls, not min-reps, to fit the budget.
    """
    t0 = time.perf_counter()
    out = jax.block_until_ready(fn(*arg_sets[0]))
    warm = time.perf_counter() - t0
    reps = min_reps or run.plan.min_reps
    min_time = run.plan.min_time
    if warm > 1.0:
        reps, min_time = min(reps, 3), 0.0
    cycle = itertools.cycle(arg_sets)
    timing = time_calls(lambda: jax.block_until_ready(fn(*next(cycle))), min_time, reps)
    timing["warm_s"] = warm
    return timing, out


def time_queued(fn, arg_sets: list, calls: int, reps: int) -> float:
    """Median seconds per call of `calls` calls queued back to back, then one sync."""
    for args in arg_sets:  # warm-up (and compile), untimed
        jax.block_until_ready(fn(*args))
    times = []
    for _ in range(reps):
        t0 = time.perf_counter()
        out = None
        for i in range(calls):
            out = fn(*arg_sets[i % len(arg_sets)])
        jax.block_until_ready(out)
        times.append((time.perf_counter() - t0) / calls)
    return float(np.median(times))


def fitting_batch(need: int, batch: int, free: int) -> int:
    """The largest power of two below `batch` whose share of `need` (bytes planned at
    `batch`, ~linear in it) fits in 90% of `free`; at least 1."""
    smaller = max(1, batch // 2)
    while smaller > 1 and need * smaller / batch > 0.9 * free:
        smaller //= 2
    return smaller


def on_cpu(fn):
    """fn() with the host CPU as JAX's default device: a CPU baseline traced in this
    process keeps the arrays it makes while tracing on the host."""
    with jax.default_device(jax.devices("cpu")[0]):
        return fn()


# ---------------------------------------------------------------- report

def _num(x, digits: int = 3) -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "—"
    ax = abs(x)
    for scale, suffix in ((1e9, "G"), (1e6, "M"), (1e3, "k")):
        if ax >= scale:
            return f"{x / scale:.{digits}g}{suffix}"
    return f"{x:.{digits}g}"


def _bytes(x) -> str:
    if not x:
        return "—"
    for scale, suffix in ((2**30, "GiB"), (2**20, "MiB"), (2**10, "KiB")):
        if x >= scale:
            return f"{x / scale:.3g} {suffix}"
    return f"{x:.0f} B"


def print_report(run: Run) -> None:
    env = run.env
    print("# jaxheading on one GPU: benchmarks/gpu.py")
    print()
    print(f"- date (UTC): {env.get('date_utc')}; device: {env.get('jax_device_kind')} "
          f"({', '.join(env.get('jax_devices', []))}); host: {env.get('cpu_model')} x"
          f"{env.get('cpu_count')}; jax {env.get('jax')}")
    print(f"- wall {run.elapsed():.0f} s of a {run.budget:.0f} s budget; results "
          f"{run.path}; {'smoke sizes' if run.plan is SMOKE else 'full sizes'}")
    for note in run.notes:
        print(f"- note: {note}")
    print()
    print("| # | measurement | batch | figure | baseline | x base | floor | % floor "
          "| compile s | mem/unit |")
    print("|---|---|---:|---:|---|---:|---:|---:|---:|---:|")
    for r in run.rows:
        num = SECTIONS.index(r.section) + 1
        unit = r.unit.replace("drone-steps/s", "steps/s")
        fig = f"{_num(r.value)} {unit}"
        base = f"{_num(r.baseline_value)} {r.baseline}" if r.baseline else "—"
        floor = "—" if r.floor_s is None else f"{_num(r.floor_s)} s ({r.floor_by})"
        of = "—" if r.of_floor is None else f"{100 * r.of_floor:.2g}%"
        mem = f"{_bytes(r.mem_bytes)}/{r.mem_unit}" if r.mem_bytes else "—"
        print(f"| {num} | {r.item} | {r.batch or '—'} | {fig} | {base} | {_num(r.ratio)} | "
              f"{floor} | {of} | {_num(r.compile_s)} | {mem} |")
    print()


# ---------------------------------------------------------------- main

def parse_args(argv=None):
    p = argparse.ArgumentParser(prog=f"python -m {_package.__name__}",
                                description=_package.__doc__.split("\n")[0])
    p.add_argument("--smoke", action="store_true",
                   help="every section at tiny sizes (a CPU check of the script)")
    p.add_argument("--out", default=os.environ.get("OUT") or "/tmp/jaxheading-gpu",
                   help="folder of gpu.json (default $OUT, else %(default)s)")
    p.add_argument("--budget-s", type=float, default=540.0,
                   help="wall-clock budget; later sections are skipped past it")
    p.add_argument("--sections", default=DEFAULT_SECTIONS,
                   help="comma-separated section numbers to run (1 is always run first: "
                        "the floors need its ceilings; default %(default)s)")
    args = p.parse_args(argv)
    wanted = {int(s) for s in args.sections.split(",") if s.strip()}
    if not wanted <= set(range(1, len(SECTIONS) + 1)):
        p.error(f"--sections takes numbers 1-{len(SECTIONS)}")
    args.sections = [SECTIONS[i - 1] for i in sorted(wanted | {1})]
    return args


def section_runner(name: str):
    """The `measure(run)` of section `name`'s module, benchmarks/gpu/<name>.py (imported
    when its section starts, so an import error is that section's failure note)."""
    return importlib.import_module(f"{_package.__name__}.{name}").measure


def main(argv=None) -> int:
    args = parse_args(argv)
    keep_workers_on_cpu()
    run = Run(args, SMOKE if args.smoke else FULL)
    run.env = {**machine(), "argv": sys.argv[1:], "device_memory": memory_stats(),
               **{k.lower(): os.environ.get(k) for k in ("XLA_PYTHON_CLIENT_PREALLOCATE",
                                                         "XLA_PYTHON_CLIENT_MEM_FRACTION")}}
    run.log(f"jax {jax.__version__} on {run.env['jax_device_kind']}; {run.workers} host cores; "
            f"budget {run.budget:.0f} s; out {run.out}")
    run.save()
    share = 0.0
    try:
        for name in args.sections:
            share += SHARES[name]
            need = NEEDS_S[name] * (0.5 if args.smoke else 1.0)
            if run.left() < need:
                run.note(name, f"skipped: needs ~{need:.0f} s, {run.left():.0f} s left")
                continue
            run.start_section(name, share)
            run.log(f"== section {SECTIONS.index(name) + 1}: {name} "
                    f"(until {run._deadline - run.t0:.0f} s)")
            t0 = time.perf_counter()
            try:
                section_runner(name)(run)
            except Exception as err:
                tb = traceback.format_exc(limit=4)
                run.note(name, f"failed: {type(err).__name__}: {err}"[:500])
                _progress(tb)
            run.section_wall[name] = time.perf_counter() - t0
            run.save()
    finally:
        run.close()
        run.status = "done"
        run.save()
    print_report(run)
    return 0
