"""The search space: each method's gains, mapped to and from the unit cube.

Every search (grid, CMA-ES, gradient) works in u in [0, 1]^n, one axis per gain of the
method, in the schema's order and with its declared transform (`Setting.search`: log-scaled
between bounds). For the paper's methods that is

    lidar                 theta_geom in [0.3, 4.0] rad,  max_yaw_rate in [0.1, 1.5] rad/s
    depth, contour, cnn   beta in [0.3, 8.0],            max_yaw_rate in [0.1, 1.5] rad/s

theta_geom (method d) and beta (methods a-c) are the paper's divisors; the yaw-rate limit
is its other knob (psi_dot_min/max, section 4.1). The paper's own settings sit inside.
A point decodes onto a base params pytree: the other settings are the base's.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from jaxheading import methods
from jaxheading.runtime.schema import Setting

__all__ = ["axes", "decode", "encode", "gains_of", "grid_points"]


def axes(method: str) -> tuple[Setting, ...]:
    """The gains of `method`, in search order (ValueError for an unknown method)."""
    return methods.get(method).spec.gains


def decode(base, u):
    """`base` (a params pytree) with its gains set from unit coordinates u of shape (..., n)."""
    u = jnp.clip(jnp.asarray(u, jnp.float32), 0.0, 1.0)
    gains = axes(base.method)
    if u.ndim == 0 or u.shape[-1] != len(gains):  # indexing past the end would clamp
        raise ValueError(f"{base.method} has {len(gains)} gains "
                         f"({', '.join(a.name for a in gains)}): unit coordinates must have "
                         f"shape (..., {len(gains)}), got {u.shape}")
    shape = u.shape[:-1]
    values = {a.name: a.search.decode(u[..., i], jnp) for i, a in enumerate(gains)}
    if shape:  # a batch: every other traced setting repeated to the same leading shape
        base = jax.tree.map(lambda v: jnp.full(shape, v, jnp.float32), base)
    return base.replace(**values)


def encode(params):
    """Unit coordinates (..., n) of the gains of `params`."""
    return jnp.stack([a.search.encode(jnp.asarray(getattr(params, a.name), jnp.float32), jnp)
                      for a in axes(params.method)], -1)


def gains_of(params) -> dict:
    """{gain name: float} of (unbatched) params, for tables and logs."""
    return {a.name: float(getattr(params, a.name)) for a in axes(params.method)}


def grid_points(n0: int, n1: int) -> np.ndarray:
    """(n0 * n1, 2) cell centres of an n0 x n1 grid over the unit square, axis 0 slowest."""
    for name, n in (("n0", n0), ("n1", n1)):
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
            raise ValueError(f"grid_points: {name} must be a whole number >= 1, got {n!r}")
    a = (np.arange(n0) + 0.5) / n0
    b = (np.arange(n1) + 0.5) / n1
    return np.stack(np.meshgrid(a, b, indexing="ij"), -1).reshape(-1, 2).astype(np.float32)
