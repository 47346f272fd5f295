"""Section 1 of benchmarks.gpu, the ceilings: a device-to-device copy (y = x + 1 on a 1 GiB
float32 array: bytes read + written) and an 8192^3 float32 matmul at precision HIGHEST (no
TF32) and at the default precision; GB/s and TFLOP/s. Every other section's floor divides
by these (`Run.ceil`), so section 1 always runs first.

Each is timed with several calls queued before one synchronisation (`time_queued`), so
launch gaps do not count; the matmuls' error against float64 is recorded.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks.gpu import harness
from benchmarks.gpu.harness import Row, Run


def measure(run: Run) -> None:
    p = run.plan
    keys = jax.random.split(jax.random.key(0), 6)
    n = p.copy_elems
    xs = [jax.random.normal(k, (n,), jnp.float32) for k in keys[:2]]
    copy = jax.jit(lambda x: x + 1.0)
    sample = np.asarray(copy(xs[0])[:4096])
    if not np.allclose(sample, np.asarray(xs[0][:4096]) + 1.0):
        raise AssertionError("copy kernel gives wrong values")
    sec = harness.time_queued(copy, [(x,) for x in xs], calls=8, reps=5)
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
        sec = harness.time_queued(mm, pairs, calls=calls, reps=5)
        flops = 2.0 * m**3
        run.ceil[name] = flops / sec
        label = "HIGHEST (no TF32)" if name == "f32" else "default precision"
        run.add(Row("ceilings", f"matmul {m}^3 float32, {label}", None, flops / sec / 1e12,
                    "TFLOP/s", median_s=sec, reps=5,
                    extra={"rel_err_vs_float64": err, "flops": flops}))
        run.log(f"matmul {name}: {flops / sec / 1e12:.1f} TFLOP/s, rel err {err:.1e}")
