"""The rays x boxes test as one GPU kernel (Pallas, Triton), for `sim.rays`.

XLA runs the slab test of `rays._box_hits` as one fusion per (rays x boxes) block and a
reduction, at a few percent of an H100's float32 rate (BENCHMARKS.md, "Ray casting"). A
GPU ray caster keeps each ray in registers and walks the boxes: this kernel does that for
a block of `BLOCK` rays (`FRAME_BLOCK` for a camera frame) of one cast, one box at a time,
carrying (nearest distance, list position). Before the slab test it tests the box's
bounding sphere (with a margin): when no ray of the block meets the sphere closer than its
best hit so far, the block skips the box. Camera pixels (in tiles: `sim.camera`) and
neighbouring lidar beams are coherent, so a block skips much of a list.

The list is walked as a tree of spheres over its order (neighbours along the tunnel):
groups of `GROUP` consecutive boxes, groups of `GROUP` groups and so on, up to at most
`GROUP` top nodes (three levels for a 600 m tunnel's 1,200 boxes). Each node's sphere holds
its children's; a node no ray of the block meets before its best hit is skipped whole, so
the boxes behind the sensor and beyond the walls it sees cost a few tests per level, not
one per box, and a whole tunnel can be one list. A box inside a skipped node could not
have passed its own sphere test, so the tree walk runs the same slab tests in the same
order and gives the same bits as the flat one, whatever rays share a block. (Sorting each
cast's list nearest first, to end the walk early, cost more than it saved: BENCHMARKS.md.)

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
           "FRAME_BLOCK", "FRAME_RAYS", "tree_depth"]

# "auto" (the kernel on a GPU), "xla" or "pallas": jaxheading._kernels
RAY_KERNEL = kernel_setting("JAXHEADING_RAY_KERNEL")
# rays per program and its warps: of 32-256 rays and 1-8 warps, one warp of 32 was the
# fastest on an H200 for lidar scans in a 30 m tunnel; for camera frames (casts of
# FRAME_RAYS rays or more) one warp of 64, two rays per lane, was 1.05-1.17x faster on an
# H100 than 32 at 30 and 600 m (BENCHMARKS.md)
BLOCK, WARPS = 32, 1
FRAME_BLOCK, FRAME_RAYS = 64, 4096
# children per node of the tree walk (1: no tree, every box's sphere is tested)
GROUP = 8
# growth of a bounding sphere, relative and in m: far above the test's rounding (module doc)
_SPHERE_SLACK = (1e-4, 1e-3)


def nearest_box(box, origin, dirs, precision, xla, kernel: str | None = None):
    """(distance, list position) (N,) of the nearest listed box, by the kernel or by
    `xla()` (the fused XLA test, same outputs), as `kernel` says (`jaxheading._kernels`;
    None: `RAY_KERNEL`)."""
    kernel = RAY_KERNEL if kernel is None else kernel
    run = lambda interpret: cast_boxes(*box, origin, dirs, precision, interpret)
    return dispatch("ray", kernel, run, xla)


def _box_params(pos, rot, half, live, origin, precision):
    """(20, L) float32 per box: local origin (3), world-from-local rotation row-major
    (9), half sizes (3), live (1), centre from the origin (3), squared bounding-sphere
    radius (negative for a dead box: never met)."""
    rel = pos - origin
    local_o = jnp.einsum("kji,kj->ki", rot, -rel, precision=precision)
    r2 = jnp.where(live, _slack(jnp.linalg.norm(half, axis=-1)) ** 2, -1.0)
    return jnp.concatenate(
        [local_o, rot.reshape(-1, 9), half, live[:, None].astype(jnp.float32), rel,
         r2[:, None]], axis=-1).T


def _slack(radius):
    return radius * (1 + _SPHERE_SLACK[0]) + _SPHERE_SLACK[1]


def _enclose(spheres, group):
    """(4, n / group) spheres, each holding `group` consecutive spheres of (4, n): centre
    from the origin (3), squared radius (negative: dead, never met)."""
    centre, r2 = spheres[:3].reshape(3, -1, group), spheres[3].reshape(-1, group)
    live = r2 >= 0
    count = jnp.maximum(jnp.sum(live, -1), 1)
    mid = jnp.sum(jnp.where(live, centre, 0.0), -1) / count
    reach = jnp.linalg.norm(centre - mid[..., None], axis=0) + jnp.sqrt(jnp.maximum(r2, 0.0))
    radius = _slack(jnp.max(jnp.where(live, reach, 0.0), -1))
    return jnp.concatenate([mid, jnp.where(live.any(-1), radius**2, -1.0)[None]])


def tree_depth(n: int, group: int) -> int:
    """Levels of spheres above n boxes: the fewest that leave at most `group` top nodes."""
    depth = 1
    while -(-n // group**depth) > group:
        depth += 1
    return depth


def _tree(params, group):
    """`params` padded with dead boxes to whole top nodes, and the spheres of each level
    above the boxes, lowest first: level k's node i holds nodes (or boxes) i x group ...
    i x group + group - 1 of the level below (module doc)."""
    depth = tree_depth(params.shape[1], group)
    padded = -(-params.shape[1] // group**depth) * group**depth
    dead = jnp.zeros((20, padded - params.shape[1]), params.dtype).at[19].set(-1.0)
    params = jnp.concatenate([params, dead], axis=1)
    levels = [_enclose(params[16:20], group)]
    for _ in range(depth - 1):
        levels.append(_enclose(levels[-1], group))
    return params, levels


def safe_divisor(v):
    """v with |v| >= 1e-12 (sign kept), so a slab divisor is never 0 (here and in
    `rays._box_hits`)."""
    return jnp.where(jnp.abs(v) < 1e-12, jnp.where(v < 0, -1e-12, 1e-12), v)


def _kernel(dx_ref, dy_ref, dz_ref, p_ref, *refs, group, skip, box_spheres):
    *level_refs, t_ref, c_ref = refs
    dx, dy, dz = dx_ref[...], dy_ref[...], dz_ref[...]

    def slab(i, best, col):
        p = lambda r: p_ref[r, i]
        near = far = None
        for a in range(3):  # the slab test of rays._box_hits, axis by axis
            d = dx * p(3 + a) + dy * p(6 + a) + dz * p(9 + a)
            inv = 1.0 / safe_divisor(d)
            t1 = (-p(12 + a) - p(a)) * inv
            t2 = (p(12 + a) - p(a)) * inv
            lo, hi = jnp.minimum(t1, t2), jnp.maximum(t1, t2)
            near = lo if near is None else jnp.maximum(near, lo)
            far = hi if far is None else jnp.minimum(far, hi)
        t = jnp.where(near >= 0, near, far)
        better = (far >= jnp.maximum(near, 0.0)) & (p(15) > 0) & (t < best)
        return jnp.where(better, t, best), jnp.where(better, i, col)

    def met(ref, row, col, best):
        """Does any ray of the block meet the sphere of centre ref[row:row + 3, col] (from
        the origin) and squared radius ref[row + 3, col] ahead, before its best hit so far?
        From the closest approach (exact to ~|c| x 1e-7 m, where r^2 - |c|^2 + (c.d)^2
        cancels ~|c|^2 x 1e-7 m^2 away: 0.01 m^2 at 300 m, and on a GPU skipped real
        hits)."""
        cx, cy, cz = ref[row, col], ref[row + 1, col], ref[row + 2, col]
        cd = dx * cx + dy * cy + dz * cz
        mx, my, mz = cx - cd * dx, cy - cd * dy, cz - cd * dz
        h2 = ref[row + 3, col] - (mx * mx + my * my + mz * mz)
        root = jnp.sqrt(jnp.maximum(h2, 0.0))
        meets = (h2 >= 0) & (cd + root >= 0) & (cd - root < best)
        return jnp.max(meets.astype(jnp.int32)) > 0  # Triton lowers no reduce_or

    def box(i, carry):
        if not (skip and box_spheres):
            return slab(i, *carry)
        return lax.cond(met(p_ref, 16, i, carry[0]), lambda: slab(i, *carry),
                        lambda: carry)

    def node(level, i, carry):
        """Box i (level 0), or node i of a level of spheres: its children unless no ray
        of the block meets its sphere before its best hit."""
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
                                             "box_spheres"))
def _run(params, dirs, interpret, block=BLOCK, warps=WARPS, skip=True, group=GROUP,
         box_spheres=True):
    params, levels = _tree(params, group) if skip and group > 1 else (params, [])
    n = dirs.shape[0]
    padded = -(-n // block) * block
    d = jnp.pad(dirs, ((0, padded - n), (0, 0)), constant_values=1.0)
    ray = pl.BlockSpec((block,), lambda b: (b,))
    whole = lambda a: pl.BlockSpec(a.shape, lambda b: (0, 0))
    t, c = pl.pallas_call(
        functools.partial(_kernel, group=group, skip=skip, box_spheres=box_spheres),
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
               block=None, warps=WARPS, skip=True, group=GROUP, box_spheres=True):
    """(N,) distance to the nearest of L boxes (inf: none) and its position in the list,
    for unit rays `dirs` (N, 3) from `origin` (3,); boxes as `rays._box_hits` (shared by
    all rays), walked in list order. `interpret` None: Pallas's interpreter unless the
    default backend is a GPU (`nearest_box` decides per platform instead). `block` (None:
    `BLOCK`, or `FRAME_BLOCK` for casts of `FRAME_RAYS` or more), `warps`, `skip` (the
    sphere tests), `group` and `box_spheres` (the boxes' own sphere tests, below the
    tree's) are there for `benchmarks.raycast` to compare."""
    if interpret is None:
        interpret = jax.default_backend() != "gpu"
    if block is None:
        block = BLOCK if dirs.shape[0] < FRAME_RAYS else FRAME_BLOCK
    params = _box_params(pos, rot, half, live, origin, precision)
    return _run(params, dirs, interpret, block, warps, skip, group, box_spheres)
