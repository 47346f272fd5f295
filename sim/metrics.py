"""Geometry for the crash test and the flight metrics: where the MAV is along the tunnel.

All from `TunnelMeta` arrays, never from MJX contacts, so the clearance is a smooth
function of the MAV's position almost everywhere (and its gradient is clean).
`aggregate` and `per_drone` turn a flight's `Metrics` into Python numbers for reports.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from jaxheading.pytree import pytree_dataclass
from jaxheading.sim.rays import EXACT

__all__ = ["TunnelArrays", "tunnel_arrays", "locate", "WINDOW", "aggregate", "per_drone",
           "metrics_arrays"]

WINDOW = 12  # centreline samples searched each side of the last match (1.2 m)


@pytree_dataclass
class TunnelArrays:
    """`TunnelMeta` on the device (float32)."""

    s: jnp.ndarray
    centre: jnp.ndarray
    tangent: jnp.ndarray
    normal: jnp.ndarray
    half_width: jnp.ndarray
    floor_z: jnp.ndarray
    height: jnp.ndarray
    capsule_ends: jnp.ndarray
    capsule_radius: jnp.ndarray
    box_centre: jnp.ndarray
    box_rot: jnp.ndarray
    box_half: jnp.ndarray


def tunnel_arrays(meta) -> TunnelArrays:
    return TunnelArrays(
        s=jnp.asarray(meta.s), centre=jnp.asarray(meta.centre),
        tangent=jnp.asarray(meta.tangent), normal=jnp.asarray(meta.normal),
        half_width=jnp.asarray(meta.half_width), floor_z=jnp.asarray(meta.floor_z),
        height=jnp.float32(meta.height), capsule_ends=jnp.asarray(meta.capsule_ends),
        capsule_radius=jnp.asarray(meta.capsule_radius),
        box_centre=jnp.asarray(meta.box_centre), box_rot=jnp.asarray(meta.box_rot),
        box_half=jnp.asarray(meta.box_half),
    )


def _clutter_clearance(t: TunnelArrays, pos):
    """Distance from pos to the nearest clutter surface (inf when there is none)."""
    best = jnp.inf
    if t.capsule_radius.shape[0]:
        a, b = t.capsule_ends[:, 0], t.capsule_ends[:, 1]
        ab = b - a
        u = jnp.clip(((pos - a) * ab).sum(-1) / jnp.maximum((ab * ab).sum(-1), 1e-9), 0, 1)
        gap = pos - (a + u[:, None] * ab)
        dist = jnp.sqrt((gap * gap).sum(-1) + 1e-12) - t.capsule_radius
        best = jnp.minimum(best, dist.min())
    if t.box_half.shape[0]:
        local = jnp.einsum("nji,nj->ni", t.box_rot, pos - t.box_centre, precision=EXACT)
        q = jnp.abs(local) - t.box_half
        outside = jnp.sqrt((jnp.maximum(q, 0.0) ** 2).sum(-1) + 1e-12)
        dist = outside + jnp.minimum(q.max(-1), 0.0)
        best = jnp.minimum(best, dist.min())
    return best


def locate(t: TunnelArrays, pos, index):
    """Where `pos` (3,) is in the tunnel, searching near the previous sample `index`.

    Returns (index, s, lateral, clearance, tangent): arc length along the centreline (m),
    signed lateral offset (m, + = left of the centreline), distance from pos to the
    nearest wall, floor, ceiling or clutter surface (m), and the local unit tangent.
    """
    n = t.s.shape[0]
    window = jnp.clip(index + jnp.arange(-WINDOW, WINDOW + 1), 0, n - 1)
    offsets = pos[:2] - t.centre[window, :2]
    index = window[jnp.argmin((offsets * offsets).sum(-1))]
    rel = pos - t.centre[index]
    tangent = t.tangent[index]
    s = t.s[index] + (rel * tangent).sum()
    lateral = (rel * t.normal[index]).sum()
    height = pos[2] - t.floor_z[index]
    walls = jnp.minimum(t.half_width[index] - jnp.abs(lateral),
                        jnp.minimum(height, t.height - height))
    return index, s, lateral, jnp.minimum(walls, _clutter_clearance(t, pos)), tangent


# ------------------------------------------------------------------ metrics as numbers


def metrics_arrays(metrics):
    return {f.name: np.atleast_1d(np.asarray(jax.device_get(getattr(metrics, f.name))))
            for f in dataclasses.fields(metrics)}


def per_drone(metrics) -> list[dict]:
    """One dict per drone with every `Metrics` field as a Python bool (flags) or float."""
    values = metrics_arrays(metrics)
    n = len(next(iter(values.values())))
    out = []
    for i in range(n):
        row = {}
        for name, v in values.items():
            x = v[i]
            row[name] = bool(x) if v.dtype == np.bool_ else float(x)
        out.append(row)
    return out


def aggregate(metrics) -> dict:
    """Swarm summary as Python floats: rates and means over drones, the smallest clearance."""
    v = {k: a.astype(np.float64) for k, a in metrics_arrays(metrics).items()}
    return {
        "success_rate": float(v["success"].mean()),
        "crash_rate": float(v["crashed"].mean()),
        "mean_progress": float(v["progress"].mean()),
        "mean_progress_frac": float(v["progress_frac"].mean()),
        "rms_lateral": float(v["rms_lateral"].mean()),
        "rms_yaw_rate": float(v["rms_yaw_rate"].mean()),
        "sign_flips_per_s": float(v["sign_flips_per_s"].mean()),
        "min_clearance": float(v["min_clearance"].min()),
        "mean_time": float(v["time"].mean()),
    }

