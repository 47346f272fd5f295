"""The rays x boxes test as one GPU kernel (Pallas, Triton), for `sim.rays`.

XLA runs the slab test of `rays._box_hits` as one fusion per (rays x boxes) block and a
reduction, at a few percent of an H100's float32 rate (BENCHMARKS.md, "Ray casting"). A
GPU ray caster keeps each ray in registers and walks the boxes: this kernel does that for
a block of `BLOCK` rays (`FRAME_BLOCK` for a camera frame) of one cast, one box at a time,
carrying (nearest distance, list position). Before the slab test it tests the box's
world-axis bounding box (grown by a margin, with each ray's reciprocal direction computed
once): when no ray of the block enters it closer than its best hit so far, the block skips
the box. Camera pixels (in tiles: `sim.camera`) and neighbouring lidar beams are coherent,
so a block skips much of a list.

Two walks, each giving the same bits as the flat walk over every box in list order (of
equal distances, the first in the list), whatever rays share a block:

- **The tree**, for lists of at most `LONG_LIST` boxes (a 30 m tunnel's 61): groups of
  `GROUP` consecutive boxes (neighbours along the tunnel), groups of `GROUP` groups, at
  most two levels, each node with the world-axis box that holds its children's, walked in
  list order; a node no ray of the block enters before its best hit is skipped whole, so
  the boxes behind the sensor and beyond the walls it sees cost a few tests per level.
  The parameters and bounds are built per cast in its origin's frame (at most ~45 KB), so
  a bounds test is one multiply per corner.
- **The sweep**, for longer lists (a 600 m tunnel's 1,201, where the tree needed three
  levels and 35-42 node tests per block): groups of `GROUP` (`LONG_GROUP` for lidar
  scans) walked from the group of the box nearest the cast's origin forwards to the
  list's end, then backwards from the group before it. Each way stops as soon as no group
  left on it can come nearer the origin than the block's farthest best hit: per cast,
  each group carries the least distance from the origin to its bounds or any beyond it
  that way (a running minimum, 4 + L / group floats). A view down the tunnel walks the
  few groups it sees: 3.8 group tests per camera block and 17 per lidar block in a 600 m
  tunnel (`benchmarks.tree_counts`). The parameters and bounds are in world coordinates
  and shared by every cast of the list (~106 KB for 600 m, one array under vmap, where
  per-cast lists were 870 MB for 8,192 scans); a bounds entry is bound x inv - origin x
  inv. The stop costs a reduction per group, which made the sweep 0.74-0.78x the tree in
  a 30 m tunnel on an H200; it is 1.39x (frames) and 2.48x (scans) faster at 600 m
  (BENCHMARKS.md).

World-axis boxes replaced bounding spheres: a wall slab's sphere reaches past the tunnel's
axis, so a ray down the tunnel met every sphere it passed (on an H100 the boxes' walk was
1.30-1.42x faster in a 30 m tunnel: BENCHMARKS.md). (Sorting each cast's list nearest
first cost more than it saved; so did visiting the tree's children outwards from the
origin, by its index arithmetic.)

The arithmetic is `rays._box_hits`' (the same slab test, the same local frame), so the
distances agree with the XLA path to float32 rounding. Tests run the kernel in Pallas's
interpreter on the CPU against the XLA path; on a GPU `sim.rays` uses it by default
(`RAY_KERNEL`, `nearest_listed`).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jax import lax
from jax.experimental import pallas as pl
from jax.experimental.pallas import triton as pl_triton

from jaxheading._kernels import KERNELS, dispatch, kernel_setting

__all__ = ["RAY_KERNEL", "KERNELS", "nearest_listed", "cast_boxes", "BLOCK", "WARPS", "GROUP",
           "LONG_GROUP", "LONG_LIST", "FRAME_BLOCK", "FRAME_RAYS", "WALKS", "group_for",
           "tree_depth"]

# "auto" (the kernel on a GPU), "xla" or "pallas": jaxheading._kernels
RAY_KERNEL = kernel_setting("JAXHEADING_RAY_KERNEL")
# rays per program and its warps: of 32-256 rays and 1-8 warps, one warp of 32 was the
# fastest on an H200 for lidar scans in a 30 m tunnel; for camera frames (casts of
# FRAME_RAYS rays or more) one warp of 64, two rays per lane, was 1.05-1.17x faster on an
# H100 than 32 at 30 and 600 m (BENCHMARKS.md)
BLOCK, WARPS = 32, 1
FRAME_BLOCK, FRAME_RAYS = 64, 4096
# boxes per group (1: every box's bounds tested). Lists of at most LONG_LIST boxes walk the
# tree (at most two levels of GROUP); longer ones the sweep, in groups of LONG_GROUP for
# lidar-sized casts: by the count model (benchmarks.tree_counts), a 600 m tunnel's scans
# test 1.4x fewer bounds in 16s, its camera frames 1.4x fewer in 8s
GROUP, LONG_GROUP, LONG_LIST = 8, 16, 512
WALKS = ("tree", "sweep")
# growth of the tree's bounding boxes, relative to the corner's distance from the origin
# and in m; of the sweep's, relative to the list's largest world coordinate and in m (its
# bounds' entries are bound * inv - origin * inv); and the shrinking of the sweep's
# stopping distances (relative, m). Each is far above the float32 rounding of what it
# bounds (~1e-7 relative), so no ray that hits a box misses its bounds (module doc)
_LOCAL_SLACK = (1e-4, 1e-3)
_WORLD_SLACK = (1e-6, 1e-3)
_REACH_SLACK = (1e-5, 1e-3)
# the corners of a dead box's bounds: low above high, never entered
_DEAD = 1e30


def nearest_listed(box, cap, origin, dirs, precision, xla, kernel: str | None = None):
    """(distance, list position) (N,) of the nearest listed geom, the boxes at positions
    0 ... L - 1 and then the capsules `cap` (or None) at L ..., by the kernel or by `xla()`
    (the fused XLA test, same outputs), as `kernel` says (`jaxheading._kernels`; None:
    `RAY_KERNEL`)."""
    kernel = RAY_KERNEL if kernel is None else kernel
    run = lambda interpret: cast_boxes(*box, origin, dirs, precision, interpret, caps=cap)
    return dispatch("ray", kernel, run, xla)


def _params(first, rot, half, live, low, high):
    """(22, L) float32 per box: `first` (3: the tree's local origin, the sweep's centre),
    world-from-local rotation row-major (9), half sizes (3), live (1), then its grown
    world-axis bounds low (3) and high (3) (low above high for a dead box)."""
    low = jnp.where(live[:, None], low, _DEAD)
    high = jnp.where(live[:, None], high, -_DEAD)
    return jnp.concatenate(
        [first, rot.reshape(-1, 9), half, live[:, None].astype(jnp.float32), low, high],
        axis=-1).T


def _local_params(pos, rot, half, live, origin, precision, reach=None):
    """The tree's `_params`, in the cast's frame: local origins, and bounds from the origin
    (`reach` (K, 3) either way of the centre; None: the box's), each corner grown by
    `_LOCAL_SLACK` of its distance."""
    rel = pos - origin
    local_o = jnp.einsum("kji,kj->ki", rot, -rel, precision=precision)
    if reach is None:
        reach = jnp.einsum("kij,kj->ki", jnp.abs(rot), half, precision=precision)
    grow = lambda corner, side: corner + side * (jnp.abs(corner) * _LOCAL_SLACK[0]
                                                 + _LOCAL_SLACK[1])
    return _params(local_o, rot, half, live, grow(rel - reach, -1.0), grow(rel + reach, 1.0))


def _capsule_params(pos, rot, size, live, origin, precision):
    """`_local_params` for capsules (radius, half length) (C, 2), rows as the boxes'
    (the sizes in place of the half sizes, a 0 third) so one bounds test serves both: a
    capsule reaches |axis| x half length + radius either way of its centre."""
    reach = jnp.abs(rot[:, :, 2]) * size[:, 1:2] + size[:, 0:1]
    return _local_params(pos, rot, jnp.pad(size, ((0, 0), (0, 1))), live, origin, precision,
                         reach)


def _world_params(pos, rot, half, live, precision):
    """The sweep's `_params`, shared by every cast: centres, and world bounds grown by
    `_WORLD_SLACK` of the list's largest coordinate."""
    reach = jnp.einsum("kij,kj->ki", jnp.abs(rot), half, precision=precision)
    low, high = pos - reach, pos + reach
    extent = jnp.max(jnp.where(live[:, None], jnp.maximum(jnp.abs(low), jnp.abs(high)), 0.0))
    margin = extent * _WORLD_SLACK[0] + _WORLD_SLACK[1]
    return _params(pos, rot, half, live, low - margin, high + margin)


def _enclose(bounds, group):
    """(6, n / group) bounds, each holding `group` consecutive bounds of (6, n): low
    corner (3), high corner (3). A dead child's corners (low +_DEAD, high -_DEAD) drop out
    of the min and max; a node of dead children is dead."""
    low, high = bounds[:3].reshape(3, -1, group), bounds[3:].reshape(3, -1, group)
    return jnp.concatenate([jnp.min(low, -1), jnp.max(high, -1)])


def _padded(params, multiple):
    """`params` with dead boxes appended up to a multiple of `multiple`."""
    padded = -(-params.shape[1] // multiple) * multiple
    dead = jnp.zeros((22, padded - params.shape[1]), params.dtype)
    return jnp.concatenate([params, dead.at[16:19].set(_DEAD).at[19:22].set(-_DEAD)], axis=1)


def tree_depth(n: int, group: int) -> int:
    """Levels of bounds above n boxes: the fewest that leave at most `group` top nodes."""
    depth = 1
    while -(-n // group**depth) > group:
        depth += 1
    return depth


def group_for(n_boxes: int, n_rays: int) -> int:
    """Boxes per group for a cast of n_rays against n_boxes: `LONG_GROUP` for lidar-sized
    casts (under `FRAME_RAYS` rays) of lists the sweep walks, else `GROUP`."""
    return LONG_GROUP if n_rays < FRAME_RAYS and n_boxes > LONG_LIST else GROUP


def _tree(params, group):
    """`params` padded with dead boxes to whole top nodes, and the bounds of each level
    above the boxes, lowest first: level k's node i holds nodes (or boxes) i x group ...
    i x group + group - 1 of the level below (module doc)."""
    depth = tree_depth(params.shape[1], group)
    params = _padded(params, group**depth)
    levels = [_enclose(params[16:22], group)]
    for _ in range(depth - 1):
        levels.append(_enclose(levels[-1], group))
    return params, levels


def _cast_inputs(pos, live, bounds, origin, group):
    """The sweep's per-cast input (4 + groups,): its origin (3); the group of the live box
    whose centre is nearest it, where the walk starts; then per group the nearest any
    group's bounds come to the origin, over it and the groups beyond it on its side of the
    start (ahead: at or after; behind: at or before), shrunk by `_REACH_SLACK` so that
    rounding never puts a hit nearer than it. The walk each way stops at the first group
    whose value is beyond every ray's best hit (module doc)."""
    home = jnp.argmin(jnp.where(live, jnp.sum((pos - origin) ** 2, -1), jnp.inf)) // group
    gap = jnp.maximum(jnp.maximum(bounds[:3] - origin[:, None], origin[:, None] - bounds[3:]),
                      0.0)
    dist = jnp.sqrt(jnp.sum(gap * gap, 0))
    dist = dist * (1 - _REACH_SLACK[0]) - _REACH_SLACK[1]
    dist = jnp.where(jnp.all(bounds[:3] <= bounds[3:], 0), dist, jnp.inf)  # dead: never
    ahead = jnp.arange(dist.shape[0]) >= home
    reach = jnp.where(ahead, lax.cummin(dist, reverse=True), lax.cummin(dist))
    # the start is exact as a float32 below 2**24 groups
    return jnp.concatenate([origin, home.astype(jnp.float32)[None], reach])


def safe_divisor(v):
    """v with |v| >= 1e-12 (sign kept), so a slab divisor is never 0 (here and in
    `rays._box_hits`)."""
    return jnp.where(jnp.abs(v) < 1e-12, jnp.where(v < 0, -1e-12, 1e-12), v)


def closest_root(tc, miss2, radius, a=1.0):
    """First t >= 0 where a ray meets a circle/sphere (inf if none), from the closest
    approach: parameter tc and squared miss distance miss2, a = |v|^2 in the plane.

    Working from the closest-approach point, not from b^2 - a c, keeps a far thin pipe
    exact in float32: at 40 m the textbook discriminant cancels to ~1e-4 and invents hits.
    """
    h2 = radius * radius - miss2
    half_chord = jnp.sqrt(jnp.maximum(h2, 0.0) / a)
    t = jnp.where(tc - half_chord >= 0, tc - half_chord, tc + half_chord)
    return jnp.where((h2 >= 0) & (t >= 0), t, jnp.inf)


def capsule_distance(o, v, radius, half):
    """Distance to a capsule of axis z (cylinder side or end spheres; inf: miss) along
    rays from o (3 components) in its frame, local directions v (3): MuJoCo's test, on
    whatever shapes broadcast (here per block, in `rays._capsule_hits` rays x capsules)."""
    (ox, oy, oz), (vx, vy, vz) = o, v
    # side: the ray's xy projection against the circle of radius r, |z| <= half at the hit
    a_xy = jnp.maximum(vx * vx + vy * vy, 1e-12)
    tc = -(ox * vx + oy * vy) / a_xy
    mx, my = ox + tc * vx, oy + tc * vy
    t_side = closest_root(tc, mx * mx + my * my, radius, a_xy)
    hits = jnp.where(jnp.abs(oz + t_side * vz) <= half, t_side, jnp.inf)
    for end in (-1.0, 1.0):  # the end spheres, centred at z = end * half
        ez = oz - end * half
        tc = -(ox * vx + oy * vy + ez * vz)
        mx, my, mz = ox + tc * vx, oy + tc * vy, ez + tc * vz
        hits = jnp.minimum(hits, closest_root(tc, mx * mx + my * my + mz * mz, radius))
    return hits


def _slab_span(p, dx, dy, dz, local_o):
    """(near, far) of the rays through the box whose parameters p(row) gives, with the
    rays' origin local_o(axis) in its frame: the slab test of `rays._box_hits`."""
    near = far = None
    for a in range(3):
        d = dx * p(3 + a) + dy * p(6 + a) + dz * p(9 + a)
        inv_local = 1.0 / safe_divisor(d)
        t1 = (-p(12 + a) - local_o(a)) * inv_local
        t2 = (p(12 + a) - local_o(a)) * inv_local
        lo, hi = jnp.minimum(t1, t2), jnp.maximum(t1, t2)
        near = lo if near is None else jnp.maximum(near, lo)
        far = hi if far is None else jnp.minimum(far, hi)
    return near, far


def _bounds_span(ref, row, col, inv, o_inv=None):
    """(near, far) of the rays through the world-axis box of corners ref[row:row + 3, col]
    and ref[row + 3:row + 6, col]: from the origin, or world ones less o_inv."""
    near = far = None
    for a in range(3):
        t1, t2 = ref[row + a, col] * inv[a], ref[row + 3 + a, col] * inv[a]
        if o_inv is not None:
            t1, t2 = t1 - o_inv[a], t2 - o_inv[a]
        lo, hi = jnp.minimum(t1, t2), jnp.maximum(t1, t2)
        near = lo if near is None else jnp.maximum(near, lo)
        far = hi if far is None else jnp.minimum(far, hi)
    return near, far


def _any(mask):
    return jnp.max(mask.astype(jnp.int32)) > 0  # Triton lowers no reduce_or


def _enters(ref, row, col, inv, best):
    """Does any ray of the block enter the bounds ref[row:row + 6, col] (from the origin)
    ahead, before its best hit so far? A dead box's low corner is above its high one."""
    near, far = _bounds_span(ref, row, col, inv)
    meets = (far >= jnp.maximum(near, 0.0)) & (near < best)
    live = ref[row, col] <= ref[row + 3, col]
    return _any(meets) & live


def _capsule_walk(q_ref, dx, dy, dz, inv, carry, first):
    """After the boxes: each capsule of `_capsule_params` q_ref whose bounds a ray of the
    block enters before its best hit, at list position first + j. A hit replaces only a
    strictly nearer one, so of equal distances a box, then the first capsule, wins: the
    flat walk's answer."""
    def test(j, carry):
        best, col = carry
        q = lambda r: q_ref[r, j]
        v = [dx * q(3 + a) + dy * q(6 + a) + dz * q(9 + a) for a in range(3)]
        t = capsule_distance([q(a) for a in range(3)], v, q(12), q(13))
        better = (q(15) > 0) & (t < best)
        return jnp.where(better, t, best), jnp.where(better, first + j, col)

    visit = lambda j, c: lax.cond(_enters(q_ref, 16, j, inv, c[0]), lambda: test(j, c),
                                  lambda: c)
    return lax.fori_loop(0, q_ref.shape[1], visit, carry)


def _tree_kernel(dx_ref, dy_ref, dz_ref, p_ref, *refs, group, skip, box_bounds, caps):
    """The tree walk (module doc), in list order, on `_local_params`; then the capsules
    (the last input) from list position `caps` (None: none)."""
    *level_refs, t_ref, c_ref = refs
    q_ref = level_refs.pop() if caps is not None else None
    dx, dy, dz = dx_ref[...], dy_ref[...], dz_ref[...]
    inv = [1.0 / safe_divisor(d) for d in (dx, dy, dz)]  # for every bounds test

    def slab(i, best, col):
        p = lambda r: p_ref[r, i]
        near, far = _slab_span(p, dx, dy, dz, p)
        t = jnp.where(near >= 0, near, far)
        better = (far >= jnp.maximum(near, 0.0)) & (p(15) > 0) & (t < best)
        return jnp.where(better, t, best), jnp.where(better, i, col)

    met = lambda ref, row, col, best: _enters(ref, row, col, inv, best)

    def box(i, carry):
        if not (skip and box_bounds):
            return slab(i, *carry)
        return lax.cond(met(p_ref, 16, i, carry[0]), lambda: slab(i, *carry),
                        lambda: carry)

    def node(level, i, carry):
        """Box i (level 0), or node i of a level of bounds: its children unless no ray
        of the block enters its bounds before its best hit."""
        if level == 0:
            return box(i, carry)
        children = lambda: lax.fori_loop(
            0, group, lambda j, c: node(level - 1, i * group + j, c), carry)
        return lax.cond(met(level_refs[level - 1], 0, i, carry[0]), children, lambda: carry)

    init = (jnp.full(dx.shape, jnp.inf, jnp.float32), jnp.zeros(dx.shape, jnp.int32))
    top = len(level_refs)
    n_top = (level_refs[-1] if top else p_ref).shape[1]
    best, col = lax.fori_loop(0, n_top, lambda i, c: node(top, i, c), init)
    if caps is not None:
        best, col = _capsule_walk(q_ref, dx, dy, dz, inv, (best, col), caps)
    t_ref[...] = best
    c_ref[...] = col


def _sweep_kernel(c_ref, p_ref, g_ref, dx_ref, dy_ref, dz_ref, *refs, group, box_bounds,
                  stops, caps):
    """The sweep (module doc), from the origin's group each way, on `_world_params`; then
    the capsules (the last input) from list position `caps` (None: none)."""
    *q_ref, t_ref, col_ref = refs
    o = [c_ref[a] for a in range(3)]  # the cast's origin, shared by the block
    start = c_ref[3].astype(jnp.int32)
    n_groups = g_ref.shape[1]
    dx, dy, dz = dx_ref[...], dy_ref[...], dz_ref[...]
    inv = [1.0 / safe_divisor(d) for d in (dx, dy, dz)]  # for every bounds test
    o_inv = [o[a] * inv[a] for a in range(3)]  # a world bound's entry: bound * inv - o_inv

    def slab(i, best, col):
        p = lambda r: p_ref[r, i]
        rel = [o[j] - p(j) for j in range(3)]
        local_o = [rel[0] * p(3 + a) + rel[1] * p(6 + a) + rel[2] * p(9 + a) for a in range(3)]
        near, far = _slab_span(p, dx, dy, dz, local_o.__getitem__)
        t = jnp.where(near >= 0, near, far)
        # the nearest, and of equal distances the first in the list: the flat walk's
        # answer in whatever order the boxes come
        first = (t < best) | ((t == best) & (i < col))
        better = (far >= jnp.maximum(near, 0.0)) & (p(15) > 0) & first
        return jnp.where(better, t, best), jnp.where(better, i, col)

    def met(ref, row, col, best):
        """Might any ray of the block meet something inside the bounds ref[row:row + 6,
        col] ahead, no farther than its best hit so far (ties kept)?"""
        near, far = _bounds_span(ref, row, col, inv, o_inv)
        ahead = jnp.maximum(near, 0.0)
        meets = (far >= ahead) & (ahead <= best)
        live = ref[row, col] <= ref[row + 3, col]
        return _any(meets) & live

    def box(i, carry):
        if not box_bounds:
            return slab(i, *carry)
        return lax.cond(met(p_ref, 16, i, carry[0]), lambda: slab(i, *carry),
                        lambda: carry)

    def group_of(g, carry):
        """The boxes of group g, unless no ray of the block enters its bounds before its
        best hit."""
        if group == 1:
            return box(g, carry)
        boxes = lambda: lax.fori_loop(g * group, g * group + group, box, carry)
        return lax.cond(met(g_ref, 0, g, carry[0]), boxes, lambda: carry)

    def walk(first, step, end, carry):
        """Groups first, first + step, ... short of end, until the nearest that group or
        any beyond it can come is farther than the block's farthest best hit."""
        def more(c):
            g, (best, _) = c
            if not stops:
                return g != end
            reach = c_ref[4 + jnp.clip(g, 0, n_groups - 1)]
            return (g != end) & (reach <= jnp.max(best))

        return lax.while_loop(more, lambda c: (c[0] + step, group_of(c[0], c[1])),
                              (first, carry))[1]

    init = (jnp.full(dx.shape, jnp.inf, jnp.float32), jnp.zeros(dx.shape, jnp.int32))
    best, col = walk(start - 1, -1, -1, walk(start, 1, n_groups, init))
    if caps is not None:
        best, col = _capsule_walk(q_ref[0], dx, dy, dz, inv, (best, col), caps)
    t_ref[...] = best
    col_ref[...] = col


def _call(kernel, before, after, dirs, block, warps, interpret):
    """`kernel` over blocks of `block` rays of `dirs`: its arguments are the arrays
    `before` (whole), the rays' x, y and z (a block each), the arrays `after` (whole),
    then its outputs (distance, list position) for the block."""
    n = dirs.shape[0]
    padded = -(-n // block) * block
    d = jnp.pad(dirs, ((0, padded - n), (0, 0)), constant_values=1.0)
    ray = pl.BlockSpec((block,), lambda b: (b,))
    whole = lambda a: pl.BlockSpec(a.shape, lambda b: (0,) * a.ndim)
    t, c = pl.pallas_call(
        kernel, grid=(padded // block,),
        in_specs=[*map(whole, before), ray, ray, ray, *map(whole, after)],
        out_specs=[ray, ray],
        out_shape=[jax.ShapeDtypeStruct((padded,), jnp.float32),
                   jax.ShapeDtypeStruct((padded,), jnp.int32)],
        interpret=interpret,
        compiler_params=pl_triton.CompilerParams(num_warps=warps),  # Triton, not Mosaic
    )(*before, d[:, 0], d[:, 1], d[:, 2], *after)
    return t[:n], c[:n]


@functools.partial(jax.jit, static_argnames=("precision", "interpret", "block", "warps", "skip",
                                             "group", "box_bounds", "walk", "from_start",
                                             "stops"))
def _run(pos, rot, half, live, origin, dirs, caps, precision, interpret, block, warps, skip,
         group, box_bounds, walk, from_start, stops):
    # the capsules' parameters are the last input, from list position `first` (None: none)
    q = [] if caps is None else [_capsule_params(*caps, origin, precision)]
    first = pos.shape[0] if q else None
    if walk == "tree" or not skip:
        params = _local_params(pos, rot, half, live, origin, precision)
        params, levels = _tree(params, group) if skip and group > 1 else (params, [])
        kernel = functools.partial(_tree_kernel, group=group, skip=skip,
                                   box_bounds=box_bounds, caps=first)
        return _call(kernel, [], [params, *levels, *q], dirs, block, warps, interpret)
    params = _padded(_world_params(pos, rot, half, live, precision), group)
    bounds = _enclose(params[16:22], group)
    cast = _cast_inputs(pos, live, bounds, origin, group)
    if from_start:  # the walk from the list's first group (benchmarks.raycast compares)
        cast = cast.at[3].set(0.0)
    kernel = functools.partial(_sweep_kernel, group=group, box_bounds=box_bounds, stops=stops,
                               caps=first)
    return _call(kernel, [cast, params, bounds], q, dirs, block, warps, interpret)


def cast_boxes(pos, rot, half, live, origin, dirs, precision, interpret=None, *, caps=None,
               block=None, warps=WARPS, skip=True, group=None, box_bounds=True, walk=None,
               from_start=False, stops=True):
    """(N,) distance to the nearest of L boxes (inf: none) and its position in the list,
    for unit rays `dirs` (N, 3) from `origin` (3,); boxes as `rays._box_hits` (shared by
    all rays). `caps` (pos, rot, size, live) of C capsules as `rays._capsule_hits`, or
    None: after the walk each capsule is tested (skipped by its bounds like a box) at list
    position L + its index. `walk` (`WALKS`; None: the tree for lists of at most `LONG_LIST` boxes,
    else the sweep). `interpret` None: Pallas's interpreter unless the default backend is
    a GPU (`nearest_box` decides per platform instead). `block` (None: `BLOCK`, or
    `FRAME_BLOCK` for casts of `FRAME_RAYS` or more), `warps`, `skip` (the bounds tests;
    without them every box in list order), `group` (None: `GROUP` for the tree,
    `group_for` the cast for the sweep), `box_bounds` (the boxes' own bounds tests, below
    their node's), `from_start` and `stops` (the sweep from the list's first group, and
    its stopping distances) are there for `benchmarks.raycast` to compare."""
    if interpret is None:
        interpret = jax.default_backend() != "gpu"
    if block is None:
        block = BLOCK if dirs.shape[0] < FRAME_RAYS else FRAME_BLOCK
    if walk is None:
        walk = "tree" if pos.shape[0] <= LONG_LIST else "sweep"
    if walk not in WALKS:
        raise ValueError(f"walk {walk!r}: expected one of {WALKS}")
    if group is None:
        group = GROUP if walk == "tree" else group_for(pos.shape[0], dirs.shape[0])
    if caps is not None and caps[0].shape[0] == 0:
        caps = None
    return _run(pos, rot, half, live, origin.astype(jnp.float32), dirs, caps, precision,
                interpret, block, warps, skip, group, box_bounds, walk, from_start, stops)
