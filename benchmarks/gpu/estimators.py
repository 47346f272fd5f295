"""Section 2 of benchmarks.gpu, the estimators: methods a (depth_heading), b
(contour_heading, mode 'paper': what OpenCV computes) at 640x480 and 128x128, d
(lidar_heading, 360 beams, 5-beam median as in the sim) over batch sizes; images/s
(scans/s) of the jitted estimator returning its full result (maps included), as
benchmarks/estimators.py times it; batch 1 is one unbatched frame.

Inputs: synthetic tunnel frames (benchmarks.estimators.tunnel_frames) and their mirror
images, drawn at random per batch; synthetic scans (jaxheading.synthetic.tunnel_scan).
Baseline: the OpenCV pipelines of benchmarks/estimators.py (d: benchmarks/sim.py's NumPy
vector sum) on every host core, one process per core, cv2.setNumThreads(1)
(benchmarks.gpu.baselines); agreement of the two on the same frames is recorded.
Floors: DEPTH_OPS_PER_PIXEL, contour_ops_per_pixel, LIDAR_OPS_PER_BEAM (harness.py).
"""

from __future__ import annotations

import itertools

import jax
import jax.numpy as jnp
import numpy as np

import jaxheading
from benchmarks._timing import time_calls
from benchmarks.estimators import JAX_FNS, tunnel_frames
from benchmarks.gpu import harness
from benchmarks.gpu.baselines import cv_init, cv_task, spawn_pool
from benchmarks.gpu.harness import Row, Run
from jaxheading import LidarParams
from jaxheading.synthetic import tunnel_scan


def _base_scans(n: int, seed: int) -> np.ndarray:
    """(n, 360) float32 synthetic scans, random yaw and offset; +inf = no return."""
    rng = np.random.default_rng(seed)
    return np.stack([tunnel_scan(360, yaw=rng.uniform(-0.35, 0.35), offset=rng.uniform(-1, 1),
                                 noise=0.01, seed=int(rng.integers(1 << 30)))[0]
                     for _ in range(n)]).astype(np.float32)


def measure(run: Run) -> None:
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
    compiled = harness.compile_all(run, {c: (lambda c=c: fns[c[0]].lower(
        jax.ShapeDtypeStruct(shape_of(c), dtype[c[0]]))) for c in cases})

    rows, agree_inputs, stopped = {}, {}, set()
    for case in cases:
        method, size, one, batch = case
        label = f"{names[method]} {size if method != 'd' else ''}".strip()
        if (method, size) in stopped:
            continue
        usable = harness.check_compiled(run, "estimators", f"{label} batch {batch}", compiled[case])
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
            timing, out = harness.time_device(run, exe, sets)
        except Exception as err:
            run.note("estimators", f"{label} batch {batch}: "
                                   f"{'OOM' if harness.is_oom(err) else 'failed'}"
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
                  extra={"peak_in_use": harness.peak_in_use(), "warm_s": timing["warm_s"]})
        if method == "d":
            row.set_floor(batch * 360 * harness.LIDAR_OPS_PER_BEAM, run.ceil["f32"],
                          batch * 360 * 4, run.ceil["bandwidth"])
        else:
            h, w = one[0], one[1]
            ops = (harness.DEPTH_OPS_PER_PIXEL if method == "a"
                   else harness.contour_ops_per_pixel(size))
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
    lid = {"range_max": float(lidar_params.range_max),
           "median_window": lidar_params.median_window,
           "theta_geom": float(lidar_params.theta_geom),
           "max_yaw_rate": float(lidar_params.max_yaw_rate),
           "centre": tuple(lidar_params.centre_sector), "left": tuple(lidar_params.left_sector),
           "right": tuple(lidar_params.right_sector)}
    nw = run.workers
    run.log(f"OpenCV / NumPy baseline on {nw} processes")
    with spawn_pool(nw, cv_init, (frames, scans, lid)) as pool:

        def call(method, size, codes):
            chunks = [c for c in np.array_split(np.asarray(codes), nw) if len(c)]
            return list(itertools.chain.from_iterable(
                pool.map(cv_task, [(method, size, c) for c in chunks])))

        for (method, size), (codes, jax_vals) in agree_inputs.items():
            per_call = p.cv_frames_per_worker * nw * (512 if method == "d" else 1)
            pool_size = len(scans) if method == "d" else len(frames[size])
            bench_codes = rng.integers(0, pool_size, per_call)
            call(method, size, bench_codes)  # warm-up, untimed
            timing = time_calls(lambda m=method, s=size, c=bench_codes: call(m, s, c),
                                1.0 if run.plan is harness.FULL else p.min_time, 3)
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
