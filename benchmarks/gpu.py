"""Everything the GPU is for, measured in one call of at most 10 minutes, each figure against
a CPU baseline measured in the same run on the same machine and against a floor.

    python -m benchmarks.gpu                     # full sizes (one H100, 16 host cores)
    python -m benchmarks.gpu --smoke             # every section at tiny sizes (CPU, minutes)
    python -m benchmarks.gpu --out DIR --budget-s 540 --sections 1,2,3,4,5,6

Sections (numbers for --sections):

  1 ceilings     device-to-device copy (y = x + 1 on a 1 GiB float32 array: bytes read +
                 written) and an 8192^3 float32 matmul at precision HIGHEST (no TF32) and at
                 the default precision; GB/s and TFLOP/s. The floors below divide by these.
  2 estimators   methods a (depth_heading), b (contour_heading, mode 'paper': what OpenCV
                 computes) at 640x480 and 128x128, d (lidar_heading, 360 beams, 5-beam
                 median as in the sim) over batch sizes; images/s (scans/s) of the jitted
                 estimator returning its full result (maps included), as
                 benchmarks/estimators.py times it; batch 1 is one unbatched frame. Inputs:
                 synthetic tunnel frames (benchmarks.estimators.tunnel_frames) and their
                 mirror images, drawn at random per batch. Baseline: the OpenCV pipelines
                 of benchmarks/estimators.py (d: benchmarks/sim.py's NumPy vector sum) on
                 every host core, one process per core, cv2.setNumThreads(1); agreement of
                 the two on the same frames is recorded.
  3 closed loop  drone-steps/s of `sim.rollout.fly` on mjolkudd (2 s episodes): lidar at
                 1024..65536 drones (the 65,536 row is also the check that a sweep chunk of
                 that size runs), depth and contour with the 160x120 camera. Baseline: MuJoCo
                 C on every core: benchmarks/sim.py's CBaseline for lidar (mj_step +
                 mj_multiRay at 10 Hz), and here a camera loop (mj_multiRay per pixel at
                 20 Hz, an inverse-square shading, the method's OpenCV pipeline).
  4 cnn          CNN training images/s: `train.cnn_train.make_step` in stream mode (frames
                 rendered on the device at 640x480 from `train.cnn_data.tunnel_set`) and
                 the train step alone on a fixed batch; paper architecture, batch 256 (halved
                 until it fits). Baseline: the same steps on the host CPU (JAX CPU backend).
  5 cmaes        wall time of one CMA-ES generation of 64 x 64 = 4096 episodes of 10 s
                 (lidar, mjolkudd) through `train.cmaes.run_cmaes` (its BatchRunner is the
                 generation's code path); generations after the first, which compiles.
                 Baseline: MuJoCo C on every core, measured on a slice and scaled.
  6 grad         one gradient step of `train.grad` (value_and_grad of the smooth cost
                 through the rollout, remat per tick) over 1024 drones, 20 s horizon: wall
                 time and device memory; halved until it fits. Baseline: the same step on
                 the host CPU (JAX CPU backend) at 16 drones, scaled linearly.

How it fits ten minutes: compile times dominate (tens of seconds per rollout shape on a
GPU), so each section traces its shapes in the main thread and then compiles them all at
once in a thread pool (XLA compiles without the GIL), before any timing; compile seconds
are reported per shape, as wall time while the section's other shapes compiled beside it.
CPU baselines run after their section's device rows, when no compile is running. A time
budget (--budget-s) gives each section a share; rows that would start past it, and
sections that would start past the budget, are skipped with a note. Results go to
OUT/gpu.json (OUT: --out, else $OUT) after every row; the table is printed last.

Timing: every figure is the median of repeated calls (time_calls: >= min-time seconds and
>= min-reps calls), after compilation and one untimed warm-up call; each call ends in
jax.block_until_ready, so the host clock brackets finished device work. Inputs rotate
over several sets (different frames, keys) so repeated calls do not sit in the L2 cache.
The ceilings queue several calls before synchronising, so launch gaps do not count.

Memory: XLA_PYTHON_CLIENT_PREALLOCATE=false is set before JAX loads, so the allocator
takes memory as used and `memory_stats()['peak_bytes_in_use']` means something (and
XLA_PYTHON_CLIENT_MEM_FRACTION=0.90, so it may grow to 90% of the card, not 75%). That peak
cannot be reset, so per-unit memory comes from each compiled executable's own buffer
assignment (`memory_analysis()`: arguments + outputs + temporaries - aliased), divided by
the batch; the process peak after each row is recorded beside it (monotone: only a row
that raises it says anything). The same figure decides before running whether a shape fits.

Floors (the op and byte counts are documented where they are defined, and in
benchmarks/GPU_NOTES.md): bytes each input once over the copy bandwidth; operations over
the float32 (HIGHEST) matmul rate (the CNN's matmuls over the default-precision rate). The
larger of the two is the floor; "% of floor" = floor time / measured time.
"""

from __future__ import annotations

import os

if __name__ == "__mp_main__":  # a spawned CPU-baseline worker: keep JAX off the GPU
    os.environ["JAX_PLATFORMS"] = "cpu"
# Before JAX loads: allocate device memory as used, so peak_bytes_in_use is the real peak,
# and let the allocator grow to 90% of the card (default 75%) for the memory rows.
os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")
os.environ.setdefault("XLA_PYTHON_CLIENT_MEM_FRACTION", "0.90")

import argparse  # noqa: E402
import dataclasses  # noqa: E402
import itertools  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import multiprocessing  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
import traceback  # noqa: E402
from concurrent.futures import ProcessPoolExecutor, ThreadPoolExecutor  # noqa: E402
from pathlib import Path  # noqa: E402

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from benchmarks._timing import machine, time_calls  # noqa: E402
from benchmarks._timing import progress as _progress  # noqa: E402

SECTIONS = ("ceilings", "estimators", "closed_loop", "cnn", "cmaes", "grad")
# Share of the budget per section; unused time rolls over to the next ones.
SHARES = {"ceilings": 0.03, "estimators": 0.17, "closed_loop": 0.30, "cnn": 0.15,
          "cmaes": 0.10, "grad": 0.25}
# Seconds a section needs at full size to be worth starting (its compile block, at least
# one row): a section is skipped when less is left, so it cannot run past the budget.
NEEDS_S = {"ceilings": 5, "estimators": 30, "closed_loop": 60, "cnn": 60, "cmaes": 40,
           "grad": 100}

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
            from jaxheading.sim.rollout import FlightConfig
            from jaxheading.sim.tunnel import PRESETS

            import benchmarks.sim as bsim
            from jaxheading.params import default_params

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
            from jaxheading.sim.rollout import FlightConfig

            import benchmarks.sim as bsim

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


def _usable(run, section: str, what: str, result):
    """(executable, compile s, planned bytes) from a `compile_all` result, or None after
    noting why not
    (the compile failed, or the program does not fit the free device memory)."""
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


def spawn_pool(workers: int, initializer, initargs) -> ProcessPoolExecutor:
    """Worker processes, spawned (forking a process that runs JAX is unsafe)."""
    return ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn"),
                               initializer=initializer, initargs=initargs)


# ---------------------------------------------------------------- 1. ceilings

def section_ceilings(run: Run) -> None:
    p = run.plan
    keys = jax.random.split(jax.random.key(0), 6)
    n = p.copy_elems
    xs = [jax.random.normal(k, (n,), jnp.float32) for k in keys[:2]]
    copy = jax.jit(lambda x: x + 1.0)
    sample = np.asarray(copy(xs[0])[:4096])
    if not np.allclose(sample, np.asarray(xs[0][:4096]) + 1.0):
        raise AssertionError("copy kernel gives wrong values")
    sec = time_queued(copy, [(x,) for x in xs], calls=8, reps=5)
    nbytes = 2 * 4 * n
    run.ceil["bandwidth"] = nbytes / sec
    run.add(Row("ceilings", f"copy y = x + 1, float32, {4 * n / 2**30:.3g} GiB", None,
                nbytes / sec / 1e9, "GB/s", median_s=sec, reps=5,
                extra={"bytes_read_plus_written": nbytes}))
    del xs

    m = p.matmul_n
    mats = [jax.random.normal(k, (m, m), jnp.float32) for k in keys[2:6]]
    pairs = [(mats[0], mats[1]), (mats[2], mats[3])]
    ref = np.asarray(mats[0][:32], np.float64) @ np.asarray(mats[1], np.float64)
    for name, precision in (("f32", jax.lax.Precision.HIGHEST), ("default", None)):
        mm = jax.jit(lambda a, b, pr=precision: jnp.matmul(a, b, precision=pr))
        err = float(np.linalg.norm(np.asarray(mm(*pairs[0])[:32], np.float64) - ref)
                    / np.linalg.norm(ref))
        calls = 4 if m >= 4096 and name == "f32" else 10
        sec = time_queued(mm, pairs, calls=calls, reps=5)
        flops = 2.0 * m**3
        run.ceil[name] = flops / sec
        label = "HIGHEST (no TF32)" if name == "f32" else "default precision"
        run.add(Row("ceilings", f"matmul {m}^3 float32, {label}", None, flops / sec / 1e12,
                    "TFLOP/s", median_s=sec, reps=5,
                    extra={"rel_err_vs_float64": err, "flops": flops}))
        run.log(f"matmul {name}: {flops / sec / 1e12:.1f} TFLOP/s, rel err {err:.1e}")


# ---------------------------------------------------------------- 2. estimators

_WORKER: dict = {}  # per worker process: frames, scans and the baseline functions


def _cv_init(frames: dict, scans, lidar: dict) -> None:
    import cv2

    cv2.setNumThreads(1)
    from benchmarks.estimators import cv_contour, make_cv_depth
    from benchmarks.sim import sector_masks

    n = scans.shape[1]
    angles = -np.pi + 2 * np.pi * np.arange(n) / n
    _WORKER.update(frames=frames, scans=scans, lidar=lidar, cos=np.cos(angles),
                   sin=np.sin(angles), fns={"a": make_cv_depth("fixed"), "b": cv_contour},
                   member=sector_masks(angles, lidar["centre"], lidar["left"],
                                       lidar["right"]))


def _cv_task(task) -> list:
    """(method, size, codes): each code indexes the worker's frames (or scans)."""
    method, size, codes = task
    if method == "d":
        from benchmarks.sim import lidar_heading_np

        w = _WORKER
        return lidar_heading_np(w["scans"][codes], w["cos"], w["sin"], w["member"],
                                w["lidar"]).tolist()
    frames, fn = _WORKER["frames"][size], _WORKER["fns"][method]
    return [fn(frames[c]) for c in codes]


def _cv_ready(_) -> int:
    return os.getpid()


def _base_scans(n: int, seed: int) -> np.ndarray:
    """(n, 360) float32 synthetic scans, random yaw and offset; +inf = no return."""
    from jaxheading.synthetic import tunnel_scan

    rng = np.random.default_rng(seed)
    return np.stack([tunnel_scan(360, yaw=rng.uniform(-0.35, 0.35), offset=rng.uniform(-1, 1),
                                 noise=0.01, seed=int(rng.integers(1 << 30)))[0]
                     for _ in range(n)]).astype(np.float32)


def section_estimators(run: Run) -> None:
    import jaxheading
    from benchmarks.estimators import JAX_FNS, tunnel_frames
    from jaxheading import LidarParams
    from jaxheading import rate as _rate

    p = run.plan
    rng = np.random.default_rng(0)
    run.log("synthetic frames and scans")
    frames = {}  # size -> (2K, H, W, 3): K frames and their mirror images
    for w, h, _ in p.image_sizes:
        base = tunnel_frames(p.base_frames, h, w, seed=1)
        frames[f"{w}x{h}"] = np.ascontiguousarray(np.concatenate([base, base[:, :, ::-1]]))
    scans = _base_scans(p.base_scans, seed=2)
    lidar_params = LidarParams(median_window=5)
    angles = jnp.asarray(-np.pi + 2 * np.pi * np.arange(360) / 360, jnp.float32)
    lidar_fn = jax.jit(lambda r: jaxheading.lidar_heading(lidar_params, r, angles))
    fns = {"a": JAX_FNS["a"], "b": JAX_FNS["b"], "d": lidar_fn}
    names = {"a": "a (depth)", "b": "b (contour, paper)", "d": "d (lidar, 360 beams)"}

    cases = []  # (method, size, shape of one input, batch)
    for w, h, batches in p.image_sizes:
        for method in ("a", "b"):
            cases += [(method, f"{w}x{h}", (h, w, 3), b) for b in batches]
    cases += [("d", "360", (360,), b) for b in p.lidar_batches]

    def shape_of(case):
        _, _, one, b = case
        return one if b == 1 else (b, *one)

    dtype = {"a": jnp.uint8, "b": jnp.uint8, "d": jnp.float32}
    compiled = compile_all(run, {c: (lambda c=c: fns[c[0]].lower(
        jax.ShapeDtypeStruct(shape_of(c), dtype[c[0]]))) for c in cases})

    rows, agree_inputs, stopped = {}, {}, set()
    for case in cases:
        method, size, one, batch = case
        label = f"{names[method]} {size if method != 'd' else ''}".strip()
        if (method, size) in stopped:
            continue
        usable = _usable(run, "estimators", f"{label} batch {batch}", compiled[case])
        if usable is None:
            stopped.add((method, size))
            continue
        exe, compile_s, need = usable
        first = not any(c[:2] == (method, size) for c in rows)
        if not run.may_start(first, 5):
            run.note("estimators", f"{label} batch {batch} and larger skipped: time")
            stopped.add((method, size))
            continue
        pool = scans if method == "d" else frames[size]
        codes = [rng.integers(0, len(pool), batch) for _ in range(p.input_sets)]
        sets = [(jax.device_put(pool[c[0]] if batch == 1 else pool[c]),) for c in codes]
        run.log(f"{label} batch {batch}")
        try:
            timing, out = time_device(run, exe, sets)
        except Exception as err:
            run.note("estimators", f"{label} batch {batch}: {'OOM' if is_oom(err) else 'failed'}"
                                   f" ({type(err).__name__}); larger batches skipped")
            stopped.add((method, size))
            continue
        finally:
            del sets
        per_s = batch / timing["median_s"]
        unit = "scans/s" if method == "d" else "images/s"
        row = Row("estimators", label, batch, per_s, unit, median_s=timing["median_s"],
                  reps=timing["reps"], compile_s=compile_s, mem_bytes=(need or 0) / batch or None,
                  mem_unit="scan" if method == "d" else "image",
                  extra={"peak_in_use": peak_in_use(), "warm_s": timing["warm_s"]})
        if method == "d":
            row.set_floor(batch * 360 * LIDAR_OPS_PER_BEAM, run.ceil["f32"], batch * 360 * 4,
                          run.ceil["bandwidth"])
        else:
            h, w = one[0], one[1]
            ops = DEPTH_OPS_PER_PIXEL if method == "a" else contour_ops_per_pixel(size)
            row.set_floor(batch * h * w * ops, run.ceil["f32"], batch * h * w * 3,
                          run.ceil["bandwidth"])
        rows[case] = run.add(row)
        vals = np.asarray(out.yaw_rate if method == "d" else out.sx, np.float64).reshape(-1)
        if not np.all(np.isfinite(vals)):
            run.note("estimators", f"{label} batch {batch}: non-finite outputs")
        if (method, size) not in agree_inputs or batch <= 64:
            agree_inputs[(method, size)] = (codes[0][:64], vals[:64])

    # ---- baseline: one process per host core, each with a copy of the frames and scans
    if run.left() < 10:
        run.note("estimators", "CPU baseline skipped: budget")
        return
    lid = {"range_max": float(lidar_params.range_max), "median_window": 5,
           "theta_geom": float(lidar_params.theta_geom),
           "max_yaw_rate": float(lidar_params.max_yaw_rate), "centre": _rate.CENTRE_SECTOR,
           "left": _rate.LEFT_SECTOR, "right": _rate.RIGHT_SECTOR}
    nw = run.workers
    run.log(f"OpenCV / NumPy baseline on {nw} processes")
    with spawn_pool(nw, _cv_init, (frames, scans, lid)) as pool:
        list(pool.map(_cv_ready, range(4 * nw)))  # start every worker, untimed

        def call(method, size, codes):
            chunks = [c for c in np.array_split(np.asarray(codes), nw) if len(c)]
            return list(itertools.chain.from_iterable(
                pool.map(_cv_task, [(method, size, c) for c in chunks])))

        for (method, size), (codes, jax_vals) in agree_inputs.items():
            per_call = p.cv_frames_per_worker * nw * (512 if method == "d" else 1)
            pool_size = len(scans) if method == "d" else len(frames[size])
            bench_codes = rng.integers(0, pool_size, per_call)
            call(method, size, bench_codes)  # warm-up, untimed
            timing = time_calls(lambda m=method, s=size, c=bench_codes: call(m, s, c),
                                1.0 if run.plan is FULL else p.min_time, 3)
            rate = per_call / timing["median_s"]
            base = np.asarray(call(method, size, codes), np.float64)
            diff = np.abs(base - jax_vals[:len(base)])
            if method == "d":
                agree = {"n": int(diff.size), "max_abs_rate_diff": float(diff.max())}
                name = f"NumPy vector sum x{nw} proc"
            else:
                agree = {"n": int(diff.size), "within_1px": int((diff <= 1.0).sum()),
                         "max_abs_dx": float(diff.max())}
                name = ("OpenCV DCP+close+kmeans" if method == "a" else
                        "OpenCV Otsu+findContours") + f" x{nw} proc"
            run.log(f"baseline {method} {size}: {rate:,.0f}/s; agreement {agree}")
            for case, row in rows.items():
                if case[:2] == (method, size):
                    row.set_baseline(name, rate, baseline_reps=timing["reps"],
                                     baseline_frames_per_call=per_call, agreement=agree)
    run.save()


# ---------------------------------------------------------------- 3. closed loop

class CameraCWorker:
    """The camera closed loop in MuJoCo C for one worker's slice of drones.

    Per physics step: benchmarks/sim.py's floor lookup, NumPy controller and mj_step per
    drone; every `steps_per_frame` steps (20 Hz) per drone one mj_multiRay of W x H rays
    from the camera pose (sim.camera.pixel_rays' directions, the tunnel's geom group, the
    MAV excluded), a plain inverse-square shading of the ranges into a uint8 frame (no
    texture, LED cone or sensor noise: less work than the MJX renderer does), the method's
    OpenCV pipeline (benchmarks/estimators.py) and the paper's centroid -> yaw-rate map.
    """

    def __init__(self, spec, width: int, height: int, fov: float):
        from benchmarks.estimators import cv_contour, make_cv_depth
        from benchmarks.sim import CWorker

        self.base = CWorker(spec)
        self.width, self.height = width, height
        f = (width / 2) / math.tan(fov / 2)
        uu, vv = np.meshgrid(np.arange(width) + 0.5 - width / 2,
                             np.arange(height) + 0.5 - height / 2)
        rays = np.stack([np.full_like(uu, f), -uu, -vv], -1).reshape(-1, 3)
        self.rays = rays / np.linalg.norm(rays, axis=-1, keepdims=True)
        self.estimators = {"depth": make_cv_depth("fixed"), "contour": cv_contour}

    def _frame(self, dist) -> np.ndarray:
        hit = dist >= 0
        d = np.where(hit, dist, 1.0)
        level = np.where(hit, 0.75 * (1.5 / np.maximum(d, 0.05)) ** 2 * np.exp(-0.05 * d), 0.0)
        grey = np.round(255 * np.clip(level + 0.001, 0, 1) ** (1 / 2.2)).astype(np.uint8)
        return np.repeat(grey.reshape(self.height, self.width, 1), 3, axis=-1)

    def run(self, task: dict) -> np.ndarray:
        import mujoco
        from jaxheading.sim.world import CAMERA_OFFSET

        from benchmarks.sim import control_np, quat_to_mat_np

        w = self.base
        m, qpos0 = w.model, task["qpos"]
        b, n = len(qpos0), len(self.rays)
        datas, q, v = w.start(qpos0)
        index = np.asarray(task["i0"], np.int64).copy()
        yaw_rate = np.zeros(b)
        estimate = self.estimators[task["method"]]
        offset = np.asarray(CAMERA_OFFSET)
        geomid, dist = np.empty(n, np.int32), np.empty(n)
        for k in range(task["n_steps"]):
            if k % task["steps_per_frame"] == 0:
                rot = quat_to_mat_np(q[:, 3:7])
                origin = q[:, :3] + rot @ offset
                for i, d in enumerate(datas):
                    dirs = self.rays @ rot[i].T
                    mujoco.mj_multiRay(m, d, origin[i], dirs.reshape(-1), w.geomgroup, 1,
                                       w.mav_body, geomid, dist, None, n, mujoco.mjMAXVAL)
                    sx = estimate(self._frame(dist))
                    yaw_rate[i] = np.clip(-(sx / self.width - 0.5) / task["beta"],
                                          -task["max_yaw_rate"], task["max_yaw_rate"])
            index, floor = w._locate_floor(q[:, :3], index)
            u = control_np(w.gains, q, v, floor, task["vx"], 0.0, task["altitude"], yaw_rate)
            for i, d in enumerate(datas):
                d.ctrl[:] = u[i]
                mujoco.mj_step(m, d)
                q[i], v[i] = d.qpos[:7], d.qvel[:6]
        return q.copy()


def _cam_init(spec, width, height, fov) -> None:
    import cv2

    cv2.setNumThreads(1)
    _WORKER["camera"] = CameraCWorker(spec, width, height, fov)


def _cam_task(task: dict) -> np.ndarray:
    return _WORKER["camera"].run(task)


def section_closed_loop(run: Run) -> None:
    from jaxheading.sim.camera import CameraParams
    from jaxheading.sim.rays import scene_size
    from jaxheading.sim.rollout import FlightConfig, fly
    from jaxheading.sim.tunnel import PRESETS

    import benchmarks.sim as bsim
    from jaxheading.params import default_params

    p = run.plan
    world = run.world()
    n_box, n_cap = scene_size(world)
    test_ops = n_box * BOX_TEST_OPS + n_cap * CAPSULE_TEST_OPS  # one ray, all geoms
    camera = CameraParams(width=p.camera_size[0], height=p.camera_size[1])
    configs = {"lidar": FlightConfig(method="lidar", duration=p.loop_duration)}
    for method in ("depth", "contour"):
        configs[method] = FlightConfig(method=method, duration=p.loop_duration, camera=camera)
    hz = {"lidar": 10.0, "depth": 20.0, "contour": 20.0}
    steps = {m: bsim.episode_steps(p.loop_duration, hz[m]) for m in configs}
    # Ops per drone-step: a 360-beam scan every 10 steps, a W x H frame every 5 steps.
    pixels = camera.width * camera.height
    ops_per_step = {"lidar": 360 * test_ops / 10,
                    "depth": pixels * (test_ops + SHADE_OPS_PER_PIXEL + DEPTH_OPS_PER_PIXEL) / 5,
                    "contour": pixels * (test_ops + SHADE_OPS_PER_PIXEL
                                         + contour_ops_per_pixel("128x128")) / 5}
    cases = [("lidar", b) for b in p.lidar_loop_batches]
    cases += [(m, b) for b in p.camera_loop_batches for m in ("depth", "contour")]
    key_spec = lambda b: jax.eval_shape(lambda: jax.random.split(jax.random.key(0), b))
    jobs = {(m, b): (lambda m=m, b=b: jax.jit(
        lambda k: fly(world, configs[m], default_params(m), k)).lower(key_spec(b)))
        for m, b in cases}
    compiled = compile_all(run, jobs)

    rows, stopped = {}, set()
    for method, batch in cases:
        size = f"{camera.width}x{camera.height}"
        label = "lidar loop" if method == "lidar" else f"{method} loop {size}"
        if method in stopped:
            continue
        usable = _usable(run, "closed_loop", f"{label} batch {batch}",
                         compiled[(method, batch)])
        if usable is None:
            stopped.add(method)
            continue
        exe, compile_s, need = usable
        if not run.may_start(not any(m == method for m, _ in rows), 10):
            run.note("closed_loop", f"{label} batch {batch} and larger skipped: time")
            stopped.add(method)
            continue
        sets = [(bsim.make_keys(seed, batch),) for seed in range(p.input_sets)]
        peak_before = peak_in_use()
        run.log(f"{label} batch {batch}")
        try:
            timing, out = time_device(run, exe, sets, min_reps=3)
        except Exception as err:
            run.note("closed_loop", f"{label} batch {batch}: "
                                    f"{'OOM' if is_oom(err) else 'failed'}: {err!r}"[:400])
            stopped.add(method)
            continue
        metrics = out[0]
        n = batch * steps[method]
        peak = peak_in_use()
        row = Row("closed_loop", label, batch, n / timing["median_s"], "drone-steps/s",
                  median_s=timing["median_s"], reps=timing["reps"], compile_s=compile_s,
                  mem_bytes=(need or 0) / batch or None, mem_unit="drone",
                  extra={"steps_per_drone": steps[method], "episode_s": p.loop_duration,
                         "peak_in_use_before": peak_before, "peak_in_use_after": peak,
                         "mean_progress_m": float(np.mean(np.asarray(metrics.progress))),
                         "crashed": float(np.mean(np.asarray(metrics.crashed))),
                         "warm_s": timing["warm_s"], "ops_per_drone_step": ops_per_step[method]})
        row.set_floor(n * ops_per_step[method], run.ceil["f32"])
        rows[(method, batch)] = run.add(row)
        if not np.all(np.isfinite(np.asarray(metrics.progress))):
            run.note("closed_loop", f"{label} batch {batch}: non-finite progress")
        if method == "lidar" and batch >= 65536:
            run.log(f"a {batch}-drone lidar chunk ran: mean progress "
                    f"{row.extra['mean_progress_m']:.2f} m")

    # ---- baselines: MuJoCo C on every core
    if run.left() < 15:
        run.note("closed_loop", "C baselines skipped: budget")
        return
    nw = run.workers
    gains = default_params("lidar")
    cfg = configs["lidar"]
    cb = run.c_pool()
    drones = nw * p.c_lidar_per_worker
    qpos, i0 = run.starts(drones)
    run.log(f"C lidar loop, {drones} drones")
    timing, _ = bsim.bench_c(cb, qpos, i0, steps["lidar"], bsim.lidar_task_params(cfg, gains),
                             cfg, 0, p.min_time, 3)
    c_rate = drones * steps["lidar"] / timing["median_s"]
    for (m, _), row in rows.items():
        if m == "lidar":
            row.set_baseline(f"MuJoCo C x{nw} proc", c_rate, baseline_drones=drones,
                             baseline_reps=timing["reps"])
    run.save()

    if not any(m != "lidar" for m, _ in rows) or run.left() < 15:
        return
    drones = nw * p.c_camera_per_worker
    cam_steps = bsim.episode_steps(p.c_camera_duration, 20.0)
    run.log(f"C camera loops, {drones} drones, {cam_steps} steps")
    with spawn_pool(nw, _cam_init, (PRESETS["mjolkudd"], camera.width, camera.height,
                                    camera.fov)) as pool:
        list(pool.map(_cv_ready, range(4 * nw)))
        for method in ("depth", "contour"):
            if not any(m == method for m, _ in rows):
                continue
            g = default_params(method)
            qpos, i0 = run.starts(drones)
            chunks = np.array_split(np.arange(drones), nw)

            def call(qpos=qpos, i0=i0, chunks=chunks, method=method, g=g):
                tasks = [{"qpos": qpos[c], "i0": i0[c], "n_steps": cam_steps,
                          "steps_per_frame": 5, "method": method, "beta": float(g.beta),
                          "max_yaw_rate": float(g.max_yaw_rate), "vx": float(cfg.vx),
                          "altitude": float(cfg.altitude)} for c in chunks if len(c)]
                return np.concatenate(list(pool.map(_cam_task, tasks)))

            call()  # warm-up
            timing = time_calls(call, p.min_time, 3)
            rate = drones * cam_steps / timing["median_s"]
            run.log(f"C {method} camera loop: {rate:,.0f} drone-steps/s")
            for (m, _), row in rows.items():
                if m == method:
                    row.set_baseline(f"MuJoCo C rays x{nw} proc", rate, baseline_drones=drones,
                                     baseline_steps=cam_steps, baseline_reps=timing["reps"])
    run.save()


# ---------------------------------------------------------------- 4. CNN training

def _train_stepper(exe, params, opt_state, keys, xy_sets=None):
    """A call that takes one training step from the last step's state: (loss, params).

    Stream mode (`xy_sets` None): exe(params, opt_state, key); else exe(params, opt_state,
    x, y, key) on the next of the rotating fixed batches.
    """
    state = [params, opt_state]
    key_cycle = itertools.cycle(keys)
    xy_cycle = itertools.cycle(xy_sets or [()])

    def step():
        state[0], state[1], loss = exe(state[0], state[1], *next(xy_cycle), next(key_cycle))
        return loss, state[0]

    return step


def section_cnn(run: Run) -> None:
    from flax import nnx
    from jax.sharding import Mesh, NamedSharding, PartitionSpec
    from jaxheading.train.cnn_data import DataSettings, TunnelSet, tunnel_set
    from jaxheading.train.cnn_train import TrainSettings, make_optimizer, make_step

    from jaxheading.cnn import HeadingCNN

    p = run.plan
    data = DataSettings(width=p.cnn_size[0], height=p.cnn_size[1])
    settings = TrainSettings(batch=p.cnn_batch, data=data, train_seeds=p.cnn_seeds)
    arch = settings.arch
    run.log(f"{len(p.cnn_seeds)} training tunnels")
    tunnels = tunnel_set(p.cnn_seeds)
    model = HeadingCNN(arch, rngs=nnx.Rngs(0))
    graphdef, params = nnx.split(model)
    optimizer = make_optimizer(settings)
    opt_state = optimizer.init(params)
    mesh = Mesh(np.array(jax.devices()), ("batch",))
    params, opt_state = jax.device_put((params, opt_state), NamedSharding(mesh, PartitionSpec()))
    cpu = jax.devices("cpu")[0]
    cpu_mesh = Mesh(np.array([cpu]), ("batch",))

    # counts per image
    h, w, s = data.height, data.width, arch.size
    n_box, n_cap = tunnels.scene.box_pos.shape[1], tunnels.scene.cap_pos.shape[1]
    ray_ops = n_box * BOX_TEST_OPS + n_cap * CAPSULE_TEST_OPS
    train_flops = 3 * 2 * cnn_forward_macs(arch)  # forward + backward ~ 3 forwards
    render_ops = h * w * (ray_ops + SHADE_OPS_PER_PIXEL) + 160 * ray_ops  # + truth rays
    label_ops = (area_resize_flops(h, w, data.label_size, data.label_size, 3)
                 + data.label_size**2 * DEPTH_OPS_PER_PIXEL)
    pre_ops = area_resize_flops(h, w, s, s, 1)
    param_bytes = sum(x.nbytes for x in jax.tree.leaves((params, opt_state)))
    counts = {"cnn_train_flops": train_flops, "render_ops": render_ops,
              "label_ops": label_ops, "preprocess_flops": pre_ops,
              "scene_boxes": int(n_box), "scene_capsules": int(n_cap),
              "param_and_opt_bytes": int(param_bytes)}

    def x_y(batch, key, device=None):
        kx, ky = jax.random.split(key)
        x = jax.random.uniform(kx, (batch, s, s, 1), jnp.float32)
        y = jax.random.uniform(ky, (batch,), jnp.float32, 0.05, 0.95)
        return jax.device_put((x, y), device) if device else (x, y)

    # The CPU baseline's steps compile beside the device ones (same compile block).
    p_cpu, o_cpu = jax.device_put((params, opt_state), cpu)
    k_cpu = jax.device_put(jax.random.key(4), cpu)
    x_cpu, y_cpu = x_y(p.cnn_batch, jax.random.key(5), cpu)
    t_cpu = TunnelSet(seeds=tunnels.seeds, line=jax.device_put(tunnels.line, cpu),
                      scene=jax.device_put(tunnels.scene, cpu))
    cpu_batches = {"fixed": p.cnn_batch, "stream": min(p.cnn_batch, p.cnn_cpu_stream_batch)}
    fixed_cpu = make_step(graphdef, optimizer, settings, None, cpu_mesh)
    stream_cpu = make_step(graphdef, optimizer, dataclasses.replace(
        settings, batch=cpu_batches["stream"]), t_cpu, cpu_mesh)
    cpu_jobs = {"cpu fixed": lambda: on_cpu(lambda: fixed_cpu.lower(p_cpu, o_cpu, x_cpu,
                                                                   y_cpu, k_cpu)),
                "cpu stream": lambda: on_cpu(lambda: stream_cpu.lower(p_cpu, o_cpu, k_cpu))}

    def device_step(name, batch):
        """(lower job of the device step `name` at `batch`, its fixed (x, y) sets)."""
        st = dataclasses.replace(settings, batch=batch)
        key = jax.random.key(1)
        if name == "stream":
            step = make_step(graphdef, optimizer, st, tunnels, mesh)
            return (lambda: step.lower(params, opt_state, key)), None
        step = make_step(graphdef, optimizer, st, None, mesh)
        sets = [x_y(batch, k) for k in jax.random.split(jax.random.key(3), p.input_sets)]
        return (lambda: step.lower(params, opt_state, *sets[0], key)), sets

    # Both device steps at the planned batch (and the CPU ones beside them); a step that
    # does not fit is recompiled once at the largest power of two that its planned
    # bytes per image say fits.
    batches = {"stream": p.cnn_batch, "fixed": p.cnn_batch}
    jobs, xy_sets = {}, {}
    for name in batches:
        jobs[name], xy_sets[name] = device_step(name, p.cnn_batch)
    compiled = compile_all(run, {**jobs, **cpu_jobs})
    for name in batches:
        while not isinstance(compiled[name], Exception) and run.section_left() > 30:
            ok, need, free = fits(compiled[name][0])
            if ok or batches[name] <= 1:
                break
            smaller = fitting_batch(need, batches[name], free)
            run.note("cnn", f"{name} step at batch {batches[name]} needs {need / 1e9:.1f} GB, "
                            f"{free / 1e9:.1f} GB free: batch {smaller}")
            batches[name] = smaller
            job, xy_sets[name] = device_step(name, smaller)
            compiled.update(compile_all(run, {name: job}))

    keys = list(jax.random.split(jax.random.key(2), 64))
    for name in ("stream", "fixed"):
        result, batch = compiled[name], batches[name]
        if isinstance(result, Exception):
            run.note("cnn", f"{name} step: compile failed: {result!r}"[:400])
            continue
        exe, compile_s = result
        step = _train_stepper(exe, params, opt_state, keys, xy_sets[name])
        run.log(f"CNN {name} step, batch {batch}")
        try:
            timing, (loss, _) = time_device(run, step, [()])
        except Exception as err:
            run.note("cnn", f"{name} step: {'OOM' if is_oom(err) else 'failed'}: {err!r}"[:400])
            continue
        need = planned_bytes(exe)
        item = (f"CNN train step, rendered {w}x{h} on device" if name == "stream"
                else f"CNN train step alone, fixed {s}x{s} batch")
        row = Row("cnn", item, batch, batch / timing["median_s"], "images/s",
                  median_s=timing["median_s"], reps=timing["reps"], compile_s=compile_s,
                  mem_bytes=(need or 0) / batch or None, mem_unit="image",
                  extra={**counts, "step": name, "loss": float(loss),
                         "peak_in_use": peak_in_use()})
        if name == "stream":  # rendering and the HIGHEST-precision resizes: float32 rate
            row.set_floor(batch * (render_ops + label_ops + pre_ops), run.ceil["f32"],
                          2 * param_bytes, run.ceil["bandwidth"],
                          more_ops=((batch * train_flops, run.ceil["default"]),))
        else:
            x, y = xy_sets[name][0]
            row.set_floor(batch * train_flops, run.ceil["default"],
                          x.nbytes + y.nbytes + 2 * param_bytes, run.ceil["bandwidth"])
        run.add(row)
        if not math.isfinite(float(loss)):
            run.note("cnn", f"{name} step: non-finite loss")

    # ---- baseline: the same steps on the host CPU through JAX's CPU backend
    if run.left() < 20:
        run.note("cnn", "CPU baseline skipped: budget")
        return
    run.log("CNN steps on the host CPU")
    for name in ("fixed", "stream"):
        result = compiled[f"cpu {name}"]
        if isinstance(result, Exception):
            run.note("cnn", f"CPU {name} step: compile failed: {result!r}"[:400])
            continue
        exe = result[0]
        args = (p_cpu, o_cpu, x_cpu, y_cpu, k_cpu) if name == "fixed" else (p_cpu, o_cpu, k_cpu)
        timing, _ = time_device(run, lambda exe=exe, args=args: exe(*args)[2], [()], min_reps=2)
        rate = cpu_batches[name] / timing["median_s"]
        run.log(f"CPU {name} step: {rate:,.1f} images/s (batch {cpu_batches[name]})")
        for row in run.rows:
            if row.section == "cnn" and row.extra.get("step") == name:
                row.set_baseline(f"JAX CPU x{run.workers} cores", rate,
                                 baseline_batch=cpu_batches[name],
                                 baseline_reps=timing["reps"])
    run.save()


# ---------------------------------------------------------------- 5. CMA-ES generation

def section_cmaes(run: Run) -> None:
    from jaxheading.sim.rays import scene_size
    from jaxheading.sim.rollout import FlightConfig
    from jaxheading.train.cmaes import CmaesSettings, run_cmaes

    import benchmarks.sim as bsim
    from jaxheading.params import default_params

    p = run.plan
    world = run.world()
    config = FlightConfig(method="lidar", duration=p.cma_duration)
    settings = CmaesSettings(method="lidar", population=p.cma_population,
                             episodes=p.cma_episodes, generations=p.cma_generations, seed=0)
    n = p.cma_population * p.cma_episodes
    steps = bsim.episode_steps(p.cma_duration, 10.0)
    stamps = [time.perf_counter()]
    history = []

    def progress(h):
        stamps.append(time.perf_counter())
        history.append(h)
        run.log(f"generation {h['generation']}: {stamps[-1] - stamps[-2]:.2f} s, best "
                f"{h['best']:.4f}")

    run.log(f"CMA-ES {p.cma_population} x {p.cma_episodes} = {n} episodes of "
            f"{p.cma_duration:g} s, {p.cma_generations} generations")
    peak_before = peak_in_use()
    run_cmaes(world, config, settings, default_params("lidar"), progress=progress)
    gens = np.diff(stamps)
    timed = gens[1:] if len(gens) > 1 else gens
    sec = float(np.median(timed))
    row = Row("cmaes", f"CMA-ES generation {p.cma_population}x{p.cma_episodes}, "
                       f"{p.cma_duration:g} s lidar episodes", n, sec, "s", median_s=sec,
              reps=len(timed), compile_s=float(gens[0] - sec) if len(gens) > 1 else None,
              extra={"generation_s": gens.tolist(), "drone_steps_per_s": n * steps / sec,
                     "steps_per_episode": steps, "peak_in_use_before": peak_before,
                     "peak_in_use_after": peak_in_use(),
                     "history": [{k: h[k] for k in ("best", "mean", "success_rate")}
                                 for h in history]})
    n_box, n_cap = scene_size(world)
    ops = n * steps * 360 * (n_box * BOX_TEST_OPS + n_cap * CAPSULE_TEST_OPS) / 10
    row.set_floor(ops, run.ceil["f32"])
    run.add(row)

    # ---- baseline: the same episodes in MuJoCo C, measured on a slice and scaled
    if run.left() < 15:
        run.note("cmaes", "C baseline skipped: budget")
        return
    cb = run.c_pool()
    drones = run.workers * p.c_cma_per_worker
    qpos, i0 = run.starts(drones)
    run.log(f"C lidar loop, {drones} episodes of {p.cma_duration:g} s")
    timing, _ = bsim.bench_c(cb, qpos, i0, steps, bsim.lidar_task_params(config,
                             default_params("lidar")), config, 0, 0.0, 2)
    rate = drones * steps / timing["median_s"]
    row.set_baseline(f"MuJoCo C x{run.workers} proc (scaled)", n * steps / rate,
                     baseline_measured_episodes=drones, baseline_drone_steps_per_s=rate,
                     baseline_note=f"C measured on {drones} episodes of the same length "
                                   f"and scaled to {n} (its throughput is flat in the count)")
    run.save()


# ---------------------------------------------------------------- 6. gradient memory

def section_grad(run: Run) -> None:
    from jaxheading.sim.rays import scene_size
    from jaxheading.sim.rollout import FlightConfig
    from jaxheading.sim.tunnel import PRESETS
    from jaxheading.sim.world import make_world
    from jaxheading.train.grad import GradSettings, grad_config, smooth_loss
    from jaxheading.train.space import encode

    from jaxheading.params import default_params

    p = run.plan
    world = run.world()
    cpu = jax.devices("cpu")[0]
    cpu_world = on_cpu(lambda: make_world(PRESETS["mjolkudd"]))  # its arrays on the host
    u = jnp.clip(encode(default_params("lidar")), 0.0, 1.0)
    u_cpu = jax.device_put(u, cpu)
    steps = int(round(p.grad_horizon * 100))
    n_box, n_cap = scene_size(world)
    ops_per_step = 360 * (n_box * BOX_TEST_OPS + n_cap * CAPSULE_TEST_OPS) / 10

    def grad_step(w, batch):
        """train.grad's value_and_grad of the smooth cost, as run_grad builds it."""
        settings = GradSettings(method="lidar", episodes=batch, horizon=p.grad_horizon)
        config = grad_config(FlightConfig(method="lidar"), settings, float(w.meta.length))
        return jax.jit(jax.value_and_grad(
            lambda u, keys: smooth_loss(w, config, default_params("lidar"), u, keys)))

    def keys(batch, seed=0, device=None):
        k = jax.random.split(jax.random.key(seed), batch)
        return jax.device_put(k, device) if device else k

    # The CPU baseline (a smaller batch, same horizon) compiles beside the first device shape.
    cpu_batch = min(p.grad_cpu_batch, p.grad_batch)
    cpu_vg = grad_step(cpu_world, cpu_batch)
    cpu_job = {"cpu": lambda: on_cpu(lambda: cpu_vg.lower(u_cpu, keys(cpu_batch, 0, cpu)))}
    batch, tried, row, cpu_result = p.grad_batch, [], None, None
    while batch >= 1:
        if run.section_left() < 5 and tried:
            run.note("grad", f"stopped before batch {batch}: section time")
            break
        run.log(f"gradient step, {batch} drones, {p.grad_horizon:g} s horizon")
        vg = grad_step(world, batch)
        spec = jax.eval_shape(lambda b=batch: jax.random.split(jax.random.key(0), b))
        jobs = {"device": lambda vg=vg, spec=spec: vg.lower(u, spec)}
        results = compile_all(run, {**jobs, **(cpu_job if cpu_result is None else {})})
        cpu_result = results.get("cpu", cpu_result)
        result = results["device"]
        if isinstance(result, Exception):
            run.note("grad", f"batch {batch}: compile failed: {result!r}"[:400])
            break
        exe, compile_s = result
        ok, need, free = fits(exe)
        tried.append({"batch": batch, "planned_bytes": need, "free_bytes": free, "fits": ok})
        if not ok:
            smaller = fitting_batch(need, batch, free)  # memory is ~linear in the batch
            run.note("grad", f"batch {batch} needs {need / 1e9:.1f} GB, {free / 1e9:.1f} GB "
                             f"free: trying {smaller}")
            batch = smaller
            continue
        sets = [(u, keys(batch, seed)) for seed in range(2)]
        peak_before = peak_in_use()
        try:
            timing, (loss, grad) = time_device(run, exe, sets, min_reps=3)
        except Exception as err:
            if is_oom(err) and batch > 1:
                run.note("grad", f"batch {batch}: OOM at run time; halving")
                tried[-1]["fits"] = False
                batch //= 2
                continue
            raise
        row = Row("grad", f"gradient step, lidar, {p.grad_horizon:g} s horizon, remat",
                  batch, timing["median_s"], "s", median_s=timing["median_s"],
                  reps=timing["reps"], compile_s=compile_s,
                  mem_bytes=(need or 0) / batch or None, mem_unit="drone",
                  extra={"planned_bytes": need, "peak_in_use_before": peak_before,
                         "peak_in_use_after": peak_in_use(), "loss": float(loss),
                         "grad": np.asarray(grad).tolist(), "tried": tried,
                         "drone_steps_per_s": batch * steps / timing["median_s"],
                         "first_batch_fits": tried[0]["fits"]})
        row.set_floor(GRAD_PASSES * batch * steps * ops_per_step, run.ceil["f32"])
        run.add(row)
        if not np.all(np.isfinite(np.asarray(grad))):
            run.note("grad", "non-finite gradient")
        break

    # ---- baseline: the same gradient step on the host CPU, scaled per drone
    if row is None or cpu_result is None:
        return
    if isinstance(cpu_result, Exception):
        run.note("grad", f"CPU baseline: compile failed: {cpu_result!r}"[:400])
        return
    if run.left() < 10:
        run.note("grad", "CPU baseline skipped: budget")
        return
    run.log(f"gradient step on the host CPU, {cpu_batch} drones")
    timing, _ = time_device(run, cpu_result[0], [(u_cpu, keys(cpu_batch, s, cpu))
                                                 for s in range(2)], min_reps=2)
    row.set_baseline(f"JAX CPU x{run.workers} cores (scaled)",
                     timing["median_s"] * row.batch / cpu_batch, baseline_batch=cpu_batch,
                     baseline_s=timing["median_s"], baseline_reps=timing["reps"],
                     baseline_note=f"CPU measured at {cpu_batch} drones, scaled linearly")
    run.save()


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

RUNNERS = {"ceilings": section_ceilings, "estimators": section_estimators,
           "closed_loop": section_closed_loop, "cnn": section_cnn, "cmaes": section_cmaes,
           "grad": section_grad}


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--smoke", action="store_true",
                   help="every section at tiny sizes (a CPU check of the script)")
    p.add_argument("--out", default=os.environ.get("OUT") or "/tmp/jaxheading-gpu",
                   help="folder of gpu.json (default $OUT, else %(default)s)")
    p.add_argument("--budget-s", type=float, default=540.0,
                   help="wall-clock budget; later sections are skipped past it")
    p.add_argument("--sections", default="1,2,3,4,5,6",
                   help="comma-separated section numbers to run (1 is always run first: "
                        "the floors need its ceilings)")
    args = p.parse_args(argv)
    wanted = {int(s) for s in args.sections.split(",") if s.strip()}
    if not wanted <= set(range(1, 7)):
        p.error("--sections takes numbers 1-6")
    args.sections = [SECTIONS[i - 1] for i in sorted(wanted | {1})]
    return args


def main(argv=None) -> int:
    args = parse_args(argv)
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
                RUNNERS[name](run)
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


if __name__ == "__main__":
    sys.exit(main())
