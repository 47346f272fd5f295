"""Section 4 of benchmarks.gpu, CNN training: images/s of `train.cnn_train.make_step` in
stream mode (frames rendered on the device at 640x480 from `train.cnn_data.tunnel_set`,
labelled and resized there) and of the train step alone on a fixed batch, each in float32
and in bfloat16 (`TrainSettings.precision`: float32 weights and optimizer, bf16 convs and
matmuls) on the same inputs (the same keys, so the same frames) at the same batch; the
paper's architecture, batch 256 (a step that does not fit is recompiled at the batch its
planned bytes say fits, and a bf16 step then at its float32 twin's).

Baseline: the same steps on the host CPU (JAX CPU backend), compiled beside the device
ones; the rows of a mode divide by its float32 CPU step (a CPU emulates bf16), and a bf16
row records its speed-up over its float32 device twin (`vs_float32`). Floors: the
training FLOPs (cnn_forward_macs) at the default-precision matmul rate; rendering (ray
tests and shading), labels and resizes at the float32 rate (harness.py). The bf16 row's
training counts its bytes alone: section 1 measures no bf16 matmul rate, and the float32 one
is no bound on bf16 (its peak is higher).
"""

from __future__ import annotations

import dataclasses
import itertools
import math

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from benchmarks.gpu import harness
from benchmarks.gpu.harness import Row, Run
from jaxheading.cnn import HeadingCNN
from jaxheading.train.cnn_data import DataSettings, TunnelSet, tunnel_set
from jaxheading.train.cnn_train import TrainSettings, make_optimizer, make_step

# The device steps: name -> (data mode, precision). A bf16 step is its float32 twin at
# bfloat16, on the same inputs (or the same rendered frames) and batch, so the rows compare.
STEPS = {"stream": ("stream", "float32"), "stream bf16": ("stream", "bfloat16"),
         "fixed": ("fixed", "float32"), "fixed bf16": ("fixed", "bfloat16")}


def _train_stepper(exe, params, opt_state, keys, xy_sets=None):
    """A call that takes one training step from the last step's state: (loss, params).

    Stream mode (`xy_sets` None): exe(params, opt_state, key); else exe(params, opt_state,
    x, y, w, key) on the next of the rotating fixed batches.
    """
    state = [params, opt_state]
    key_cycle = itertools.cycle(keys)
    xy_cycle = itertools.cycle(xy_sets or [()])

    def step():
        state[0], state[1], loss = exe(state[0], state[1], *next(xy_cycle), next(key_cycle))
        return loss, state[0]

    return step


def measure(run: Run) -> None:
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
    n_box, n_cap = harness.tested_geoms(tunnels.scene)
    ray_ops = harness.ray_ops(n_box, n_cap)
    train_flops = 3 * 2 * harness.cnn_forward_macs(arch)  # forward + backward ~ 3 forwards
    render_ops = h * w * (ray_ops + harness.SHADE_OPS_PER_PIXEL) + 160 * ray_ops  # + truth rays
    label_ops = (harness.area_resize_flops(h, w, data.label_size, data.label_size, 3)
                 + data.label_size**2 * harness.DEPTH_OPS_PER_PIXEL)
    pre_ops = harness.area_resize_flops(h, w, s, s, 1)
    param_bytes = sum(x.nbytes for x in jax.tree.leaves((params, opt_state)))
    counts = {"cnn_train_flops": train_flops, "render_ops": render_ops,
              "label_ops": label_ops, "preprocess_flops": pre_ops,
              "scene_boxes": int(n_box), "scene_capsules": int(n_cap),
              "param_and_opt_bytes": int(param_bytes)}

    def x_y(batch, key, device=None):
        kx, ky = jax.random.split(key)
        x = jax.random.uniform(kx, (batch, s, s, 1), jnp.float32)
        y = jax.random.uniform(ky, (batch,), jnp.float32, 0.05, 0.95)
        w = jnp.ones(batch, jnp.float32)  # every frame has its target
        return jax.device_put((x, y, w), device) if device else (x, y, w)

    # The CPU baseline's steps compile beside the device ones (same compile block).
    p_cpu, o_cpu = jax.device_put((params, opt_state), cpu)
    k_cpu = jax.device_put(jax.random.key(4), cpu)
    xyw_cpu = x_y(p.cnn_batch, jax.random.key(5), cpu)
    t_cpu = TunnelSet(seeds=tunnels.seeds, line=jax.device_put(tunnels.line, cpu),
                      scene=jax.device_put(tunnels.scene, cpu))
    cpu_batches = {"fixed": p.cnn_batch, "stream": min(p.cnn_batch, p.cnn_cpu_stream_batch)}
    fixed_cpu = make_step(graphdef, optimizer, settings, None, cpu_mesh)
    stream_cpu = make_step(graphdef, optimizer, dataclasses.replace(
        settings, batch=cpu_batches["stream"]), t_cpu, cpu_mesh)
    cpu_jobs = {"cpu fixed": lambda: harness.on_cpu(lambda: fixed_cpu.lower(p_cpu, o_cpu,
                                                                           *xyw_cpu, k_cpu)),
                "cpu stream": lambda: harness.on_cpu(lambda: stream_cpu.lower(p_cpu, o_cpu, k_cpu))}

    def device_step(name, batch):
        """(lower job of the device step `name` (STEPS) at `batch`, its fixed (x, y) sets)."""
        mode, precision = STEPS[name]
        st = dataclasses.replace(settings, batch=batch, precision=precision)
        key = jax.random.key(1)
        if mode == "stream":
            step = make_step(graphdef, optimizer, st, tunnels, mesh)
            return (lambda: step.lower(params, opt_state, key)), None
        step = make_step(graphdef, optimizer, st, None, mesh)
        sets = [x_y(batch, k) for k in jax.random.split(jax.random.key(3), p.input_sets)]
        return (lambda: step.lower(params, opt_state, *sets[0], key)), sets

    # The device steps at the planned batch (and the CPU ones beside them); a step that
    # does not fit is recompiled once at the largest power of two that its planned
    # bytes per image say harness.fits; a bf16 step then at its float32 twin's batch.
    batches = {name: p.cnn_batch for name in STEPS}
    jobs, xy_sets = {}, {}
    for name in batches:
        jobs[name], xy_sets[name] = device_step(name, p.cnn_batch)
    compiled = harness.compile_all(run, {**jobs, **cpu_jobs})
    for name in batches:  # in STEPS' order: a float32 step has its batch before its twin
        twin = name.removesuffix(" bf16")
        if twin != name and batches[name] > batches[twin]:
            batches[name] = batches[twin]
            job, xy_sets[name] = device_step(name, batches[name])
            compiled.update(harness.compile_all(run, {name: job}))
        while not isinstance(compiled[name], Exception) and run.section_left() > 30:
            ok, need, free = harness.fits(compiled[name][0])
            if ok or batches[name] <= 1:
                break
            smaller = harness.fitting_batch(need, batches[name], free)
            run.note("cnn", f"{name} step at batch {batches[name]} needs {need / 1e9:.1f} GB, "
                            f"{free / 1e9:.1f} GB free: batch {smaller}")
            batches[name] = smaller
            job, xy_sets[name] = device_step(name, smaller)
            compiled.update(harness.compile_all(run, {name: job}))

    keys = list(jax.random.split(jax.random.key(2), 64))
    for name in STEPS:
        mode, precision = STEPS[name]
        result, batch = compiled[name], batches[name]
        if isinstance(result, Exception):
            run.note("cnn", f"{name} step: compile failed: {result!r}"[:400])
            continue
        exe, compile_s = result
        step = _train_stepper(exe, params, opt_state, keys, xy_sets[name])
        run.log(f"CNN {name} step, batch {batch}")
        try:
            timing, (loss, _) = harness.time_device(run, step, [()])
        except Exception as err:
            run.note("cnn", f"{name} step: {'OOM' if harness.is_oom(err) else 'failed'}: "
                            f"{err!r}"[:400])
            continue
        need = harness.planned_bytes(exe)
        item = (f"CNN train step, rendered {w}x{h} on device" if mode == "stream"
                else f"CNN train step alone, fixed {s}x{s} batch")
        item += "" if precision == "float32" else f", {precision}"
        row = Row("cnn", item, batch, batch / timing["median_s"], "images/s",
                  median_s=timing["median_s"], reps=timing["reps"], compile_s=compile_s,
                  mem_bytes=(need or 0) / batch or None, mem_unit="image",
                  extra={**counts, "step": mode, "precision": precision, "loss": float(loss),
                         "peak_in_use": harness.peak_in_use()})
        twin = next((r for r in run.rows if r.section == "cnn" and r.batch == batch
                     and r.extra.get("step") == mode
                     and r.extra.get("precision") == "float32"), None)
        if precision != "float32" and twin and twin.value:
            row.extra["vs_float32"] = row.value / twin.value
        if mode == "stream":  # rendering and the HIGHEST-precision resizes: float32 rate;
            # the bf16 step's training counted by its bytes alone (the module docstring)
            train = ((batch * train_flops, run.ceil["default"]),) if precision == "float32" else ()
            row.set_floor(batch * (render_ops + label_ops + pre_ops), run.ceil["f32"],
                          2 * param_bytes, run.ceil["bandwidth"], more_ops=train)
        else:  # the bf16 step: bytes alone (the module docstring)
            xb, yb, wb = xy_sets[name][0]  # (w is the frame width)
            row.set_floor(batch * train_flops if precision == "float32" else 0.0,
                          run.ceil["default"], xb.nbytes + yb.nbytes + wb.nbytes + 2 * param_bytes,
                          run.ceil["bandwidth"])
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
        args = (p_cpu, o_cpu, *xyw_cpu, k_cpu) if name == "fixed" else (p_cpu, o_cpu, k_cpu)
        timing, _ = harness.time_device(run, lambda exe=exe, args=args: exe(*args)[2], [()],
                                        min_reps=2)
        rate = cpu_batches[name] / timing["median_s"]
        run.log(f"CPU {name} step: {rate:,.1f} images/s (batch {cpu_batches[name]})")
        for row in run.rows:
            if row.section == "cnn" and row.extra.get("step") == name:
                row.set_baseline(f"JAX CPU x{run.workers} cores", rate,
                                 baseline_batch=cpu_batches[name],
                                 baseline_reps=timing["reps"])
    run.save()
