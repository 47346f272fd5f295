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
few tests per level, not one per box, and a whole tunnel can be one list. A box inside a
skipped node could not have passed its own test, so the tree walk runs the same slab tests
in the same order and gives the same bits as the flat one, whatever rays share a block.
World-axis boxes replaced bounding spheres: a wall slab's sphere reaches past the tunnel's
axis, so a ray down the tunnel met every sphere it passed (on an H100 the boxes' walk is
1.30-1.42x faster in a 30 m tunnel: BENCHMARKS.md). (Sorting each cast's list nearest
first, to end the walk early, cost more than it saved.)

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
# growth of a bounding box, relative to its corner's distance from the origin and in m: far
# above the tests' float32 rounding, so no ray that hits a box misses its bounds (module doc)
_BOUND_SLACK = (1e-4, 1e-3)
# the corners of a dead box's bounds: low above high, never entered
_DEAD = 1e30


def nearest_box(box, origin, dirs, precision, xla, kernel: str | None = None):
    """(distance, list position) (N,) of the nearest listed box, by the kernel or by
    `xla()` (the fused XLA test, same outputs), as `kernel` says (`jaxheading._kernels`;
    None: `RAY_KERNEL`)."""
    kernel = RAY_KERNEL if kernel is None else kernel
    run = lambda interpret: cast_boxes(*box, origin, dirs, precision, interpret)
    return dispatch("ray", kernel, run, xla)


def _box_params(pos, rot, half, live, origin, precision):
    """(22, L) float32 per box: local origin (3), world-from-local rotation row-major
    (9), half sizes (3), live (1), then its world-axis bounds from the origin, grown by
    `_BOUND_SLACK`: low corner (3), high corner (3) (low above high for a dead box)."""
    rel = pos - origin
    local_o = jnp.einsum("kji,kj->ki", rot, -rel, precision=precision)
    reach = jnp.einsum("kij,kj->ki", jnp.abs(rot), half, precision=precision)
    low, high = _grow(rel - reach, -1.0), _grow(rel + reach, 1.0)
    low = jnp.where(live[:, None], low, _DEAD)
    high = jnp.where(live[:, None], high, -_DEAD)
    return jnp.concatenate(
        [local_o, rot.reshape(-1, 9), half, live[:, None].astype(jnp.float32), low, high],
        axis=-1).T


def _grow(corner, side):
    return corner + side * (jnp.abs(corner) * _BOUND_SLACK[0] + _BOUND_SLACK[1])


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


def _kernel(dx_ref, dy_ref, dz_ref, p_ref, *refs, group, skip, box_bounds):
    *level_refs, t_ref, c_ref = refs
    dx, dy, dz = dx_ref[...], dy_ref[...], dz_ref[...]
    inv = [1.0 / safe_divisor(d) for d in (dx, dy, dz)]  # for every bounds test

    def slab(i, best, col):
        p = lambda r: p_ref[r, i]
        near = far = None
        for a in range(3):  # the slab test of rays._box_hits, axis by axis
            d = dx * p(3 + a) + dy * p(6 + a) + dz * p(9 + a)
            inv_local = 1.0 / safe_divisor(d)
            t1 = (-p(12 + a) - p(a)) * inv_local
            t2 = (p(12 + a) - p(a)) * inv_local
            lo, hi = jnp.minimum(t1, t2), jnp.maximum(t1, t2)
            near = lo if near is None else jnp.maximum(near, lo)
            far = hi if far is None else jnp.minimum(far, hi)
        t = jnp.where(near >= 0, near, far)
        better = (far >= jnp.maximum(near, 0.0)) & (p(15) > 0) & (t < best)
        return jnp.where(better, t, best), jnp.where(better, i, col)

    def met(ref, row, col, best):
        """Does any ray of the block enter the world-axis box of corners ref[row:row + 3,
        col] and ref[row + 3:row + 6, col] (from the origin) ahead, before its best hit
        so far? The slab test on the world axes; a dead box's low corner is above its
        high one."""
        near = far = None
        for a in range(3):
            t1, t2 = ref[row + a, col] * inv[a], ref[row + 3 + a, col] * inv[a]
            lo, hi = jnp.minimum(t1, t2), jnp.maximum(t1, t2)
            near = lo if near is None else jnp.maximum(near, lo)
            far = hi if far is None else jnp.minimum(far, hi)
        meets = (far >= jnp.maximum(near, 0.0)) & (near < best)
        live = ref[row, col] <= ref[row + 3, col]
        return (jnp.max(meets.astype(jnp.int32)) > 0) & live  # Triton lowers no reduce_or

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
    t_ref[...] = best
    c_ref[...] = col


@functools.partial(jax.jit, static_argnames=("interpret", "block", "warps", "skip", "group",
                                             "box_bounds"))
def _run(params, dirs, interpret, block=BLOCK, warps=WARPS, skip=True, group=GROUP,
         box_bounds=True):
    params, levels = _tree(params, group) if skip and group > 1 else (params, [])
    n = dirs.shape[0]
    padded = -(-n // block) * block
    d = jnp.pad(dirs, ((0, padded - n), (0, 0)), constant_values=1.0)
    ray = pl.BlockSpec((block,), lambda b: (b,))
    whole = lambda a: pl.BlockSpec(a.shape, lambda b: (0, 0))
    t, c = pl.pallas_call(
        functools.partial(_kernel, group=group, skip=skip, box_bounds=box_bounds),
        grid=(padded // block,),
        in_specs=[ray, ray, ray, whole(params), *map(whole, levels)],
        out_specs=[ray, ray],
        out_shape=[jax.ShapeDtypeStruct((padded,), jnp.float32),
                   jax.ShapeDtypeStruct((padded,), jnp.int32)],
        interpret=interpret,
        compiler_params=pl_triton.CompilerParams(num_warps=warps),  # Triton, not Mosaic
    )(d[:, 0], d[:, 1], d[:, 2], params, *levels)
    return t[:n], c[:n]


def cast_boxes(pos, rot, half, live, origin, dirs, precision, interpret=None, *,
               block=None, warps=WARPS, skip=True, group=None, box_bounds=True):
    """(N,) distance to the nearest of L boxes (inf: none) and its position in the list,
    for unit rays `dirs` (N, 3) from `origin` (3,); boxes as `rays._box_hits` (shared by
    all rays), walked in list order. `interpret` None: Pallas's interpreter unless the
    default backend is a GPU (`nearest_box` decides per platform instead). `block` (None:
    `BLOCK`, or `FRAME_BLOCK` for casts of `FRAME_RAYS` or more), `warps`, `skip` (the
    bounds tests), `group` (None: `group_for` the list) and `box_bounds` (the boxes' own
    bounds tests, below the tree's) are there for `benchmarks.raycast` to compare."""
    if interpret is None:
        interpret = jax.default_backend() != "gpu"
    if block is None:
        block = BLOCK if dirs.shape[0] < FRAME_RAYS else FRAME_BLOCK
    if group is None:
        group = group_for(pos.shape[0])
    params = _box_params(pos, rot, half, live, origin, precision)
    return _run(params, dirs, interpret, block, warps, skip, group, box_bounds)
