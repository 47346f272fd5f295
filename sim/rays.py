"""Ray casting against the tunnel, and ranges with clean gradients.

A tunnel is static boxes and capsules. `Scene` holds them as a pytree of fixed-shape
arrays (padded with dead entries), so one compiled renderer serves any tunnel with as
many geoms or fewer, and a batch of different tunnels is one `vmap` (`stack_scenes`).

`cast_scene` tests every ray against every geom in one elementwise (rays x geoms)
expression followed by a min: slab tests for boxes, quadratics for capsules, each
direction's local components written as three multiply-adds so XLA fuses the whole test
into the reduction instead of materialising (rays, geoms, 3) tensors. It hits what
`mjx.ray(geomgroup=tunnel, bodyexclude=MAV)` hits (tests compare with MuJoCo's C
`mj_ray`), about 4x faster than `vmap(mjx.ray)` on CPU (benchmarks/raycast.py).
Coplanar overlapping boxes at segment seams may report either box; the distance is the
same.

`trace_scene` casts on stop-gradient rays and gives the range its gradient by the
implicit-function theorem on the hit surface's tangent plane: D = n . (p - o) / (n . v)
with the hit point p and normal n held fixed. It has exactly the cast value and the true
first-order derivative in the ray origin o and direction v. Both the lidar and the
camera use it. `cast_rays` / `trace_rays` are the same on a `World`.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from jax import lax

from jaxheading.pytree import pytree_dataclass
from jaxheading.sim.tunnel import WALL_GROUP

__all__ = ["Scene", "scene_of", "stack_scenes", "cast_scene", "trace_scene", "scene_normals",
           "cast_rays", "trace_rays"]

_EPS = 1e-12
_BOX, _CAPSULE = int(mujoco.mjtGeom.mjGEOM_BOX), int(mujoco.mjtGeom.mjGEOM_CAPSULE)


@pytree_dataclass
class Scene:
    """A tunnel's static geoms as arrays; dead (padding) entries never hit.

    Boxes: centre (B, 3), world-from-local rotation (B, 3, 3), half sizes (B, 3).
    Capsules: centre (C, 3), rotation (C, 3, 3) with the axis as local z, (radius, half
    length) (C, 2). Per geom: RGB albedo (geom rgba x material rgba), live flag and the
    MuJoCo geom id (-1 when dead). A hit is reported as a column: boxes first, then
    capsules.
    """

    box_pos: jax.Array
    box_rot: jax.Array
    box_half: jax.Array
    cap_pos: jax.Array
    cap_rot: jax.Array
    cap_size: jax.Array
    albedo: jax.Array  # (B + C, 3)
    live: jax.Array  # (B + C,) bool
    geom: jax.Array  # (B + C,) int32


def _pad(x, n, fill=0.0):
    x = np.asarray(x)
    return np.concatenate([x, np.full((n - x.shape[0],) + x.shape[1:], fill, x.dtype)])


@functools.lru_cache(maxsize=64)  # a World hashes by identity
def _scene_arrays(world):
    m = world.model
    visible = (m.geom_rgba[:, 3] != 0) | (m.geom_matid != -1)
    visible &= (m.geom_matid == -1) | (m.mat_rgba[m.geom_matid, 3] != 0)
    ids = np.nonzero((m.geom_group == WALL_GROUP) & visible)[0]
    types = m.geom_type[ids]
    if np.any(m.geom_bodyid[ids] != 0) or not np.all((types == _BOX) | (types == _CAPSULE)):
        raise ValueError("the ray caster handles static boxes and capsules only; this "
                         "tunnel has other geoms or geoms on moving bodies")
    data = mujoco.MjData(m)
    mujoco.mj_kinematics(m, data)
    mat = np.where(m.geom_matid[ids, None] >= 0, m.mat_rgba[np.maximum(m.geom_matid[ids], 0)],
                   1.0)
    albedo = (m.geom_rgba[ids, :3] * mat[:, :3]).astype(np.float32)
    pos = data.geom_xpos[ids].astype(np.float32)
    rot = data.geom_xmat[ids].reshape(-1, 3, 3).astype(np.float32)
    size = m.geom_size[ids].astype(np.float32)
    box, cap = types == _BOX, types == _CAPSULE
    return dict(box=(ids[box], pos[box], rot[box], size[box], albedo[box]),
                cap=(ids[cap], pos[cap], rot[cap], size[cap][:, :2], albedo[cap]))


def scene_size(world) -> tuple[int, int]:
    """(boxes, capsules) in the world's tunnel."""
    arrays = _scene_arrays(world)
    return len(arrays["box"][0]), len(arrays["cap"][0])


def scene_of(world, boxes: int | None = None, capsules: int | None = None) -> Scene:
    """The world's tunnel as a Scene, padded to `boxes` and `capsules` entries."""
    arrays = _scene_arrays(world)
    n_box, n_cap = scene_size(world)
    boxes, capsules = boxes or n_box, n_cap if capsules is None else capsules
    if boxes < n_box or capsules < n_cap:
        raise ValueError(f"tunnel has {n_box} boxes and {n_cap} capsules, more than the "
                         f"{boxes} and {capsules} asked for")
    eye = np.broadcast_to(np.eye(3, dtype=np.float32), (1, 3, 3))
    b_ids, b_pos, b_rot, b_half, b_alb = arrays["box"]
    c_ids, c_pos, c_rot, c_size, c_alb = arrays["cap"]
    live = np.concatenate([_pad(np.ones(n_box, bool), boxes, False),
                           _pad(np.ones(n_cap, bool), capsules, False)])
    return Scene(
        box_pos=jnp.asarray(_pad(b_pos, boxes)),
        box_rot=jnp.asarray(np.concatenate([b_rot, np.repeat(eye, boxes - n_box, 0)])),
        box_half=jnp.asarray(_pad(b_half, boxes)),
        cap_pos=jnp.asarray(_pad(c_pos, capsules)),
        cap_rot=jnp.asarray(np.concatenate([c_rot, np.repeat(eye, capsules - n_cap, 0)])),
        cap_size=jnp.asarray(_pad(c_size, capsules)),
        albedo=jnp.asarray(np.concatenate([_pad(b_alb, boxes), _pad(c_alb, capsules)])),
        live=jnp.asarray(live),
        geom=jnp.asarray(np.concatenate([_pad(b_ids, boxes, -1), _pad(c_ids, capsules, -1)]),
                         jnp.int32),
    )


def stack_scenes(worlds) -> Scene:
    """Scenes of several worlds padded to a common size and stacked on a leading axis."""
    sizes = np.array([scene_size(w) for w in worlds])
    boxes, capsules = (int(v) for v in sizes.max(0))
    scenes = [scene_of(w, boxes, capsules) for w in worlds]
    return jax.tree.map(lambda *x: jnp.stack(x), *scenes)


def _local_dir(dirs, axis):
    """(N, K) components of ray directions (N, 3) along per-geom world axes (K, 3)."""
    return (dirs[:, 0:1] * axis[None, :, 0] + dirs[:, 1:2] * axis[None, :, 1]
            + dirs[:, 2:3] * axis[None, :, 2])


def _safe(v):
    """v with |v| >= 1e-12 (sign kept), so a slab divisor is never 0."""
    return jnp.where(jnp.abs(v) < 1e-12, jnp.where(v < 0, -1e-12, 1e-12), v)


def _box_hits(s: Scene, origin, dirs):
    """(N, B) distance to each box (inf: miss or dead); from inside a box, to its exit."""
    local_o = jnp.einsum("kji,kj->ki", s.box_rot, origin - s.box_pos)  # (B, 3)
    near = far = None
    for a in range(3):
        inv = 1.0 / _safe(_local_dir(dirs, s.box_rot[:, :, a]))
        t1 = (-s.box_half[:, a] - local_o[:, a]) * inv
        t2 = (s.box_half[:, a] - local_o[:, a]) * inv
        lo, hi = jnp.minimum(t1, t2), jnp.maximum(t1, t2)
        near = lo if near is None else jnp.maximum(near, lo)
        far = hi if far is None else jnp.minimum(far, hi)
    t = jnp.where(near >= 0, near, far)
    n_box = s.box_pos.shape[0]
    return jnp.where((far >= jnp.maximum(near, 0.0)) & s.live[:n_box], t, jnp.inf)


def _closest_root(tc, miss2, radius, a=1.0):
    """First t >= 0 where a ray meets a circle/sphere (inf if none), from the closest
    approach: parameter tc and squared miss distance miss2, a = |v|^2 in the plane.

    Working from the closest-approach point, not from b^2 - a c, keeps a far thin pipe
    exact in float32: at 40 m the textbook discriminant cancels to ~1e-4 and invents hits.
    """
    h2 = radius * radius - miss2
    half_chord = jnp.sqrt(jnp.maximum(h2, 0.0) / a)
    t = jnp.where(tc - half_chord >= 0, tc - half_chord, tc + half_chord)
    return jnp.where((h2 >= 0) & (t >= 0), t, jnp.inf)


def _capsule_hits(s: Scene, origin, dirs):
    """(N, C) distance to each capsule (cylinder side or end spheres; inf: miss or dead),
    solved in each capsule's local frame (axis z) like MuJoCo."""
    o = jnp.einsum("kji,kj->ki", s.cap_rot, origin - s.cap_pos)  # (C, 3)
    radius, half = s.cap_size[:, 0], s.cap_size[:, 1]
    vx, vy, vz = (_local_dir(dirs, s.cap_rot[:, :, a]) for a in range(3))  # (N, C) each
    # side: the ray's xy projection against the circle of radius r, |z| <= half at the hit
    a_xy = jnp.maximum(vx * vx + vy * vy, 1e-12)
    tc = -(o[:, 0] * vx + o[:, 1] * vy) / a_xy
    mx, my = o[:, 0] + tc * vx, o[:, 1] + tc * vy
    t_side = _closest_root(tc, mx * mx + my * my, radius, a_xy)
    hits = jnp.where(jnp.abs(o[:, 2] + t_side * vz) <= half, t_side, jnp.inf)
    for end in (-1.0, 1.0):  # the end spheres, centred at z = end * half
        ez = o[:, 2] - end * half
        tc = -(o[:, 0] * vx + o[:, 1] * vy + ez * vz)
        mx, my, mz = o[:, 0] + tc * vx, o[:, 1] + tc * vy, ez + tc * vz
        hits = jnp.minimum(hits, _closest_root(tc, mx * mx + my * my + mz * mz, radius))
    return jnp.where(s.live[s.box_pos.shape[0]:], hits, jnp.inf)


def _nearest(t, offset: int):
    """Row-wise (min distance, column + offset of the min) of t (N, K).

    The column comes from a min over int32 keys that hold the float's bits (monotonic
    for t >= 0) with the low bits replaced by the column: one cheap integer reduction
    instead of argmin's slow variadic one (3x on CPU). Columns within 2^-(23 - bits)
    relative of the min (coplanar boxes at seams) may swap; the distance is the exact min.
    """
    bits = max(1, int(np.ceil(np.log2(t.shape[1]))))
    low = (1 << bits) - 1
    cols = jnp.arange(t.shape[1], dtype=jnp.int32)
    key = (lax.bitcast_convert_type(t, jnp.int32) & ~low) | cols
    return jnp.min(t, -1), (jnp.min(key, -1) & low) + offset


def cast_scene(s: Scene, origin, directions):
    """Distances (N,) (m, inf: no hit) and scene columns (N,) (-1: no hit) of unit rays
    `directions` (N, 3) from `origin` (3,). Unbatched; vmap over scenes and origins."""
    n_box, n_cap = s.box_pos.shape[0], s.cap_pos.shape[0]
    best, col = _nearest(_box_hits(s, origin, directions), 0)
    if n_cap:
        t, c = _nearest(_capsule_hits(s, origin, directions), n_box)
        col = jnp.where(t < best, c, col)
        best = jnp.minimum(t, best)
    return best, jnp.where(jnp.isinf(best), -1, col)


def _safe_normalize(v, fallback):
    """v / |v| row-wise; rows shorter than 1e-6 become `fallback` (already unit)."""
    n2 = jnp.sum(v * v, axis=-1, keepdims=True)
    ok = n2 > _EPS
    v = jnp.where(ok, v, fallback)
    return v / jnp.sqrt(jnp.where(ok, n2, 1.0))


def scene_normals(s: Scene, col, points, dirs):
    """World unit normals (N, 3) of scene columns `col` (N,) (>= 0) at surface `points`,
    facing `-dirs`. Box: the face whose |p_local| / half_size is largest; capsule:
    radial from the axis segment."""
    n_box = s.box_pos.shape[0]
    is_box = col < n_box
    b = jnp.clip(col, 0, n_box - 1)
    rot_b = s.box_rot[b]
    local_b = jnp.einsum("nji,nj->ni", rot_b, points - s.box_pos[b])
    half = s.box_half[b]
    face = jnp.argmax(jnp.abs(local_b) / jnp.where(half > 0, half, 1.0), axis=-1)
    side = jnp.where(jnp.take_along_axis(local_b, face[:, None], -1) >= 0, 1.0, -1.0)
    n_box_local = jax.nn.one_hot(face, 3, dtype=points.dtype) * side
    normal = jnp.einsum("nij,nj->ni", rot_b, n_box_local)
    if s.cap_pos.shape[0]:
        c = jnp.clip(col - n_box, 0, s.cap_pos.shape[0] - 1)
        rot_c = s.cap_rot[c]
        local_c = jnp.einsum("nji,nj->ni", rot_c, points - s.cap_pos[c])
        axial = jnp.clip(local_c[:, 2], -s.cap_size[c, 1], s.cap_size[c, 1])
        radial = local_c - axial[:, None] * jnp.array([0.0, 0.0, 1.0])
        cap_normal = jnp.einsum("nij,nj->ni", rot_c, radial)
        normal = jnp.where(is_box[:, None], normal, cap_normal)
    normal = _safe_normalize(normal, -dirs)
    return jnp.where(jnp.sum(normal * dirs, -1, keepdims=True) > 0, -normal, normal)


def trace_scene(s: Scene, origin, directions):
    """(range, column, hit) like `cast_scene`, with the implicit-function gradient (module
    doc). Ranges of rays that hit nothing are 1.0 where `hit` is False: mask them."""
    o_s, v_s = lax.stop_gradient(origin), lax.stop_gradient(directions)
    dist, col = cast_scene(lax.stop_gradient(s), o_s, v_s)
    hit = col >= 0
    c = jnp.where(hit, col, 0)
    t_s = jnp.where(hit, dist, 1.0)
    p_s = o_s + t_s[:, None] * v_s
    n_s = lax.stop_gradient(scene_normals(s, c, p_s, v_s))
    nv = jnp.sum(n_s * directions, -1)
    nv = jnp.where(jnp.abs(nv) > 1e-6, nv, -1e-6)
    t_lin = jnp.sum(n_s * (p_s - origin), -1) / nv
    return t_s + (t_lin - lax.stop_gradient(t_lin)), c, hit


def cast_rays(world, d, origin, directions):
    """`cast_scene` on the world's tunnel, reporting MuJoCo geom ids (-1: no hit).

    `d` is unused (the tunnel is static); it stays for symmetry with `mjx.ray`.
    """
    s = scene_of(world)
    dist, col = cast_scene(s, origin, directions)
    return dist, jnp.where(col >= 0, s.geom[jnp.maximum(col, 0)], -1)


def trace_rays(world, d, origin, directions):
    """`trace_scene` on the world's tunnel: (range, column, hit)."""
    return trace_scene(scene_of(world), origin, directions)
