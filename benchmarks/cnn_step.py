"""Before/after of the CNN's fixed-batch training step on one device, and where it spends.

    python -m benchmarks.cnn_step [--smoke] [--batch 256] [--min-time 1]

Rows, each `train.cnn_train.make_step` (the paper's MAPE loss, Adam) on random 128x128
inputs already on the device, at float32 and at bfloat16 (`TrainSettings.precision`):

  step P before     as it was: every convolution by `nnx.Conv` (cuDNN on a GPU), then
                    ReLU, then pool
  step P conv       the one-channel first convolution by `jaxheading.cnn.conv_valid` (a
                    patch matmul)
  step P pooled     also the pool before the ReLU
  step P            as it is (`jaxheading.cnn.conv_block`): also each block's input cropped
                    to the rows and columns its pool keeps
  step P threaded   as it is, each call's parameters and optimizer state fed to the next,
                    as the training loop does
  step P donated    that, with the parameters and optimizer state donated to the step
                    (`jax.jit(donate_argnums=(0, 1))`: updated in place)
  grad P            the loss and its gradient alone (no optimizer update)
  forward P         the loss alone
  loop P host pool  the training loop's steps as `train` dispatched them before: each
                    step's batch gathered from a pool in host memory and sent to the
                    device, the donated step called without waiting, `--chain` steps per
                    timed call and one wait at its end
  loop P            the same with the pool on the device (`train` now, where it fits):
                    each step takes the indices of its batch (`make_step(pooled=True)`)

Every row above the loops waits for each step's loss, so it counts the host's dispatch
of every step; the loops overlap it with the device's work, as `train` does.

"before", "pooled" and the step as it is start from the same parameters and batch; their
losses and updated parameters differ by rounding (another summation order). Timing:
median of repeated calls after one untimed warm-up, each ending in block_until_ready;
inputs rotate over three batches.
"""

from __future__ import annotations

import argparse
import json
from unittest import mock

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from benchmarks._timing import (
    add_output_args,
    kernel_profile,
    machine,
    print_profiles,
    profile_dir,
    progress,
    rotating_call,
    time_calls,
)
from jaxheading import cnn
from jaxheading.train import cnn_train
from jaxheading.train.cnn_train import TrainSettings, make_optimizer, make_step, mape

VARIANTS = {" before": lambda conv, x: cnn.max_pool(nnx.relu(conv(x))),
            " conv": lambda conv, x: cnn.max_pool(nnx.relu(cnn.conv_valid(conv, x))),
            " pooled": lambda conv, x: nnx.relu(cnn.max_pool(cnn.conv_valid(conv, x))),
            "": cnn.conv_block}


def threaded_call(exe, params, opt_state, arg_sets):
    """A training loop's call of `exe`: each step's parameters and optimizer state feed the
    next; the other arguments rotate over `arg_sets`; it ends in block_until_ready."""
    state = {"i": 0, "params": params, "opt_state": opt_state}

    def call():
        state["i"] += 1
        state["params"], state["opt_state"], loss = exe(
            state["params"], state["opt_state"], *arg_sets[state["i"] % len(arg_sets)])
        return jax.block_until_ready(loss)

    return call


def loop_call(step, params, opt_state, pool, batch: int, chain: int, on_device: bool):
    """`chain` steps of a training loop on `pool` (x, y, w), each call's state fed to the
    next, batches drawn as `train` draws them, then one wait for the last loss."""
    rng = np.random.default_rng(0)
    state = {"params": params, "opt_state": opt_state}
    held = jax.device_put(pool) if on_device else None
    key = jax.random.key(1)

    def call():
        for _ in range(chain):
            pick = rng.integers(0, len(pool[0]), batch)
            if on_device:
                args = (held, jax.device_put(pick.astype(np.int32)), key)
            else:
                args = (*jax.device_put(tuple(a[pick] for a in pool)), key)
            state["params"], state["opt_state"], loss = step(
                state["params"], state["opt_state"], *args)
        return jax.block_until_ready(loss)

    return call


def steps(batch: int) -> dict:
    """name -> (jitted fn of (params, opt_state, x, y, w, key), the settings)."""
    out = {}
    for precision in ("float32", "bfloat16"):
        settings = TrainSettings(batch=batch, precision=precision)
        model = cnn.HeadingCNN(settings.arch, rngs=nnx.Rngs(0))
        graphdef, _ = nnx.split(model)
        optimizer = make_optimizer(settings)
        short = "f32" if precision == "float32" else "bf16"
        for suffix, block in (VARIANTS | {" threaded": cnn.conv_block,
                                          " donated": cnn.conv_block}).items():
            def traced(*args, block=block, graphdef=graphdef, optimizer=optimizer,
                       settings=settings):
                with mock.patch.object(cnn, "conv_block", block):
                    return make_step(graphdef, optimizer, settings)(*args)
            out[f"step {short}{suffix}"] = (traced, settings)
        net = cnn_train._step_graphdef(graphdef, settings)

        def loss(params, x, y, key, net=net):
            return mape(y, nnx.merge(net, params)(x, key))

        out[f"grad {short}"] = (
            lambda p, s, x, y, w, key, loss=loss: jax.value_and_grad(loss)(p, x, y, key),
            settings)
        out[f"forward {short}"] = (lambda p, s, x, y, w, key, loss=loss: loss(p, x, y, key),
                                   settings)
    return out


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--smoke", action="store_true", help="batch 4, short timing (CPU)")
    parser.add_argument("--batch", type=int, default=256)
    parser.add_argument("--min-time", type=float, default=1.0)
    parser.add_argument("--chain", type=int, default=20,
                        help="steps per timed call of the loop rows (one wait at the end)")
    add_output_args(parser)
    args = parser.parse_args(argv)
    batch = 4 if args.smoke else args.batch
    min_time = 0.05 if args.smoke else args.min_time
    env = machine()
    progress(json.dumps(env))
    settings = TrainSettings(batch=batch)
    model = cnn.HeadingCNN(settings.arch, rngs=nnx.Rngs(0))
    _, params = nnx.split(model)
    opt_state = make_optimizer(settings).init(params)
    rng, s = np.random.default_rng(5), settings.arch.size
    sets = [jax.device_put((rng.random((batch, s, s, 1), np.float32),
                            rng.uniform(0.05, 0.95, batch).astype(np.float32),
                            np.ones(batch, np.float32))) for _ in range(3)]
    key = jax.random.key(1)
    rows, results = [], {}
    for name, (fn, _) in steps(batch).items():
        donate = (0, 1) if name.endswith("donated") else ()
        exe = jax.jit(fn, donate_argnums=donate).lower(params, opt_state, *sets[0], key).compile()
        fresh = lambda: jax.tree.map(jnp.copy, (params, opt_state))
        if name.endswith(("threaded", "donated")):
            call = threaded_call(exe, *fresh(), [(*xyw, key) for xyw in sets])
        else:
            call = rotating_call(exe, [(params, opt_state, *xyw, key) for xyw in sets])

        results[name] = jax.device_get(exe(*fresh(), *sets[0], key))
        call()
        t = time_calls(call, min_time, 5)
        rows.append({"name": name, "batch": batch, "median_s": t["median_s"], "reps": t["reps"],
                     "images_per_s": batch / t["median_s"]})
        if name in args.profile.split(","):
            rows[-1]["kernels"] = kernel_profile(call, 5, profile_dir(args.out, name))
        progress(json.dumps(rows[-1]))
    pool_size = max(4 * batch, 1024)
    pool = (rng.random((pool_size, s, s, 1), np.float32),
            rng.uniform(0.05, 0.95, pool_size).astype(np.float32),
            np.ones(pool_size, np.float32))
    for precision in ("float32", "bfloat16"):
        loop_settings = TrainSettings(batch=batch, precision=precision)
        graphdef = nnx.graphdef(cnn.HeadingCNN(loop_settings.arch, rngs=nnx.Rngs(0)))
        for name, on_device in (("host pool", False), ("", True)):
            name = f"loop {'f32' if precision == 'float32' else 'bf16'} {name}".rstrip()
            step = make_step(graphdef, make_optimizer(loop_settings), loop_settings,
                             donate=True, pooled=on_device)
            call = loop_call(step, *jax.tree.map(jnp.copy, (params, opt_state)), pool, batch,
                             args.chain, on_device)
            call()  # compiles
            t = time_calls(call, min_time, 3)
            per_step = t["median_s"] / args.chain
            rows.append({"name": name, "batch": batch, "median_s": per_step,
                         "reps": t["reps"] * args.chain, "images_per_s": batch / per_step})
            if name in args.profile.split(","):
                rows[-1]["kernels"] = kernel_profile(call, 1, profile_dir(args.out, name))
            progress(json.dumps(rows[-1]))
    agree = {}
    for short in ("f32", "bf16"):
        for base in ("before", "pooled"):
            before, after = results[f"step {short} {base}"], results[f"step {short}"]
            diffs = [float(np.abs(np.asarray(a, np.float64) - np.asarray(b, np.float64)).max())
                     for a, b in zip(jax.tree.leaves(before[0]), jax.tree.leaves(after[0]),
                                     strict=True)]
            agree[f"{short} {base}"] = {"loss_diff": float(abs(before[2] - after[2])),
                                        "max_param_diff": max(diffs)}
    if args.out:
        with open(args.out, "w") as f:
            json.dump({"machine": env, "rows": rows, "agreement": agree}, f, indent=1)
    print(f"\n{env['jax_device_kind']}, jax {env['jax']}, {env['date_utc']} UTC, "
          f"batch {batch}\n")
    print("| row | images/s | ms per step |\n|---|---:|---:|")
    for r in rows:
        print(f"| {r['name']} | {r['images_per_s']:,.0f} | {1e3 * r['median_s']:.3f} |")
    print("\nbefore (or pooled) vs as it is: " + json.dumps(agree))
    print_profiles(rows)


if __name__ == "__main__":
    main()

