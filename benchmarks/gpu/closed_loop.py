"""Section 3 of benchmarks.gpu, the closed loop: drone-steps/s of `sim.rollout.fly` on
mjolkudd (2 s episodes): lidar at 1024..65536 drones (the 65,536 row is also the check that
a sweep chunk of that size runs), depth and contour with the 160x120 camera.

Baseline: MuJoCo C on every core: benchmarks/sim.py's CBaseline for lidar (mj_step +
mj_multiRay at 10 Hz), and benchmarks.gpu.baselines.CameraCWorker for the camera loops
(mj_multiRay per pixel at 20 Hz, an inverse-square shading, the method's OpenCV pipeline).
Floors: the ray tests of every geom (BOX_TEST_OPS, CAPSULE_TEST_OPS) per beam or pixel, plus
the shading and the estimator per pixel (harness.py).
"""

from __future__ import annotations

import jax
import numpy as np

import benchmarks.sim as bsim
from benchmarks._timing import time_calls
from benchmarks.gpu import harness
from benchmarks.gpu.baselines import c_lidar_rate, camera_init, camera_task, spawn_pool
from benchmarks.gpu.harness import Row, Run
from jaxheading.params import default_params
from jaxheading.sim.camera import CameraParams
from jaxheading.sim.rays import scene_of
from jaxheading.sim.rollout import FlightConfig, fly
from jaxheading.sim.tunnel import PRESETS


def measure(run: Run) -> None:
    p = run.plan
    world = run.world()
    n_box, n_cap = harness.tested_geoms(scene_of(world))
    test_ops = harness.ray_ops(n_box, n_cap)  # one ray, its culled list (a floor)
    camera = CameraParams(width=p.camera_size[0], height=p.camera_size[1])
    configs = {"lidar": FlightConfig(method="lidar", duration=p.loop_duration)}
    for method in ("depth", "contour"):
        configs[method] = FlightConfig(method=method, duration=p.loop_duration, camera=camera)
    hz = {"lidar": 10.0, "depth": 20.0, "contour": 20.0}
    steps = {m: bsim.episode_steps(p.loop_duration, hz[m]) for m in configs}
    # Ops per drone-step: a 360-beam scan every 10 steps, a W x H frame every 5 steps.
    pixels = camera.width * camera.height
    ops_per_step = {"lidar": harness.lidar_ops_per_step(n_box, n_cap),
                    "depth": pixels * (test_ops + harness.SHADE_OPS_PER_PIXEL
                                       + harness.DEPTH_OPS_PER_PIXEL) / 5,
                    "contour": pixels * (test_ops + harness.SHADE_OPS_PER_PIXEL
                                         + harness.contour_ops_per_pixel("128x128")) / 5}
    cases = [("lidar", b) for b in p.lidar_loop_batches]
    cases += [(m, b) for b in p.camera_loop_batches for m in ("depth", "contour")]
    key_spec = lambda b: jax.eval_shape(lambda: jax.random.split(jax.random.key(0), b))
    jobs = {(m, b): (lambda m=m, b=b: jax.jit(
        lambda k: fly(world, configs[m], default_params(m), k)).lower(key_spec(b)))
        for m, b in cases}
    compiled = harness.compile_all(run, jobs)

    rows, stopped = {}, set()
    for method, batch in cases:
        size = f"{camera.width}x{camera.height}"
        label = "lidar loop" if method == "lidar" else f"{method} loop {size}"
        if method in stopped:
            continue
        usable = harness.check_compiled(run, "closed_loop", f"{label} batch {batch}",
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
        peak_before = harness.peak_in_use()
        run.log(f"{label} batch {batch}")
        try:
            timing, out = harness.time_device(run, exe, sets, min_reps=3)
        except Exception as err:
            run.note("closed_loop", f"{label} batch {batch}: "
                                    f"{'OOM' if harness.is_oom(err) else 'failed'}: {err!r}"[:400])
            stopped.add(method)
            continue
        metrics = out[0]
        n = batch * steps[method]
        peak = harness.peak_in_use()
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
    cfg = configs["lidar"]
    drones = nw * p.c_lidar_per_worker
    c_rate, timing = c_lidar_rate(run, cfg, drones, steps["lidar"], f"{drones} drones",
                                  p.min_time, 3)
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
    with spawn_pool(nw, camera_init, (PRESETS["mjolkudd"], camera.width, camera.height,
                                      camera.fov)) as pool:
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
                return np.concatenate(list(pool.map(camera_task, tasks)))

            call()  # warm-up
            timing = time_calls(call, p.min_time, 3)
            rate = drones * cam_steps / timing["median_s"]
            run.log(f"C {method} camera loop: {rate:,.0f} drone-steps/s")
            for (m, _), row in rows.items():
                if m == method:
                    row.set_baseline(f"MuJoCo C rays x{nw} proc", rate, baseline_drones=drones,
                                     baseline_steps=cam_steps, baseline_reps=timing["reps"])
    run.save()
