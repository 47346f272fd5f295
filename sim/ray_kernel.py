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

The list is cut into groups of `GROUP` consecutive boxes (neighbours along the tunnel;
`LONG_GROUP` for lidar scans of long lists), each with the world-axis box that holds its
boxes; a group that no ray of the block enters before its best hit is skipped whole. The
block walks the groups from the one whose box is nearest the cast's origin, forwards to
the list's end, then backwards from the group before it. Each way stops as soon as no
group left on it can come nearer the origin than the block's farthest best hit: per cast,
each group carries the least distance from the origin to its bounds or to any beyond it
that way (a running minimum, computed once per cast). So a frame's view down a 600 m
tunnel walks the few groups it sees, not the whole list: by the count model
(`benchmarks.tree_counts`), 3.8 group tests per camera block and 17 per lidar block in a
600 m tunnel, where a tree of bounds walked from the list's start needed 35-42. Of equal
distances the first in the list wins, and a skipped group or a stop drops only boxes that
could not hold a nearer hit, so the walk gives the same bits as the flat one in list
order, whatever rays share a block. World-axis boxes replaced bounding spheres: a wall
slab's sphere reaches past the tunnel's axis, so a ray down the tunnel met every sphere
it passed (on an H100 the boxes' walk was 1.30-1.42x faster in a 30 m tunnel:
BENCHMARKS.md). (Sorting each cast's list nearest first cost more than it saved.)

The boxes' parameters and bounds are in world coordinates, and a cast's own input is its
origin, its start and its stopping distances (4 + L / group floats): under vmap over casts
of one list, every cast reads the same ~100 KB for a 600 m tunnel, where a list built per
cast from its origin was ~100 KB per cast (870 MB for 8,192 scans), read from memory.

The arithmetic is `rays._box_hits`' (the same slab test, the same local frame), so the
distances agree with the XLA path to float32 rounding. Tests run the kernel in Pallas's
interpreter on the CPU against the XLA path; on a GPU `sim.rays` uses it by default
(`RAY_KERNEL`, `nearest_box`).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jax import lax
from jax.experimental import pallas as pl
from jax.experimental.pallas import triton as pl_triton

from jaxheading._kernels import KERNELS, dispatch, kernel_setting

__all__ = ["RAY_KERNEL", "KERNELS", "nearest_box", "cast_boxes", "BLOCK", "WARPS", "GROUP",
           "LONG_GROUP", "LONG_LIST", "FRAME_BLOCK", "FRAME_RAYS", "group_for"]

# "auto" (the kernel on a GPU), "xla" or "pallas": jaxheading._kernels
RAY_KERNEL = kernel_setting("JAXHEADING_RAY_KERNEL")
# rays per program and its warps: of 32-256 rays and 1-8 warps, one warp of 32 was the
# fastest on an H200 for lidar scans in a 30 m tunnel; for camera frames (casts of
# FRAME_RAYS rays or more) one warp of 64, two rays per lane, was 1.05-1.17x faster on an
# H100 than 32 at 30 and 600 m (BENCHMARKS.md)
BLOCK, WARPS = 32, 1
FRAME_BLOCK, FRAME_RAYS = 64, 4096
# boxes per group of the walk (1: every box's bounds tested), and for lidar-sized casts of
# lists over LONG_LIST boxes: by the count model (benchmarks.tree_counts), a 600 m tunnel's
# scans test 1.4x fewer bounds in groups of 16, its camera frames 1.4x fewer in groups of
# 8, and in a 30 m tunnel 8 beats 16 for both (on an H100, 16 was 1.07-1.12x slower there)
GROUP, LONG_GROUP, LONG_LIST = 8, 16, 512
# growth of the bounding boxes, relative to the list's largest world coordinate and in m:
# far above the float32 rounding of the corners, of a bound's entry from the origin
# (bound * inv - origin * inv) and of the distances (~1e-7 relative, in the kernel's
# arithmetic), so no ray that hits a box misses its bounds, for origins and ranges within
# a few thousand times the list's extent; and the shrinking of the walk's stopping
# distances (relative, m), far above their own rounding
_BOUND_SLACK = (1e-6, 1e-3)
_REACH_SLACK = (1e-5, 1e-3)
# the corners of a dead box's bounds: low above high, never entered
_DEAD = 1e30


def nearest_box(box, origin, dirs, precision, xla, kernel: str | None = None):
    """(distance, list position) (N,) of the nearest listed box, by the kernel or by
    `xla()` (the fused XLA test, same outputs), as `kernel` says (`jaxheading._kernels`;
    None: `RAY_KERNEL`)."""
    kernel = RAY_KERNEL if kernel is None else kernel
    run = lambda interpret: cast_boxes(*box, origin, dirs, precision, interpret)
    return dispatch("ray", kernel, run, xla)


def _box_params(pos, rot, half, live, precision):
    """(22, L) float32 per box, in world coordinates and shared by every cast: centre
    (3), world-from-local rotation row-major (9), half sizes (3), live (1), then its
    world-axis bounds grown by `_BOUND_SLACK`: low corner (3), high corner (3) (low above
    high for a dead box)."""
    reach = jnp.einsum("kij,kj->ki", jnp.abs(rot), half, precision=precision)
    low, high = pos - reach, pos + reach
    extent = jnp.max(jnp.where(live[:, None], jnp.maximum(jnp.abs(low), jnp.abs(high)), 0.0))
    margin = extent * _BOUND_SLACK[0] + _BOUND_SLACK[1]
    low = jnp.where(live[:, None], low - margin, _DEAD)
    high = jnp.where(live[:, None], high + margin, -_DEAD)
    return jnp.concatenate(
        [pos, rot.reshape(-1, 9), half, live[:, None].astype(jnp.float32), low, high],
        axis=-1).T


def group_for(n_boxes: int, n_rays: int) -> int:
    """Boxes per group of the walk: `LONG_GROUP` for lidar-sized casts (under
    `FRAME_RAYS` rays) of lists over `LONG_LIST` boxes, else `GROUP`."""
    return LONG_GROUP if n_rays < FRAME_RAYS and n_boxes > LONG_LIST else GROUP


def _groups(params, group):
    """`params` padded with dead boxes to whole groups, and each group's bounds (6, n /
    group): low corner (3), high corner (3). A dead box's corners (low +_DEAD, high
    -_DEAD) drop out of the min and max; a group of dead boxes is dead."""
    padded = -(-params.shape[1] // group) * group
    dead = jnp.zeros((22, padded - params.shape[1]), params.dtype)
    dead = dead.at[16:19].set(_DEAD).at[19:22].set(-_DEAD)
    params = jnp.concatenate([params, dead], axis=1)
    low, high = params[16:19].reshape(3, -1, group), params[19:22].reshape(3, -1, group)
    return params, jnp.concatenate([jnp.min(low, -1), jnp.max(high, -1)])


def _cast_inputs(pos, live, bounds, origin, group):
    """The cast's own kernel input (4 + groups,): its origin (3); the group of the live box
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


def _kernel(c_ref, p_ref, g_ref, dx_ref, dy_ref, dz_ref, t_ref, col_ref, *, group, skip,
            box_bounds, relative, stops):
    o = [c_ref[a] for a in range(3)]  # the cast's origin, shared by the block
    start = c_ref[3].astype(jnp.int32)
    n_groups = g_ref.shape[1]
    dx, dy, dz = dx_ref[...], dy_ref[...], dz_ref[...]
    inv = [1.0 / safe_divisor(d) for d in (dx, dy, dz)]  # for every bounds test
    # a world bound's entry: bound * inv - o_inv; relative bounds (from the origin) need none
    o_inv = None if relative else [o[a] * inv[a] for a in range(3)]

    def slab(i, best, col):
        p = lambda r: p_ref[r, i]
        rel = [o[j] - p(j) for j in range(3)]
        near = far = None
        for a in range(3):  # the slab test of rays._box_hits, axis by axis
            local_o = rel[0] * p(3 + a) + rel[1] * p(6 + a) + rel[2] * p(9 + a)
            d = dx * p(3 + a) + dy * p(6 + a) + dz * p(9 + a)
            inv_local = 1.0 / safe_divisor(d)
            t1 = (-p(12 + a) - local_o) * inv_local
            t2 = (p(12 + a) - local_o) * inv_local
            lo, hi = jnp.minimum(t1, t2), jnp.maximum(t1, t2)
            near = lo if near is None else jnp.maximum(near, lo)
            far = hi if far is None else jnp.minimum(far, hi)
        t = jnp.where(near >= 0, near, far)
        # the nearest, and of equal distances the first in the list: the flat walk's
        # answer in whatever order the boxes come
        first = (t < best) | ((t == best) & (i < col))
        better = (far >= jnp.maximum(near, 0.0)) & (p(15) > 0) & first
        return jnp.where(better, t, best), jnp.where(better, i, col)

    def met(ref, row, col, best):
        """Might any ray of the block meet something inside the world-axis box of corners
        ref[row:row + 3, col] and ref[row + 3:row + 6, col] ahead, no farther than its best
        hit so far? The slab test on the world axes; a dead box's low corner is above its
        high one."""
        near = far = None
        for a in range(3):
            t1, t2 = ref[row + a, col] * inv[a], ref[row + 3 + a, col] * inv[a]
            if o_inv is not None:
                t1, t2 = t1 - o_inv[a], t2 - o_inv[a]
            lo, hi = jnp.minimum(t1, t2), jnp.maximum(t1, t2)
            near = lo if near is None else jnp.maximum(near, lo)
            far = hi if far is None else jnp.minimum(far, hi)
        ahead = jnp.maximum(near, 0.0)
        meets = (far >= ahead) & (ahead <= best)
        live = ref[row, col] <= ref[row + 3, col]
        return (jnp.max(meets.astype(jnp.int32)) > 0) & live  # Triton lowers no reduce_or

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
    if skip:
        best, col = walk(start - 1, -1, -1, walk(start, 1, n_groups, init))
    else:  # every box, in list order
        best, col = lax.fori_loop(0, p_ref.shape[1], lambda i, c: slab(i, *c), init)
    t_ref[...] = best
    col_ref[...] = col


@functools.partial(jax.jit, static_argnames=("precision", "interpret", "block", "warps", "skip",
                                             "group", "box_bounds", "from_start", "relative",
                                             "stops"))
def _run(pos, rot, half, live, origin, dirs, precision, interpret, block, warps, skip, group,
         box_bounds, from_start, relative, stops):
    params, bounds = _groups(_box_params(pos, rot, half, live, precision), group)
    cast = _cast_inputs(pos, live, bounds, origin, group)
    if from_start:  # the walk from the list's first group (benchmarks.raycast compares)
        cast = cast.at[3].set(0.0)
    if relative:  # the bounds from the origin, per cast (a dead box's stay apart)
        o = origin[:, None]
        params = params.at[16:19].add(-o).at[19:22].add(-o)
        bounds = jnp.concatenate([bounds[:3] - o, bounds[3:] - o])
    n = dirs.shape[0]
    padded = -(-n // block) * block
    d = jnp.pad(dirs, ((0, padded - n), (0, 0)), constant_values=1.0)
    ray = pl.BlockSpec((block,), lambda b: (b,))
    whole = lambda a: pl.BlockSpec(a.shape, lambda b: (0,) * a.ndim)
    t, c = pl.pallas_call(
        functools.partial(_kernel, group=group, skip=skip, box_bounds=box_bounds,
                          relative=relative, stops=stops),
        grid=(padded // block,),
        in_specs=[whole(cast), whole(params), whole(bounds), ray, ray, ray],
        out_specs=[ray, ray],
        out_shape=[jax.ShapeDtypeStruct((padded,), jnp.float32),
                   jax.ShapeDtypeStruct((padded,), jnp.int32)],
        interpret=interpret,
        compiler_params=pl_triton.CompilerParams(num_warps=warps),  # Triton, not Mosaic
    )(cast, params, bounds, d[:, 0], d[:, 1], d[:, 2])
    return t[:n], c[:n]


def cast_boxes(pos, rot, half, live, origin, dirs, precision, interpret=None, *,
               block=None, warps=WARPS, skip=True, group=None, box_bounds=True,
               from_start=False, relative=None, stops=True):
    """(N,) distance to the nearest of L boxes (inf: none) and its position in the list,
    for unit rays `dirs` (N, 3) from `origin` (3,); boxes as `rays._box_hits` (shared by
    all rays). `interpret` None: Pallas's interpreter unless the default backend is a GPU
    (`nearest_box` decides per platform instead). `block` (None: `BLOCK`, or
    `FRAME_BLOCK` for casts of `FRAME_RAYS` or more), `warps`, `skip` (the bounds tests
    and the walk's stops; without them every box in list order), `group` (None:
    `group_for` the cast), `box_bounds` (the boxes' own bounds tests, below their
    group's), `from_start` (the walk from the list's first group, not the origin's),
    `relative` (None: lists of at most `LONG_LIST` boxes; the bounds taken from the
    origin per cast, so a bounds test is one multiply per corner) and `stops` (the walk's
    stopping distances) are there for `benchmarks.raycast` to compare. Otherwise the
    boxes' parameters do not depend on the origin: under vmap over casts of one list they
    are one array that every cast reads."""
    if interpret is None:
        interpret = jax.default_backend() != "gpu"
    if block is None:
        block = BLOCK if dirs.shape[0] < FRAME_RAYS else FRAME_BLOCK
    if group is None:
        group = group_for(pos.shape[0], dirs.shape[0])
    if relative is None:
        relative = pos.shape[0] <= LONG_LIST
    return _run(pos, rot, half, live, origin.astype(jnp.float32), dirs, precision, interpret,
                block, warps, skip, group, box_bounds, from_start, relative, stops)
