"""Will a batch fit? What a compiled executable needs against the memory that is free.

    exe = jax.jit(f).lower(*args).compile()
    check_fits(exe, n=4096, what="drones")      # MemoryLimitError before anything allocates

The need is XLA's own count for the executable (`memory_analysis()`: arguments, outputs and
temporaries, per device). Free memory is the device's allocator limit less what is in use
on a GPU (`memory_stats()`), and the host's available RAM on the CPU (within a cgroup limit
if the process has one), shared by every CPU device. Memory grows linearly with the batch,
so the largest batch that fits is about n * free / need. Where neither is known (another
backend, no /proc) the check passes and the run goes ahead.
"""

from __future__ import annotations

from pathlib import Path

__all__ = ["MemoryLimitError", "free_bytes", "needed_bytes", "check_fits"]


class MemoryLimitError(ValueError):
    """A batch too big for the memory that is free; says how much it needs and what fits."""

    def __init__(self, n: int, what: str, need: int, free: int, where: str):
        self.n, self.need, self.free = n, need, free
        self.largest = max(0, int(n * free / need))
        super().__init__(f"{n} {what} need {_gb(need)} of memory but {where} has {_gb(free)} "
                         f"free: at most about {self.largest} fit")


def _gb(n: float) -> str:
    return f"{n / 1e9:.1f} GB" if n >= 1e8 else f"{n / 1e6:.0f} MB"


def _host_free() -> int | None:
    try:
        import psutil

        free = int(psutil.virtual_memory().available)
    except ImportError:
        try:
            lines = Path("/proc/meminfo").read_text().splitlines()
            free = next(int(line.split()[1]) * 1024 for line in lines
                        if line.startswith("MemAvailable:"))
        except (OSError, StopIteration, ValueError, IndexError):
            return None
    try:  # a container's cgroup v2 limit is often below the machine's RAM
        limit = Path("/sys/fs/cgroup/memory.max").read_text().strip()
        if limit != "max":
            used = int(Path("/sys/fs/cgroup/memory.current").read_text())
            free = min(free, int(limit) - used)
    except (OSError, ValueError):
        pass
    return free


def free_bytes(device) -> int | None:
    """Free memory for `device` in bytes (host RAM for a CPU device); None if unknown."""
    if device.platform == "cpu":
        return _host_free()
    stats = device.memory_stats() or {}
    if "bytes_limit" not in stats:
        return None
    return int(stats["bytes_limit"]) - int(stats.get("bytes_in_use", 0))


def needed_bytes(compiled) -> int | None:
    """Bytes one device needs to run `compiled` (a `jax.stages.Compiled`); None if unknown."""
    try:
        m = compiled.memory_analysis()
    except Exception:  # not every backend implements it
        return None
    if m is None:
        return None
    return int(m.argument_size_in_bytes + m.output_size_in_bytes + m.temp_size_in_bytes
               - m.alias_size_in_bytes)


def check_fits(compiled, n: int, what: str, devices=None, host_extra: int = 0) -> None:
    """MemoryLimitError if `compiled`, run on a batch of `n` `what`, cannot fit.

    `devices`: those the batch is spread over (default: the local ones). `host_extra`:
    bytes the caller will keep on the host besides (a flight's trace).
    """
    import jax

    devices = list(devices or jax.local_devices())
    need = needed_bytes(compiled)
    if need is None:
        return
    device = devices[0]
    if device.platform == "cpu":  # the CPU devices share the host's RAM
        checks = [(need * len(devices) + host_extra, _host_free(), "the host")]
    else:
        frees = [free_bytes(d) for d in devices]
        checks = [(need, None if None in frees else min(frees),
                   f"{device.device_kind} {device.id}"),
                  (host_extra, _host_free(), "the host")]
    for need, free, where in checks:
        if free is not None and need > free:
            raise MemoryLimitError(n, what, need, free, where)
