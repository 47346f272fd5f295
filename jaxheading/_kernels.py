"""The switch between a Pallas GPU kernel and its XLA twin, shared by every kernel.

Each kernel module (`jaxheading.label_kernel`, `sim.ray_kernel`) has an environment
variable taking one of `KERNELS`, so a benchmark can run the same program both ways in one
process (before/after in the same run):

  "auto"    the kernel on a GPU, XLA elsewhere
  "xla"     XLA everywhere
  "pallas"  the kernel, compiled on a GPU and in Pallas's interpreter elsewhere (tests)

The choice is made per platform when the program is lowered (`lax.platform_dependent`),
so a computation placed on the host CPU of a GPU machine takes the XLA path.
"""

from __future__ import annotations

import os

from jax import lax

KERNELS = ("auto", "xla", "pallas")


def kernel_setting(variable: str, default: str = "auto") -> str:
    """The environment's choice for one kernel (`default` when unset), checked against
    `KERNELS`."""
    value = os.environ.get(variable, default)
    if value not in KERNELS:
        raise ValueError(f"{variable}={value!r}: expected one of {KERNELS}")
    return value


def dispatch(what: str, kernel: str, run, xla):
    """The result of `run(interpret=False)` on a GPU, of `xla()` or `run(interpret=True)`
    elsewhere, as `kernel` (one of `KERNELS`) says; `what` names the kernel in errors."""
    if kernel not in KERNELS:
        raise ValueError(f"{what} kernel {kernel!r}: expected one of {KERNELS}")
    if kernel == "xla":
        return xla()
    return lax.platform_dependent(
        cuda=lambda: run(False),
        default=(lambda: run(True)) if kernel == "pallas" else xla)
