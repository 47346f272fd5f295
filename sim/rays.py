"""Ray casting against the tunnel with `mjx.ray`, and ranges with clean gradients.

`cast_rays` is `mjx.ray` vmapped over rays, restricted to the tunnel's geom group and
blind to the MAV. Differentiating `mjx.ray` itself gives NaN for capsule geoms (pipes)
even on rays that miss them, so `trace_rays` casts on stop-gradient rays and gives the
range its gradient by the implicit-function theorem on the hit surface's tangent plane:
D = n . (p - o) / (n . v) with the hit point p and normal n held fixed. It has exactly the
value `mjx.ray` returned and the true first-order derivative in the ray origin o and
direction v. Both the lidar and the camera use it.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
from mujoco import mjx

from sim.tunnel import WALL_GROUP

__all__ = ["cast_rays", "trace_rays", "surface_normals"]

_EPS = 1e-12
_BOX, _CAPSULE, _SPHERE, _ELLIPSOID, _PLANE = (
    int(t) for t in (mujoco.mjtGeom.mjGEOM_BOX, mujoco.mjtGeom.mjGEOM_CAPSULE,
                     mujoco.mjtGeom.mjGEOM_SPHERE, mujoco.mjtGeom.mjGEOM_ELLIPSOID,
                     mujoco.mjtGeom.mjGEOM_PLANE))


def cast_rays(world, d: mjx.Data, origin, directions):
    """Distances (m, inf for no hit) and geom ids (-1) of rays from `origin` along `directions`.

    Only the tunnel's geoms (group WALL_GROUP) are hit; the MAV never sees itself.
    """
    groups = tuple(i == WALL_GROUP for i in range(6))
    dist, geom = jax.vmap(
        lambda v: mjx.ray(world.mx, d, origin, v, geomgroup=groups,
                          bodyexclude=world.mav_body))(directions)
    return jnp.where(dist < 0, jnp.inf, dist), geom


def trace_rays(world, d: mjx.Data, origin, directions):
    """(range, geom, hit) like `cast_rays`, with the implicit-function gradient (module doc).

    Ranges of rays that hit nothing are 1.0 where `hit` is False: mask them, never use them.
    """
    o_s, v_s = jax.lax.stop_gradient(origin), jax.lax.stop_gradient(directions)
    dist, geom = cast_rays(world, d, o_s, v_s)
    hit = geom >= 0
    g = jnp.where(hit, geom, 0)
    t_s = jnp.where(hit, dist, 1.0)
    p_s = o_s + t_s[:, None] * v_s
    n_s = jax.lax.stop_gradient(surface_normals(world, d, g, p_s, v_s))
    nv = jnp.sum(n_s * directions, -1)
    nv = jnp.where(jnp.abs(nv) > 1e-6, nv, -1e-6)
    t_lin = jnp.sum(n_s * (p_s - origin), -1) / nv
    return t_s + (t_lin - jax.lax.stop_gradient(t_lin)), g, hit


def _safe_normalize(v, fallback):
    """v / |v| row-wise; rows shorter than 1e-6 become `fallback` (already unit)."""
    n2 = jnp.sum(v * v, axis=-1, keepdims=True)
    ok = n2 > _EPS
    v = jnp.where(ok, v, fallback)
    return v / jnp.sqrt(jnp.where(ok, n2, 1.0))


def surface_normals(world, d: mjx.Data, geom, points, dirs):
    """World unit normals (N, 3) of geoms `geom` (N,) at surface `points`, facing `-dirs`.

    Box: the face whose |p_local| / half_size is largest; capsule: radial from the
    segment; sphere, ellipsoid, plane analytically; any other type faces the camera.
    """
    xpos, xmat = d.geom_xpos[geom], d.geom_xmat[geom]
    local = jnp.einsum("nji,nj->ni", xmat, points - xpos)
    size = world.mx.geom_size[geom]
    gtype = jnp.asarray(world.mx.geom_type)[geom]
    face = jnp.argmax(jnp.abs(local) / jnp.where(size > 0, size, 1.0), axis=-1)
    side = jnp.where(jnp.take_along_axis(local, face[:, None], -1) >= 0, 1.0, -1.0)
    box = jax.nn.one_hot(face, 3, dtype=local.dtype) * side
    axial = jnp.clip(local[:, 2], -size[:, 1], size[:, 1])
    capsule = local - jnp.stack([jnp.zeros_like(axial), jnp.zeros_like(axial), axial], -1)
    ellipsoid = local / jnp.where(size > 0, size * size, 1.0)
    plane = jnp.broadcast_to(jnp.array([0.0, 0.0, 1.0]), local.shape)
    facing = -jnp.einsum("nji,nj->ni", xmat, dirs)  # the camera's side, local frame
    t = gtype[:, None]
    n_local = jnp.where(t == _BOX, box,
              jnp.where(t == _CAPSULE, capsule,
              jnp.where(t == _SPHERE, local,
              jnp.where(t == _ELLIPSOID, ellipsoid,
              jnp.where(t == _PLANE, plane, facing)))))  # noqa: E128
    n = jnp.einsum("nij,nj->ni", xmat, _safe_normalize(n_local, facing))
    return jnp.where(jnp.sum(n * dirs, -1, keepdims=True) > 0, -n, n)
