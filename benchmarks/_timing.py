"""Timing and machine-description helpers shared by the benchmark scripts."""

from __future__ import annotations

import shutil
import subprocess
import sys
import time

import numpy as np


def time_calls(call, min_time: float, min_reps: int) -> dict:
    """Run `call()` until both `min_time` seconds and `min_reps` calls; median per call."""
    times = []
    start = time.perf_counter()
    while len(times) < min_reps or time.perf_counter() - start < min_time:
        t0 = time.perf_counter()
        call()
        times.append(time.perf_counter() - t0)
    return {"median_s": float(np.median(times)), "reps": len(times),
            "min_s": float(min(times)), "max_s": float(max(times))}


def lscpu_model() -> str | None:
    """The CPU model name from lscpu, if it is there."""
    if not shutil.which("lscpu"):
        return None
    try:
        text = subprocess.run(["lscpu"], capture_output=True, text=True, timeout=10).stdout
    except (OSError, subprocess.SubprocessError):
        return None
    for line in text.splitlines():
        if line.startswith("Model name:"):
            return line.split(":", 1)[1].strip()
    return None


def progress(msg: str) -> None:
    """Progress lines go to stderr so stdout stays clean Markdown."""
    print(msg, file=sys.stderr, flush=True)


def machine() -> dict:
    """Date, host and JAX device fields every benchmark header starts with."""
    import datetime
    import os
    import platform

    import jax
    import jaxlib

    devices = jax.devices()
    return {
        "date_utc": datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M:%S"),
        "platform": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "cpu_model": lscpu_model(),
        "cpu_count": os.cpu_count(),
        "python": platform.python_version(),
        "jax": jax.__version__,
        "jaxlib": jaxlib.__version__,
        "numpy": np.__version__,
        "jax_backend": jax.default_backend(),
        "jax_devices": [str(d) for d in devices],
        "jax_device_kind": devices[0].device_kind,
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
    }


def print_machine_header(title: str, env: dict) -> None:
    """A benchmark's markdown title, then its date and machine lines (from `machine()`)."""
    print(f"# {title}")
    print()
    print(f"- date (UTC): {env['date_utc']}")
    cpu = env["cpu_model"] or env["processor"]
    print(f"- machine: {cpu} ({env['processor']}), {env['cpu_count']} CPUs, {env['platform']}")


def kernel_profile(call, calls: int, out_dir, top: int = 12) -> list[dict]:
    """Device time by kernel over `calls` calls of `call`, from a JAX profiler trace.

    Runs the calls under `jax.profiler.trace` (its Perfetto JSON is kept in `out_dir`), then
    sums the durations of the events on the device's streams (kernel names are XLA's
    fusion and custom-call names) and returns the `top` largest with their share of the
    total. On a CPU the trace holds host events only: the list is then of those.
    """
    import gzip
    import json
    from collections import defaultdict
    from pathlib import Path

    import jax

    out_dir = Path(out_dir)
    with jax.profiler.trace(str(out_dir), create_perfetto_trace=True):
        for _ in range(calls):
            call()
    path = max(out_dir.rglob("perfetto_trace.json.gz"), key=lambda p: p.stat().st_mtime)
    with gzip.open(path, "rt") as f:
        events = json.load(f)
    events = events["traceEvents"] if isinstance(events, dict) else events
    names = {(e.get("pid"), e.get("tid")): e["args"].get("name", "")
             for e in events if e.get("ph") == "M" and e.get("name") == "thread_name"}
    pids = {e.get("pid"): e["args"].get("name", "")
            for e in events if e.get("ph") == "M" and e.get("name") == "process_name"}
    on_device = [e for e in events if e.get("ph") == "X" and (
        "stream" in names.get((e.get("pid"), e.get("tid")), "").lower()
        or "/device:gpu" in pids.get(e.get("pid"), "").lower())]
    chosen = on_device or [e for e in events if e.get("ph") == "X"]
    total = defaultdict(float)
    count = defaultdict(int)
    for e in chosen:
        total[e["name"]] += float(e.get("dur", 0.0))
        count[e["name"]] += 1
    whole = sum(total.values()) or 1.0
    ranked = sorted(total, key=total.get, reverse=True)[:top]
    return [{"kernel": k, "us_per_call": total[k] / calls, "share": total[k] / whole,
             "launches_per_call": count[k] / calls, "device": bool(on_device)} for k in ranked]


def print_kernel_table(rows, title: str) -> None:
    """`kernel_profile`'s rows as a Markdown list under `title` (stdout)."""
    print(f"\n{title}: device time by kernel (us per call, share, launches per call)\n")
    for r in rows:
        print(f"- {r['us_per_call']:10.0f} {100 * r['share']:5.1f}% "
              f"x{r['launches_per_call']:.0f}  {r['kernel'][:90]}")


def rotating_call(exe, arg_sets):
    """A call of `exe` on the next of `arg_sets` (tuples of arguments) each time, ending in
    block_until_ready: repeated calls then do not find their inputs in the L2 cache."""
    state = {"i": 0}

    def call():
        state["i"] += 1
        import jax

        return jax.block_until_ready(exe(*arg_sets[state["i"] % len(arg_sets)]))

    return call


def add_output_args(parser) -> None:
    """--out (the rows as JSON) and --profile (rows to profile by kernel), for the scripts
    that time named rows."""
    parser.add_argument("--out", default=None, help="write the rows as JSON here")
    parser.add_argument("--profile", default="",
                        help="comma-separated row names to profile by kernel (traces in "
                             "OUT/profile or /tmp/profile)")


def profile_dir(out, name: str):
    """Where `kernel_profile` keeps the trace of row `name`: beside `out`, else /tmp."""
    import os
    from pathlib import Path

    base = Path(out).parent if out else Path(os.environ.get("OUT") or "/tmp")
    return base / "profile" / name.replace(" ", "_")


def print_profiles(rows: list[dict], key: str = "name") -> None:
    """The kernel tables of the rows that were profiled, as Markdown."""
    for r in rows:
        if "kernels" in r:
            print(f"\nkernels of {r[key]} (us per call, share, launches per call):\n")
            for k in r["kernels"]:
                print(f"- {k['us_per_call']:9.1f} {100 * k['share']:5.1f}% "
                      f"x{k['launches_per_call']:.0f}  {k['kernel'][:110]}")
