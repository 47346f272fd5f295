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

The list is walked as a tree of bounding boxes over its order (neighbours along the
tunnel): groups of `GROUP` consecutive boxes, groups of `GROUP` groups and so on, up to at
most `GROUP` top nodes (one level for a 30 m tunnel's 61 boxes); a list that would need
more than two levels uses groups of `LONG_GROUP` (two levels for a 600 m tunnel's 1,201).
Each node's box holds its children's; a node no ray of the block enters before its best
hit is skipped whole, so the boxes behind the sensor and beyond the walls it sees cost a
few tests per level, not one per box, and a whole tunnel can be one list. Each node's
children are visited outwards from the list position of the box nearest the cast's
origin, so a lidar beam looking back meets the walls behind it before the far end of the
tunnel (a 600 m scan's count model: 1.7x fewer tests; `benchmarks.tree_counts`). Of equal
distances the first in the list wins, and a box inside a skipped node could not have
passed its own test, so the walk gives the same bits as the flat one in list order,
whatever rays share a block. World-axis boxes replaced bounding spheres: a wall slab's
sphere reaches past the tunnel's axis, so a ray down the tunnel met every sphere it
passed (on an H100 the boxes' walk is 1.30-1.42x faster in a 30 m tunnel: BENCHMARKS.md).
(Sorting each cast's list nearest first, to end the walk early, cost more than it saved.)

The boxes' parameters and bounds are in world coordinates, and the cast's origin is the
kernel's input: under vmap over casts of one list, every cast reads the same ~100 KB for
a 600 m tunnel, which the caches hold, where a list built per cast from its origin was
~100 KB per cast (100 MB for 1,024 frames) read from memory.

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
           "LONG_GROUP", "FRAME_BLOCK", "FRAME_RAYS", "tree_depth", "group_for"]

# "auto" (the kernel on a GPU), "xla" or "pallas": jaxheading._kernels
RAY_KERNEL = kernel_setting("JAXHEADING_RAY_KERNEL")
# rays per program and its warps: of 32-256 rays and 1-8 warps, one warp of 32 was the
# fastest on an H200 for lidar scans in a 30 m tunnel; for camera frames (casts of
# FRAME_RAYS rays or more) one warp of 64, two rays per lane, was 1.05-1.17x faster on an
# H100 than 32 at 30 and 600 m (BENCHMARKS.md)
BLOCK, WARPS = 32, 1
FRAME_BLOCK, FRAME_RAYS = 64, 4096
# children per node of the tree walk (1: no tree, every box's bounding box is tested), and
# for lists that GROUP would stack more than two levels deep: each level adds node tests
# along every ray, and on an H100 a 600 m tunnel's 1,201 boxes walked 1.24x (lidar) and
# 1.35x (camera) faster in two levels of 16 than in three of 8, a 30 m one's 61 boxes
# 1.07-1.12x slower in one of 16 than in one of 8 (BENCHMARKS.md)
GROUP, LONG_GROUP = 8, 16
# growth of a bounding box, relative to its corner's world coordinates and in m, and of each
# ray's span through one relative to its distances: far above the float32 rounding of the
# corners, of their offsets from the origin and of the distances (~1e-7 relative), so no
# ray that hits a box misses its bounds, from any origin at any range (module doc)
_BOUND_SLACK = (1e-6, 1e-3)
_SPAN_SLACK = 1e-5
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
    low, high = _grow(pos - reach, -1.0), _grow(pos + reach, 1.0)
    low = jnp.where(live[:, None], low, _DEAD)
    high = jnp.where(live[:, None], high, -_DEAD)
    return jnp.concatenate(
        [pos, rot.reshape(-1, 9), half, live[:, None].astype(jnp.float32), low, high],
        axis=-1).T


def _grow(corner, side):
    return corner + side * (jnp.abs(corner) * _BOUND_SLACK[0] + _BOUND_SLACK[1])


def _home(pos, live, origin):
    """The list position of the live box whose centre is nearest `origin`: where the walk
    starts (module doc)."""
    return jnp.argmin(jnp.where(live, jnp.sum((pos - origin) ** 2, -1), jnp.inf))


def _outward(k, lo, n, c0):
    """The k-th (0 <= k < n) of the indices lo ... lo + n - 1 outwards from c0 (clipped
    into them): c0, c0 + 1, c0 - 1, c0 + 2, ... while both sides last, then the rest of
    the longer side. A bijection of k, in integer scalar arithmetic."""
    c = jnp.clip(c0, lo, lo + n - 1)
    left, right = c - lo, lo + n - 1 - c
    m = jnp.minimum(left, right)
    alternate = jnp.where((k & 1) == 1, c + ((k + 1) >> 1), c - (k >> 1))
    rest = jnp.where(right > left, c + (k - m), c - (k - m))
    return jnp.where(k <= 2 * m, alternate, rest)


def _enclose(bounds, group):
    """(6, n / group) bounds, each holding `group` consecutive bounds of (6, n): low
    corner (3), high corner (3). A dead child's corners (low +_DEAD, high -_DEAD) drop out
    of the min and max; a node of dead children is dead."""
    low, high = bounds[:3].reshape(3, -1, group), bounds[3:].reshape(3, -1, group)
    return jnp.concatenate([jnp.min(low, -1), jnp.max(high, -1)])


def tree_depth(n: int, group: int) -> int:
    """Levels of bounds above n boxes: the fewest that leave at most `group` top nodes."""
    depth = 1
    while -(-n // group**depth) > group:
        depth += 1
    return depth


def group_for(n: int) -> int:
    """Children per node of the tree over a list of n boxes: `GROUP`, or `LONG_GROUP`
    where `GROUP` would need more than two levels."""
    return GROUP if tree_depth(n, GROUP) <= 2 else LONG_GROUP


def _tree(params, group):
    """`params` padded with dead boxes to whole top nodes, and the bounds of each level
    above the boxes, lowest first: level k's node i holds nodes (or boxes) i x group ...
    i x group + group - 1 of the level below (module doc)."""
    depth = tree_depth(params.shape[1], group)
    padded = -(-params.shape[1] // group**depth) * group**depth
    dead = jnp.zeros((22, padded - params.shape[1]), params.dtype)
    dead = dead.at[16:19].set(_DEAD).at[19:22].set(-_DEAD)
    params = jnp.concatenate([params, dead], axis=1)
    levels = [_enclose(params[16:22], group)]
    for _ in range(depth - 1):
        levels.append(_enclose(levels[-1], group))
    return params, levels


def safe_divisor(v):
    """v with |v| >= 1e-12 (sign kept), so a slab divisor is never 0 (here and in
    `rays._box_hits`)."""
    return jnp.where(jnp.abs(v) < 1e-12, jnp.where(v < 0, -1e-12, 1e-12), v)


def _kernel(o_ref, dx_ref, dy_ref, dz_ref, p_ref, *refs, group, skip, box_bounds, outward):
    *level_refs, t_ref, c_ref = refs
    o = [o_ref[a] for a in range(3)]  # the cast's origin, shared by the block
    home = o_ref[3].astype(jnp.int32)
    dx, dy, dz = dx_ref[...], dy_ref[...], dz_ref[...]
    inv = [1.0 / safe_divisor(d) for d in (dx, dy, dz)]  # for every bounds test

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
        hit so far? The slab test on the world axes, its span widened by `_SPAN_SLACK`; a
        dead box's low corner is above its high one."""
        near = far = None
        for a in range(3):
            t1 = (ref[row + a, col] - o[a]) * inv[a]
            t2 = (ref[row + 3 + a, col] - o[a]) * inv[a]
            lo, hi = jnp.minimum(t1, t2), jnp.maximum(t1, t2)
            near = lo if near is None else jnp.maximum(near, lo)
            far = hi if far is None else jnp.minimum(far, hi)
        ahead = jnp.maximum(near, 0.0)
        meets = (far * (1 + _SPAN_SLACK) >= ahead) & (ahead <= best * (1 + _SPAN_SLACK))
        live = ref[row, col] <= ref[row + 3, col]
        return (jnp.max(meets.astype(jnp.int32)) > 0) & live  # Triton lowers no reduce_or

    def box(i, carry):
        if not (skip and box_bounds):
            return slab(i, *carry)
        return lax.cond(met(p_ref, 16, i, carry[0]), lambda: slab(i, *carry),
                        lambda: carry)

    def child(level, lo, n, k):
        """The k-th node (or box, level 0) of lo ... lo + n - 1 of `level` to visit."""
        return _outward(k, lo, n, home // group**level) if outward else lo + k

    def node(level, i, carry):
        """Box i (level 0), or node i of a level of bounds: its children unless no ray
        of the block enters its bounds before its best hit."""
        if level == 0:
            return box(i, carry)
        children = lambda: lax.fori_loop(
            0, group, lambda k, c: node(level - 1, child(level - 1, i * group, group, k), c),
            carry)
        return lax.cond(met(level_refs[level - 1], 0, i, carry[0]), children, lambda: carry)

    init = (jnp.full(dx.shape, jnp.inf, jnp.float32), jnp.zeros(dx.shape, jnp.int32))
    top = len(level_refs)
    n_top = (level_refs[-1] if top else p_ref).shape[1]
    best, col = lax.fori_loop(0, n_top, lambda k, c: node(top, child(top, 0, n_top, k), c),
                              init)
    t_ref[...] = best
    c_ref[...] = col


@functools.partial(jax.jit, static_argnames=("interpret", "block", "warps", "skip", "group",
                                             "box_bounds", "outward"))
def _run(params, origin, dirs, interpret, block=BLOCK, warps=WARPS, skip=True, group=GROUP,
         box_bounds=True, outward=True):
    params, levels = _tree(params, group) if skip and group > 1 else (params, [])
    n = dirs.shape[0]
    padded = -(-n // block) * block
    d = jnp.pad(dirs, ((0, padded - n), (0, 0)), constant_values=1.0)
    ray = pl.BlockSpec((block,), lambda b: (b,))
    whole = lambda a: pl.BlockSpec(a.shape, lambda b: (0,) * a.ndim)
    t, c = pl.pallas_call(
        functools.partial(_kernel, group=group, skip=skip, box_bounds=box_bounds,
                          outward=outward and skip),
        grid=(padded // block,),
        in_specs=[whole(origin), ray, ray, ray, whole(params), *map(whole, levels)],
        out_specs=[ray, ray],
        out_shape=[jax.ShapeDtypeStruct((padded,), jnp.float32),
                   jax.ShapeDtypeStruct((padded,), jnp.int32)],
        interpret=interpret,
        compiler_params=pl_triton.CompilerParams(num_warps=warps),  # Triton, not Mosaic
    )(origin, d[:, 0], d[:, 1], d[:, 2], params, *levels)
    return t[:n], c[:n]


def cast_boxes(pos, rot, half, live, origin, dirs, precision, interpret=None, *,
               block=None, warps=WARPS, skip=True, group=None, box_bounds=True, outward=True):
    """(N,) distance to the nearest of L boxes (inf: none) and its position in the list,
    for unit rays `dirs` (N, 3) from `origin` (3,); boxes as `rays._box_hits` (shared by
    all rays), walked in list order. `interpret` None: Pallas's interpreter unless the
    default backend is a GPU (`nearest_box` decides per platform instead). `block` (None:
    `BLOCK`, or `FRAME_BLOCK` for casts of `FRAME_RAYS` or more), `warps`, `skip` (the
    bounds tests), `group` (None: `group_for` the list), `box_bounds` (the boxes' own
    bounds tests, below the tree's) and `outward` (children visited outwards from the box
    nearest the origin, else in list order) are there for `benchmarks.raycast` to
    compare. The boxes' parameters do not depend on the origin: under vmap over casts
    of one list they are one array that every cast reads."""
    if interpret is None:
        interpret = jax.default_backend() != "gpu"
    if block is None:
        block = BLOCK if dirs.shape[0] < FRAME_RAYS else FRAME_BLOCK
    if group is None:
        group = group_for(pos.shape[0])
    params = _box_params(pos, rot, half, live, precision)
    home = _home(pos, live, origin).astype(jnp.float32)  # exact below 2**24 boxes
    origin = jnp.concatenate([origin.astype(jnp.float32), home[None]])
    return _run(params, origin, dirs, interpret, block, warps, skip, group, box_bounds, outward)
