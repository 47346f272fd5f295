"""Section 6 of benchmarks.gpu, the gradient step: one step of `train.grad`
(value_and_grad of the smooth cost through the rollout, remat per tick) over 1024 drones,
20 s horizon: wall time and device memory (the executable's planned bytes); halved until
it fits, also on an out-of-memory error at run time.

Baseline: the same step on the host CPU (JAX CPU backend) at 16 drones, scaled linearly.
Floor: GRAD_PASSES forward passes of the lidar's ray tests (harness.py).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks.gpu import harness
from benchmarks.gpu.harness import Row, Run
from jaxheading.params import default_params
from jaxheading.sim.rays import scene_size
from jaxheading.sim.rollout import FlightConfig
from jaxheading.sim.tunnel import PRESETS
from jaxheading.sim.world import make_world
from jaxheading.train.grad import GradSettings, grad_config, smooth_loss
from jaxheading.train.space import encode


def measure(run: Run) -> None:
    p = run.plan
    world = run.world()
    cpu = jax.devices("cpu")[0]
    cpu_world = harness.on_cpu(lambda: make_world(PRESETS["mjolkudd"]))  # its arrays on the host
    u = jnp.clip(encode(default_params("lidar")), 0.0, 1.0)
    u_cpu = jax.device_put(u, cpu)
    steps = int(round(p.grad_horizon * 100))
    n_box, n_cap = scene_size(world)
    ops_per_step = harness.lidar_ops_per_step(n_box, n_cap)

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
    cpu_job = {"cpu": lambda: harness.on_cpu(lambda: cpu_vg.lower(u_cpu, keys(cpu_batch, 0, cpu)))}
    batch, tried, row, cpu_result = p.grad_batch, [], None, None
    while batch >= 1:
        if run.section_left() < 5 and tried:
            run.note("grad", f"stopped before batch {batch}: section time")
            break
        run.log(f"gradient step, {batch} drones, {p.grad_horizon:g} s horizon")
        vg = grad_step(world, batch)
        spec = jax.eval_shape(lambda b=batch: jax.random.split(jax.random.key(0), b))
        jobs = {"device": lambda vg=vg, spec=spec: vg.lower(u, spec)}
        results = harness.compile_all(run, {**jobs, **(cpu_job if cpu_result is None else {})})
        cpu_result = results.get("cpu", cpu_result)
        result = results["device"]
        if isinstance(result, Exception):
            run.note("grad", f"batch {batch}: compile failed: {result!r}"[:400])
            break
        exe, compile_s = result
        ok, need, free = harness.fits(exe)
        tried.append({"batch": batch, "planned_bytes": need, "free_bytes": free, "fits": ok})
        if not ok:
            smaller = harness.fitting_batch(need, batch, free)  # memory is ~linear in the batch
            run.note("grad", f"batch {batch} needs {need / 1e9:.1f} GB, {free / 1e9:.1f} GB "
                             f"free: trying {smaller}")
            batch = smaller
            continue
        sets = [(u, keys(batch, seed)) for seed in range(2)]
        peak_before = harness.peak_in_use()
        try:
            timing, (loss, grad) = harness.time_device(run, exe, sets, min_reps=3)
        except Exception as err:
            if harness.is_oom(err) and batch > 1:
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
                         "peak_in_use_after": harness.peak_in_use(), "loss": float(loss),
                         "grad": np.asarray(grad).tolist(), "tried": tried,
                         "drone_steps_per_s": batch * steps / timing["median_s"],
                         "first_batch_fits": tried[0]["fits"]})
        row.set_floor(harness.GRAD_PASSES * batch * steps * ops_per_step, run.ceil["f32"])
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
    timing, _ = harness.time_device(run, cpu_result[0], [(u_cpu, keys(cpu_batch, s, cpu))
                                                         for s in range(2)], min_reps=2)
    row.set_baseline(f"JAX CPU x{run.workers} cores (scaled)",
                     timing["median_s"] * row.batch / cpu_batch, baseline_batch=cpu_batch,
                     baseline_s=timing["median_s"], baseline_reps=timing["reps"],
                     baseline_note=f"CPU measured at {cpu_batch} drones, scaled linearly")
    run.save()
