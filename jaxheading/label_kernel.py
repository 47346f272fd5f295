"""Method b's 8-connected labelling as block-based union-find on a GPU (Pallas, Triton).

The design of Allegretti, Bolelli and Grana's BUF (IEEE TPDS 2020) over 2x2 blocks: in
8-connectivity a block's foreground pixels are all connected, so a block is one node. Two
kernels over the flat block array, `BLOCK` blocks per program:

  merge     each foreground block unites itself with each earlier neighbour (left,
            up-left, up, up-right) that the two blocks' pixel patterns connect: find both
            roots, then hook the larger root onto the smaller with an atomic min; when the
            atomic shows another thread hooked it first, go on from what it found;
  compress  each foreground block finds its root, writes it, and adds its pixels to the
            root's area: one atomic for all of the program's blocks under its smallest
            root and one for those under its largest, then one per remaining block (a
            region across the frame does not pile ~76,800 updates onto one address).

A node's value is the raster index (y * W + x) of its block's first foreground pixel, as in
`contour.label_components`, so a root is its component's first pixel: the value scipy's
label order and the largest region's tie rule need. Parents only ever fall, and every value
ever written is a member of the node's set, so a stale read in the merge yields an
ancestor, never a wrong set, and each union loop ends (its larger value falls every round).

No pass count depends on the image: two kernels, each block's loops as long as its chains.
`JAXHEADING_LABEL_KERNEL` (`jaxheading._kernels.KERNELS`; "xla" by default, as measured)
picks it or the XLA twin in `jaxheading.contour`; tests run it in Pallas's interpreter,
where the atomics of a program go lane by lane (`_atomic_min`, `_atomic_add`).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jax import lax
from jax.experimental import pallas as pl
from jax.experimental.pallas import triton as plgpu

from jaxheading._kernels import kernel_setting

__all__ = ["LABEL_KERNEL", "BLOCK", "WARPS", "block_planes", "block_roots"]

# "xla" by default: compiled on an H100 the kernel is 8x slower than the XLA rounds, its
# merge pass 86% of the time (BENCHMARKS.md, "Labelling as block union-find"); "auto" or
# "pallas" opt in
LABEL_KERNEL = kernel_setting("JAXHEADING_LABEL_KERNEL", "xla")
BLOCK, WARPS = 1024, 4  # blocks per program and its warps
_INT_MAX = jnp.iinfo(jnp.int32).max
# an earlier neighbour: (offset in blocks as a multiple of the block width plus a column
# step, this block's pixels that can touch it, its pixels that can touch this block);
# bits: 1 top-left, 2 top-right, 4 bottom-left, 8 bottom-right
_EARLIER = (((0, -1), 1 | 4, 2 | 8),  # left: my left column, its right column
            ((-1, -1), 1, 8),          # up-left: corner to corner
            ((-1, 0), 1 | 2, 4 | 8),   # up: my top row, its bottom row
            ((-1, 1), 2, 4))           # up-right: corner to corner


def block_planes(mask):
    """(bits, first) of a boolean (..., H, W) mask, each (..., ceil(H/2), ceil(W/2)) int32: the 2x2
    block's pixels as bits (above), and the raster index of its first foreground pixel
    (H * W for an empty block)."""
    *lead, h, w = mask.shape
    m = jnp.pad(mask, [(0, 0)] * len(lead) + [(0, h % 2), (0, w % 2)])
    a, b, c, d = (m[..., i::2, j::2] for i, j in ((0, 0), (0, 1), (1, 0), (1, 1)))
    bh, bw = a.shape[-2:]
    top = 2 * w * jnp.arange(bh, dtype=jnp.int32)[:, None] + 2 * jnp.arange(bw, dtype=jnp.int32)
    first = jnp.select([a, b, c, d], [top, top + 1, top + w, top + w + 1], h * w)
    bits = a.astype(jnp.int32) | b << 1 | c << 2 | d << 3
    return bits, first


def _any(x):
    return jnp.max(x.astype(jnp.int32)) > 0  # Triton lowers no reduce_or


def _gather(ref, idx, mask):
    """ref[idx] where mask (0 elsewhere), as int32: the parent array holds int32 bits in a
    float32 array (`block_roots`)."""
    v = plgpu.load(ref.at[jnp.where(mask, idx, 0)], mask=mask, other=0)
    return lax.bitcast_convert_type(v, jnp.int32) if v.dtype == jnp.float32 else v


def _as_bits(v):
    return lax.bitcast_convert_type(v, jnp.float32)


def _atomic_min(ref, idx, val, mask, interpret):
    """The old int32 values of ref[idx] = min(ref[idx], val) where `mask`, on the int32 bits
    of a float32 ref: Pallas lowers a vector atomic min on floats (as integer min/max of
    their bits, exact for the non-negative values here) but not on integers."""
    if not interpret:
        old = plgpu.atomic_min(ref, (idx,), _as_bits(val), mask=mask)
        return lax.bitcast_convert_type(old, jnp.int32)
    # Pallas's interpreter applies a vector atomic as one gather and one scatter, which
    # loses all but one update to an address two lanes share: here the lanes go one at a
    # time, as a GPU serialises them, in integers (a CPU may flush these tiny floats).
    def lane(k, old):
        i = jnp.where(mask[k], idx[k], 0)
        was = lax.bitcast_convert_type(ref[i], jnp.int32)
        ref[i] = _as_bits(jnp.where(mask[k], jnp.minimum(was, val[k]), was))
        return old.at[k].set(was)
    return lax.fori_loop(0, idx.shape[0], lane, jnp.zeros_like(val))


def _atomic_add(ref, idx, val, mask, interpret):
    """ref[idx] += val where `mask`, float32 (integers below 2^24 add exactly): Pallas lowers
    a vector atomic add on floats but not on integers. Lane by lane in the interpreter, as
    `_atomic_min`."""
    if not interpret:
        plgpu.atomic_add(ref, (idx,), val, mask=mask)
        return
    def lane(k, _):
        i = jnp.where(mask[k], idx[k], 0)
        ref[i] = ref[i] + jnp.where(mask[k], val[k], 0.0)
        return 0
    lax.fori_loop(0, idx.shape[0], lane, 0)


def _find(parent, node, v, active):
    """The roots of values `v` where `active` (elsewhere `v`)."""
    def step(state):
        v, active = state
        p = _gather(parent, node(v), active)
        moved = active & (p != v)
        return jnp.where(moved, p, v), moved
    return lax.while_loop(lambda s: _any(s[1]), step, (v, active))[0]


def _union(parent, node, a, b, active, interpret):
    def step(state):
        a, b, active = state
        a, b = _find(parent, node, a, active), _find(parent, node, b, active)
        lo, hi = jnp.minimum(a, b), jnp.maximum(a, b)
        link = active & (lo != hi)
        old = _atomic_min(parent, node(hi), lo, link, interpret)
        return lo, jnp.where(link, old, hi), link & (old != hi)  # old != hi: hooked by another
    lax.while_loop(lambda s: _any(s[2]), step, (a, b, active))


def _blocks(nb, block):
    idx = pl.program_id(0) * block + jnp.arange(block, dtype=jnp.int32)
    return idx, idx < nb


def _merge_kernel(bits_ref, _, parent_ref, *, nb, bw, node, block, interpret):
    idx, live = _blocks(nb, block)
    col = lax.rem(idx, bw)
    mine = _gather(bits_ref, idx, live)
    fg = live & (mine != 0)
    for (row, step), my_side, their_side in _EARLIER:
        there = fg & (idx >= bw if row else True) & (col + step >= 0) & (col + step < bw)
        other = idx + row * bw + step
        theirs = _gather(bits_ref, other, there)
        joins = there & ((mine & my_side) != 0) & ((theirs & their_side) != 0)
        # any member of either set will do: parents, not the blocks' own values
        _union(parent_ref, node, _gather(parent_ref, idx, joins),
               _gather(parent_ref, other, joins), joins, interpret)


def _compress_kernel(bits_ref, _p, _a, parent_ref, area_ref, *, nb, node, block, interpret):
    idx, live = _blocks(nb, block)
    mine = _gather(bits_ref, idx, live)
    fg = live & (mine != 0)
    root = _find(parent_ref, node, _gather(parent_ref, idx, fg), fg)
    plgpu.store(parent_ref.at[idx], _as_bits(root), mask=fg)
    pixels = (mine & 1) + (mine >> 1 & 1) + (mine >> 2 & 1) + (mine >> 3 & 1)
    lo = jnp.min(jnp.where(fg, root, _INT_MAX))
    hi = jnp.max(jnp.where(fg, root, -1))
    first_lane = jnp.arange(block) == 0
    for r, under in ((lo, root == lo), (hi, (root == hi) & (hi != lo))):
        total = jnp.sum(jnp.where(fg & under, pixels, 0))
        _atomic_add(area_ref, jnp.full(block, node(r)), jnp.full(block, total, jnp.float32),
                    first_lane & (total > 0), interpret)
    rest = fg & (root != lo) & (root != hi)
    _atomic_add(area_ref, node(root), pixels.astype(jnp.float32), rest, interpret)


@functools.partial(jax.jit, static_argnames=("interpret", "block", "warps"))
def block_roots(mask, interpret: bool = False, block: int = BLOCK, warps: int = WARPS):
    """(roots, areas, bits, first), each (ceil(H/2), ceil(W/2)) int32, of a boolean (H, W)
    mask: the raster index of the first pixel of each block's component (H * W: empty
    block), each root block's component area in pixels (0 elsewhere), and `block_planes`.
    `interpret`: Pallas's interpreter (any backend) instead of the compiled kernel (GPU)."""
    h, w = mask.shape
    bits, first = block_planes(mask)
    bh, bw = bits.shape
    nb = bh * bw
    block = min(block, pl.next_power_of_2(nb))  # no more lanes than blocks
    node = lambda v: lax.div(v, 2 * w) * bw + lax.div(lax.rem(v, w), 2)
    run = functools.partial(
        pl.pallas_call, grid=(pl.cdiv(nb, block),), interpret=interpret,
        compiler_params=plgpu.CompilerParams(num_warps=warps))
    flat = jax.ShapeDtypeStruct((nb,), jnp.float32)  # parents: int32 bits (_atomic_min)
    kw = dict(nb=nb, node=node, block=block, interpret=interpret)
    parent = run(functools.partial(_merge_kernel, bw=bw, **kw), out_shape=flat,
                 input_output_aliases={1: 0})(bits.ravel(), _as_bits(first.ravel()))
    roots, areas = run(functools.partial(_compress_kernel, **kw), out_shape=[flat, flat],
                       input_output_aliases={1: 0, 2: 1})(
        bits.ravel(), parent, jnp.zeros(nb, jnp.float32))
    roots = lax.bitcast_convert_type(roots, jnp.int32)
    return roots.reshape(bh, bw), areas.astype(jnp.int32).reshape(bh, bw), bits, first
