"""Ray casting against the tunnel, culled so its cost does not grow with the tunnel.

A tunnel is static boxes and capsules. `Scene` holds them as a pytree of fixed-shape
arrays (padded with dead entries), so one compiled renderer serves any tunnel with as
many geoms or fewer, and a batch of different tunnels is one `vmap` (`stack_scenes`).

Culling. The centreline is cut into cells of `CELL` m. A cell's centre sits at mid-height;
`radius` bounds the distance from a cell's centre to any point of its stretch of tunnel
(walls included, plus `COVER_MARGIN` outside them), and is the same for every cell, so
whichever cell centre is nearest to a point inside the tunnel is within `radius` of it.
Each cell lists every geom whose bounding sphere meets the ball of `radius + REACH` around
its centre (and, in a wide list, `radius + 2 REACH`). Once a ray has been tested against a
list, its hits inside that ball are known; a ray's `cleared` distance is how far its path
runs inside the balls it was tested in, and a hit within it is the first hit. So:

  1. every ray of a cast is tested against the list of the cell nearest its origin (one
     list for the whole sensor): a lidar beam or pixel that hits a wall within ~12 m is
     done;
  2. the rays still open (a few long lidar beams, a camera's view down the tunnel) are
     compacted, an eighth of the rays at a time, and each such group sweeps on its own:
     the origin cell's wide list, then the wide lists of the cells outwards from the
     origin, forward and back in turn, every 2 REACH of centreline, a few slots per
     round, until every ray of the group is done. A cell is tested only for the rays that
     enter its ball (grown by the largest geom's diameter, so every listed geom is inside)
     before their best hit: where the sweep turns back from a view down the tunnel, none;
  3. under vmap each loop runs as long as the batch's longest, so a round's work is kept
     to its group and slots, never to the whole cast;
  4. a ray is also done once cleared past the exit plane (no geometry beyond it, at the
     open end) or past `max_distance` (the lidar's cut-off): no hit; and when both sweeps
     have left the tunnel, every geom has been tested, so what is still open hit nothing.

Cost per ray is about one list (~4 wall boxes per metre of 2 (radius + REACH) + CELL,
plus clutter) however long the tunnel is, plus the sweep for the rays that see far; only
the nearest-cell search of each cast's origin is linear in the number of cells, and it is
per sensor, not per ray. A scene no bigger than 1.25 lists (a short tunnel) is cast
against every geom in one pass instead, which is as cheap and needs no sweep. Where the
box test is the GPU kernel, a long scene with at most `TREE_CAPSULES` capsules is cast in
one pass too: the kernel's own walk (a tree of bounding boxes, or for long lists groups
swept outwards from the origin's until nothing nearer is left) culls instead of the
cells, without the sweep's rounds of compaction (8x the cells' rays/s in a 600 m tunnel:
BENCHMARKS.md).
The result is exact from any origin (a far one just sweeps more); tests compare with
MuJoCo's C `mj_ray`.

The hit tests are elementwise (rays x listed geoms) expressions followed by a min: slab
tests for boxes, quadratics for capsules, each direction's local components written as
three multiply-adds so XLA fuses the whole test into the reduction. On a GPU the box test
of a shared list runs as one Pallas kernel instead (`sim.ray_kernel`: each ray in a
register walking the list, blocks skipping groups of boxes and boxes by their world-axis
bounds), the same arithmetic at 1.2-1.8x the speed. Coplanar overlapping boxes at
segment seams may report either box; the distance is the same. The hit normals
(`scene_normals`) are written per component (`dot3`), so that XLA fuses them with the
shading that reads them.

`trace_scene` casts on stop-gradient rays and gives the range its gradient by the
implicit-function theorem on the hit surface's tangent plane: D = n . (p - o) / (n . v)
with the hit point p and normal n held fixed. It has exactly the cast value and the true
first-order derivative in the ray origin o and direction v, as a custom JVP, so a
forward pass computes no normals for it. Both the lidar and the camera use it.
`cast_rays` / `trace_rays` are the same on a `World`.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from jax import lax

from jaxheading._kernels import dispatch
from jaxheading.pytree import pytree_dataclass
from jaxheading.sim import ray_kernel
from jaxheading.sim.tunnel import WALL_GROUP

__all__ = ["Scene", "scene_of", "stack_scenes", "scene_size", "cast_scene", "trace_scene",
           "scene_normals", "cast_rays", "trace_rays", "CELL", "REACH", "COVER_MARGIN", "EXACT",
           "narrow_matmul", "dot3", "columns"]

# The precision of every geometric dot and einsum: by default a GPU runs float32 matmuls in
# TF32 (10-bit mantissa), which puts ~0.3 m into a box-local origin 600 m down a tunnel and
# let the culled cast skip geometry on an H100 (30 m errors in BENCHMARKS.md, "Ray casting").
EXACT = lax.Precision.HIGHEST


def narrow_matmul(a, b):
    """`a (..., k) @ b (k, m)` for a small k (3: points, directions), as k multiply-adds in
    float32. A GPU runs such a dot as a GEMM kernel of its own (at `EXACT`, a slow one), and
    the products it writes cannot fuse with the sines or tests that read them."""
    out = a[..., 0, None] * b[0]
    for i in range(1, b.shape[0]):
        out = out + a[..., i, None] * b[i]
    return out

_EPS = 1e-12
_BOX, _CAPSULE = int(mujoco.mjtGeom.mjGEOM_BOX), int(mujoco.mjtGeom.mjGEOM_CAPSULE)
CELL = 2.0  # m of centreline per cell
REACH = 12.0  # m cleared per hop: the lidar's range, so a scan is usually one hop
COVER_MARGIN = 1.0  # m outside the walls still inside a cell's radius (a sensor by a wall)
_FAR = 1e6  # m: the centre of a padding cell, never the nearest
# capsules up to which a long scene is cast in one pass where the box test is the kernel:
# the kernel tests them after the boxes, each skipped by its bounds, but walks them all
TREE_CAPSULES = 32


@pytree_dataclass
class Scene:
    """A tunnel's static geoms as arrays; dead (padding) entries never hit.

    Boxes: centre (B, 3), world-from-local rotation (B, 3, 3), half sizes (B, 3).
    Capsules: centre (C, 3), rotation (C, 3, 3) with the axis as local z, (radius, half
    length) (C, 2). Per geom: RGB albedo (geom rgba x material rgba), live flag and the
    MuJoCo geom id (-1 when dead). A hit is reported as a column: boxes first, then
    capsules. The last box (and capsule, if any) is always dead: lists pad with it.
    Cells (module doc): centres (K, 3), box and capsule lists (K, Lb), (K, Lc) of
    indices into the box and capsule arrays for REACH, and wide ones for 2 x REACH, the
    common radius (m), the largest geom's bounding radius (m), the exit plane
    (point, unit normal; no geometry beyond it).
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
    cell_centre: jax.Array  # (K, 3)
    cell_boxes: jax.Array  # (K, Lb) int32
    cell_caps: jax.Array  # (K, Lc) int32
    wide_boxes: jax.Array  # (K, Wb) int32: the lists for 2 x REACH
    wide_caps: jax.Array  # (K, Wc) int32
    radius: jax.Array  # ()
    bound: jax.Array  # (): every listed geom lies within 2 bound of its list's ball
    exit_point: jax.Array  # (3,)
    exit_normal: jax.Array  # (3,)


def _pad(x, n, fill=0.0):
    x = np.asarray(x)
    return np.concatenate([x, np.full((n - x.shape[0],) + x.shape[1:], fill, x.dtype)])


def _cells(meta, centres, radii):
    """Cell centres, the common cover radius, per-cell geom lists for REACH and 2 x REACH
    (index arrays into `centres`, whose bounding radii are `radii`) and the exit plane."""
    s, centre, tangent, normal = meta.s, meta.centre, meta.tangent, meta.normal
    up = np.cross(tangent, normal)
    n_cells = max(1, int(np.ceil(float(s[-1]) / CELL)))
    mid = np.minimum((np.arange(n_cells) + 0.5) * CELL, s[-1])
    pick = np.clip(np.searchsorted(s, mid), 0, len(s) - 1)
    cell_centre = centre[pick] + 0.5 * meta.height * up[pick]
    # the exit plane at the open end, pushed past the farthest geometry along the tangent
    end_point, end_normal = centre[-1], tangent[-1] / np.linalg.norm(tangent[-1])
    beyond = ((centres - end_point) @ end_normal + radii).max(initial=0.0)
    exit_point = end_point + max(beyond, 0.0) * end_normal
    # the cover: every point of each stretch, walls plus margin, out to the exit plane
    extra = np.arange(0.0, max(beyond, 0.0) + 0.5, 0.1)
    pts_s = np.concatenate([[-0.3], s, s[-1] + extra])
    idx = np.clip(np.searchsorted(s, pts_s), 0, len(s) - 1)
    along = (pts_s - s[idx])[:, None] * tangent[idx]  # past the ends: straight on
    base = centre[idx] + along
    wall = meta.spec.width / 2 + 0.2 + COVER_MARGIN
    corners = [base + a * wall * normal[idx] + b * up[idx]
               for a in (-1.0, 1.0) for b in (-0.2 - COVER_MARGIN,
                                                meta.height + 0.2 + COVER_MARGIN)]
    owner = np.clip((np.clip(pts_s, 0.0, None) // CELL).astype(int), 0, n_cells - 1)
    radius = max(float(np.linalg.norm(c - cell_centre[owner], axis=-1).max()) for c in corners)
    radius += 0.01
    gap = np.linalg.norm(centres[None] - cell_centre[:, None], axis=-1) - radii[None]
    lists = [[np.nonzero(row <= radius + reach)[0] for row in gap]
             for reach in (REACH, 2 * REACH)]
    return cell_centre, radius, lists, exit_point, end_normal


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
    # bounding spheres: a box's half diagonal; a capsule's half length plus radius
    bound = np.where(box, np.linalg.norm(size, axis=-1), size[:, 1] + size[:, 0])
    order = np.concatenate([np.nonzero(box)[0], np.nonzero(cap)[0]])
    cell_centre, radius, lists, exit_point, exit_normal = _cells(
        world.meta, pos[order].astype(np.float64), bound[order])
    n_box = int(box.sum())
    split = lambda level: ([c[c < n_box] for c in level], [c[c >= n_box] - n_box for c in level])
    return dict(box=(ids[box], pos[box], rot[box], size[box], albedo[box]),
                cap=(ids[cap], pos[cap], rot[cap], size[cap][:, :2], albedo[cap]),
                cells=cell_centre, radius=radius, exit=(exit_point, exit_normal),
                bound=float(bound.max(initial=0.0)),
                lists=[split(level) for level in lists])


def scene_size(world) -> tuple[int, ...]:
    """(boxes, capsules, cells, then the longest box and capsule lists of each reach) of
    the tunnel."""
    a = _scene_arrays(world)
    longest = [max(len(c) for c in kind) for level in a["lists"] for kind in level]
    return (len(a["box"][0]), len(a["cap"][0]), len(a["cells"]), *longest)


def scene_of(world, size: tuple | None = None) -> Scene:
    """The world's tunnel as a Scene, padded to `size` (as `scene_size` gives; None: its own).

    One dead box (and capsule, where there are capsules) is always added: lists pad with
    it.
    """
    a = _scene_arrays(world)
    own = scene_size(world)
    size = own if size is None else tuple(size)
    if any(want < have for want, have in zip(size, own, strict=True)):
        raise ValueError(f"tunnel of size {own} does not fit the {size} asked for")
    n_box, n_cap, n_cells, *widths = size
    boxes, capsules = n_box + 1, n_cap + (1 if n_cap else 0)
    eye = np.broadcast_to(np.eye(3, dtype=np.float32), (1, 3, 3))
    b_ids, b_pos, b_rot, b_half, b_alb = a["box"]
    c_ids, c_pos, c_rot, c_size, c_alb = a["cap"]
    nb, nc = len(b_ids), len(c_ids)
    live = np.concatenate([_pad(np.ones(nb, bool), boxes, False),
                           _pad(np.ones(nc, bool), capsules, False)])

    def table(lists, width, dead):  # (cells, width) int32, padded with the dead entry
        rows = [_pad(c, width, dead) for c in lists]
        rows += [np.full(width, dead)] * (n_cells - len(rows))
        return jnp.asarray(np.stack(rows).reshape(n_cells, width), jnp.int32)

    (near_b, near_c), (wide_b, wide_c) = a["lists"]
    exit_point, exit_normal = a["exit"]
    return Scene(
        box_pos=jnp.asarray(_pad(b_pos, boxes)),
        box_rot=jnp.asarray(np.concatenate([b_rot, np.repeat(eye, boxes - nb, 0)])),
        box_half=jnp.asarray(_pad(b_half, boxes)),
        cap_pos=jnp.asarray(_pad(c_pos, capsules)),
        cap_rot=jnp.asarray(np.concatenate([c_rot, np.repeat(eye, capsules - nc, 0)])),
        cap_size=jnp.asarray(_pad(c_size, capsules)),
        albedo=jnp.asarray(np.concatenate([_pad(b_alb, boxes), _pad(c_alb, capsules)])),
        live=jnp.asarray(live),
        geom=jnp.asarray(np.concatenate([_pad(b_ids, boxes, -1), _pad(c_ids, capsules, -1)]),
                         jnp.int32),
        cell_centre=jnp.asarray(_pad(a["cells"], n_cells, _FAR), jnp.float32),
        cell_boxes=table(near_b, widths[0], boxes - 1),
        cell_caps=table(near_c, widths[1], capsules - 1),
        wide_boxes=table(wide_b, widths[2], boxes - 1),
        wide_caps=table(wide_c, widths[3], capsules - 1),
        radius=jnp.float32(a["radius"]),
        bound=jnp.float32(a["bound"]),
        exit_point=jnp.asarray(exit_point, jnp.float32),
        exit_normal=jnp.asarray(exit_normal, jnp.float32),
    )


def stack_scenes(worlds) -> Scene:
    """Scenes of several worlds padded to a common size and stacked on a leading axis."""
    size = tuple(int(v) for v in np.array([scene_size(w) for w in worlds]).max(0))
    scenes = [scene_of(w, size) for w in worlds]
    return jax.tree.map(lambda *x: jnp.stack(x), *scenes)


def _local_dir(dirs, axis):
    """Components of ray directions (N, 3) along per-geom world axes: axis (K, 3), shared
    by all rays, gives (N, K); axis (N, K, 3), per ray, gives (N, K)."""
    return (dirs[:, 0:1] * axis[..., 0] + dirs[:, 1:2] * axis[..., 1]
            + dirs[:, 2:3] * axis[..., 2])


def _box_hits(pos, rot, half, live, origin, dirs):
    """(N, K) distance to each box (inf: miss or dead); from inside a box, to its exit.
    Box arrays are (K, ...) shared by all rays or (N, K, ...) per ray."""
    local_o = jnp.einsum("...ji,...j->...i", rot, origin - pos, precision=EXACT)
    near = far = None
    for a in range(3):
        inv = 1.0 / ray_kernel.safe_divisor(_local_dir(dirs, rot[..., :, a]))
        t1 = (-half[..., a] - local_o[..., a]) * inv
        t2 = (half[..., a] - local_o[..., a]) * inv
        lo, hi = jnp.minimum(t1, t2), jnp.maximum(t1, t2)
        near = lo if near is None else jnp.maximum(near, lo)
        far = hi if far is None else jnp.minimum(far, hi)
    t = jnp.where(near >= 0, near, far)
    return jnp.where((far >= jnp.maximum(near, 0.0)) & live, t, jnp.inf)


def _capsule_hits(pos, rot, size, live, origin, dirs):
    """(N, C) distance to each capsule (cylinder side or end spheres; inf: miss or dead),
    solved in each capsule's local frame (axis z) like MuJoCo. Arrays as `_box_hits`."""
    o = jnp.einsum("...ji,...j->...i", rot, origin - pos, precision=EXACT)
    v = [_local_dir(dirs, rot[..., :, a]) for a in range(3)]
    hits = ray_kernel.capsule_distance([o[..., a] for a in range(3)], v, size[..., 0],
                                       size[..., 1])
    return jnp.where(live, hits, jnp.inf)


def _nearest(t):
    """Row-wise (min distance, column of the min) of t (N, K).

    The column comes from a min over int32 keys that hold the float's bits (monotonic
    for t >= 0) with the low bits replaced by the column: one cheap integer reduction
    instead of argmin's slow variadic one (3x on CPU). Columns within 2^-(23 - bits)
    relative of the min (coplanar boxes at seams) may swap; the distance is the exact min.
    """
    bits = max(1, int(np.ceil(np.log2(t.shape[1]))))
    low = (1 << bits) - 1
    cols = jnp.arange(t.shape[1], dtype=jnp.int32)
    key = (lax.bitcast_convert_type(t, jnp.int32) & ~low) | cols
    return jnp.min(t, -1), jnp.min(key, -1) & low


def _then_capsules(hit, cap, first, origin, dirs):
    """`hit` (distance, list position) of the boxes with the capsules `cap` after them at
    positions first ...: of equal distances, the box."""
    best, c = hit
    tc, cc = _nearest(_capsule_hits(*cap, origin, dirs))
    return jnp.minimum(tc, best), jnp.where(tc < best, cc + first, c)


def _listed_hits(s: Scene, boxes, caps, origin, dirs, kernel=None):
    """(distance, scene column) of the first hit among listed geoms: index arrays (L,)
    shared by all rays, or (N, L) per ray. Shared lists go through the Pallas kernel
    where `ray_kernel.nearest_listed` says so (on a GPU, by default): the boxes, and the
    capsules after them if there are at most `TREE_CAPSULES`."""
    n_box = s.box_pos.shape[0]
    box = (s.box_pos[boxes], s.box_rot[boxes], s.box_half[boxes], s.live[boxes])
    cap = (s.cap_pos[caps], s.cap_rot[caps], s.cap_size[caps], s.live[caps + n_box]
           ) if caps.shape[-1] else None
    boxes_only = lambda: _nearest(_box_hits(*box, origin, dirs))
    then_capsules = lambda hit: _then_capsules(hit, cap, boxes.shape[-1], origin, dirs)
    both = lambda: boxes_only() if cap is None else then_capsules(boxes_only())
    if boxes.ndim == 2:
        best, c = both()
    elif cap is None or caps.shape[0] <= TREE_CAPSULES:
        best, c = ray_kernel.nearest_listed(box, cap, origin, dirs, EXACT, both, kernel)
    else:
        best, c = then_capsules(ray_kernel.nearest_listed(box, None, origin, dirs, EXACT,
                                                          boxes_only, kernel))
    listed = jnp.concatenate([boxes, caps + n_box], -1)  # scene columns by list position
    col = listed[c] if boxes.ndim == 1 else jnp.take_along_axis(listed, c[:, None], 1)[:, 0]
    return best, col


def _small(s: Scene) -> bool:
    """Static: the whole scene is at most 1.25 x a near list (a short tunnel)."""
    every = s.box_pos.shape[0] + s.cap_pos.shape[0]
    return every <= 1.25 * (s.cell_boxes.shape[-1] + s.cell_caps.shape[-1])


def _ball_span(origin, dirs, centre, radius):
    """(enter, leave) distances (N,) of unit rays through a ball; (inf, -inf) if they miss."""
    oc = origin - centre
    b = jnp.matmul(dirs, oc, precision=EXACT)
    disc = b * b - (jnp.sum(oc * oc) - radius * radius)
    root = jnp.sqrt(jnp.maximum(disc, 0.0))
    return jnp.where(disc >= 0, -b - root, jnp.inf), jnp.where(disc >= 0, -b + root, -jnp.inf)


def _exit_distance(s: Scene, origin, dirs):
    """Distance (N,) at which each ray is past the exit plane for good (inf: never)."""
    along = jnp.matmul(dirs, s.exit_normal, precision=EXACT)
    t = jnp.sum((s.exit_point - origin) * s.exit_normal) / jnp.where(along > 0, along, 1.0)
    return jnp.where(along > 0, jnp.maximum(t, 0.0), jnp.inf)


def cast_scene(s: Scene, origin, directions, max_distance=float("inf"), kernel=None,
               route=None):
    """Distances (N,) (m, inf: no hit) and scene columns (N,) (-1: no hit) of unit rays
    `directions` (N, 3) from `origin` (3,). Hits beyond `max_distance` (m, may be traced)
    are reported as none. `kernel` (static): the box test's implementation, one of
    `ray_kernel.KERNELS` (None: `ray_kernel.RAY_KERNEL`). `route` (static): "every" (one
    pass over every geom), "cells" (culled by cells, module doc) or None: every geom
    where the box test is the kernel (whose walk of bounds culls) and the capsules are
    few (`TREE_CAPSULES`) or the scene is short, else cells. Unbatched; vmap over scenes
    and origins."""
    kernel = ray_kernel.RAY_KERNEL if kernel is None else kernel
    every = lambda: _cast_every(s, origin, directions, max_distance, kernel)
    cells = lambda: _cast_cells(s, origin, directions, max_distance, kernel)
    if route is None:
        if _small(s):
            return every()
        if s.cap_pos.shape[0] > TREE_CAPSULES:
            return cells()
        return dispatch("ray", kernel, lambda interpret: every(), cells)
    if route not in ("every", "cells"):
        raise ValueError(f"route {route!r}: expected 'every', 'cells' or None")
    return every() if route == "every" else cells()


def _cast_every(s: Scene, origin, directions, max_distance, kernel):
    """`cast_scene` in one pass over every geom: exact at any range."""
    every = lambda k: jnp.arange(k, dtype=jnp.int32)
    best, col = _listed_hits(s, every(s.box_pos.shape[0]), every(s.cap_pos.shape[0]),
                             origin, directions, kernel)
    best = jnp.where(best <= max_distance, best, jnp.inf)
    return best, jnp.where(jnp.isinf(best), -1, col)


def _cast_cells(s: Scene, origin, directions, max_distance, kernel):
    """`cast_scene` culled by cells (module doc)."""
    n = directions.shape[0]
    n_cells = s.cell_centre.shape[0]
    home = jnp.argmin(jnp.sum((s.cell_centre - origin) ** 2, -1)).astype(jnp.int32)
    # A cell's list holds every geom that meets the ball of radius + reach around its
    # centre, so once a ray has been tested against it, its hits inside that ball are
    # known; `cleared` is how far each ray's path is covered by the balls it was tested
    # in, and a hit within it is the first.
    near_ball, wide_ball = s.radius + REACH, s.radius + 2 * REACH
    stop = jnp.minimum(_exit_distance(s, origin, directions), max_distance)

    def grow(cleared, dirs, centre, radius):
        enter, leave = _ball_span(origin, dirs, centre, radius)
        return jnp.where(enter <= cleared, jnp.maximum(cleared, leave), cleared)

    best, col = _listed_hits(s, s.cell_boxes[home], s.cell_caps[home], origin, directions,
                             kernel)
    cleared = grow(jnp.zeros(n), directions, s.cell_centre[home], near_ball)
    done = (best <= cleared) | (cleared >= stop)

    # The open rays (a lidar scan's few long beams, a camera's view down the tunnel) are
    # compacted, `group` at a time, and each group sweeps on its own small arrays: the
    # home cell's wide list, then the wide lists of the cells outwards from home, forward
    # and back in turn, every 2 x REACH of centreline, `slots` rays per round. Once both
    # sweeps have left the tunnel every geom has been tested and what is open missed. A
    # batch of casts (vmap) runs each loop as long as its longest member, so per-round
    # work is kept to the group, not the cast.
    group = min(n, max(8, -(-n // 8)))
    slots = min(group, max(8, -(-n // 64)))
    step = max(1, int(2 * REACH // CELL))

    def sweep(state, dirs, stop):
        """Sweep one group: state (best, col, cleared, done), dirs and stop of its rays."""
        m = dirs.shape[0]

        def test(state, idx, cell):
            """Test the rays `idx` (padded with m) against the wide list of `cell`."""
            best, col, cleared, done = state
            take = lambda a: jnp.take(a, idx, axis=0, mode="clip")
            put = lambda a, v: a.at[idx].set(v, mode="drop")
            d = take(dirs)
            t, c = _listed_hits(s, s.wide_boxes[cell], s.wide_caps[cell], origin, d, kernel)
            old = take(best)
            t_best, grown = jnp.minimum(old, t), grow(take(cleared), d, s.cell_centre[cell],
                                                      wide_ball)
            finished = (t_best <= grown) | (grown >= take(stop))
            return (put(best, t_best), put(col, jnp.where(t < old, c, take(col))),
                    put(cleared, grown), put(done, finished))

        def drain(state, cell):
            """Test the open rays that enter the cell's ball, grown by the largest geom's
            diameter, before their best hit and their stop, `slots` at a time. For the
            others the test changes nothing (every listed geom lies inside that ball, so
            any hit on one is farther; and their cleared distance cannot grow), so a view
            down the tunnel costs nothing where the sweep turns back."""
            def body(c):
                state, pending = c
                idx = jnp.nonzero(pending, size=slots, fill_value=m)[0]
                state = test(state, idx, cell)
                return state, pending.at[idx].set(False, mode="drop") & ~state[3]

            enter, _ = _ball_span(origin, dirs, s.cell_centre[cell], wide_ball + 2 * s.bound)
            pending = ~state[3] & (enter < jnp.minimum(state[0], stop))
            return lax.while_loop(lambda c: jnp.any(c[1]), body, (state, pending))[0]

        def cond(c):
            (_, _, _, done), fwd, back, _ = c
            return jnp.any(~done) & ((fwd < n_cells) | (back >= 0))

        def body(c):
            state, fwd, back, forward = c
            go_fwd = (forward & (fwd < n_cells)) | (back < 0)
            state = drain(state, jnp.where(go_fwd, fwd, back))
            return (state, jnp.where(go_fwd, fwd + step, fwd),
                    jnp.where(go_fwd, back, back - step), ~forward)

        state = drain(state, home)
        return lax.while_loop(cond, body, (state, home + step, home - step,
                                           jnp.bool_(True)))[0]

    def next_group(c):
        best, col, done = c
        idx = jnp.nonzero(~done, size=group, fill_value=n)[0]
        take = lambda a: jnp.take(a, idx, axis=0, mode="clip")
        state = (take(best), take(col), take(cleared), take(done) | (idx == n))
        best_g, col_g, _, _ = sweep(state, take(directions), take(stop))
        put = lambda a, v: a.at[idx].set(v, mode="drop")
        return put(best, best_g), put(col, col_g), put(done, True)  # swept: final

    best, col, _ = lax.while_loop(lambda c: jnp.any(~c[2]), next_group, (best, col, done))
    best = jnp.where(best <= max_distance, best, jnp.inf)
    return best, jnp.where(jnp.isinf(best), -1, col)


def dot3(a, b):
    """a . b for vectors given as their three components (arrays that broadcast), as
    multiply-adds: no 3-wide reduction for XLA to cut a fusion at."""
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def columns(x):
    """The three components of row vectors x (N, 3), as a list of (N,) arrays."""
    return [x[:, i] for i in range(3)]


def _rows_times(rot, v, transpose=False):
    """(rot @ v) or (rot^T @ v) per row, rot (N, 3, 3) and v three (N,) components, as
    components: a batched 3x3 product is a GEMM-like dot on a GPU, whose outputs cannot
    fuse with the selects around them."""
    row = (lambda i: columns(rot[:, :, i])) if transpose else (lambda i: columns(rot[:, i]))
    return [dot3(row(i), v) for i in range(3)]


def scene_normals(s: Scene, col, points, dirs):
    """World unit normals (N, 3) of scene columns `col` (N,) (>= 0) at surface `points`,
    facing `-dirs`. Box: the axis of the face whose |p_local| / half_size is largest (ties:
    the lower axis); capsule: radial from the axis segment; each then turned to face the
    ray. Written per component, without reductions, so XLA fuses it whole."""
    n_box = s.box_pos.shape[0]
    is_box = col < n_box
    b = jnp.clip(col, 0, n_box - 1)
    rot_b, half = s.box_rot[b], s.box_half[b]
    rel = points - s.box_pos[b]
    local = _rows_times(rot_b, columns(rel), transpose=True)
    reach = [jnp.abs(local[a]) / jnp.where(half[:, a] > 0, half[:, a], 1.0) for a in range(3)]
    on_x = (reach[0] >= reach[1]) & (reach[0] >= reach[2])
    on_y = ~on_x & (reach[1] >= reach[2])
    face = lambda x, y, z: jnp.where(on_x, x, jnp.where(on_y, y, z))
    normal = [face(rot_b[:, i, 0], rot_b[:, i, 1], rot_b[:, i, 2]) for i in range(3)]
    if s.cap_pos.shape[0]:
        c = jnp.clip(col - n_box, 0, s.cap_pos.shape[0] - 1)
        rot_c = s.cap_rot[c]
        rel = points - s.cap_pos[c]
        local = _rows_times(rot_c, columns(rel), transpose=True)
        local[2] = local[2] - jnp.clip(local[2], -s.cap_size[c, 1], s.cap_size[c, 1])
        cap_normal = _rows_times(rot_c, local)
        normal = [jnp.where(is_box, n, m) for n, m in zip(normal, cap_normal, strict=True)]
    # unit length; a degenerate one (a point on a capsule's axis) faces the ray
    n2, ray = dot3(normal, normal), columns(dirs)
    ok = n2 > _EPS
    norm = jnp.sqrt(jnp.where(ok, n2, 1.0))
    normal = [jnp.where(ok, n / norm, -v) for n, v in zip(normal, ray, strict=True)]
    facing = dot3(normal, ray)
    return jnp.stack([jnp.where(facing > 0, -n, n) for n in normal], axis=-1)


def trace_scene(s: Scene, origin, directions, max_distance=float("inf")):
    """(range, column, hit) like `cast_scene`, with the implicit-function gradient (module
    doc). Ranges of rays that hit nothing are 1.0 where `hit` is False: mask them."""
    o_s, v_s = lax.stop_gradient(origin), lax.stop_gradient(directions)
    dist, col = cast_scene(lax.stop_gradient(s), o_s, v_s, lax.stop_gradient(max_distance))
    hit = col >= 0
    c = jnp.where(hit, col, 0)
    t_s = jnp.where(hit, dist, 1.0)
    # the normals only the derivative reads: a forward pass drops them (dead code)
    n_s = lax.stop_gradient(scene_normals(s, c, o_s + t_s[:, None] * v_s, v_s))
    return _implicit_range(t_s, n_s, origin, directions), c, hit


@jax.custom_jvp
def _implicit_range(t, normals, origin, directions):
    """The cast's range `t` (N,), differentiable in the ray origin o (3,) and directions v
    (N, 3) as D = n . (p - o) / (n . v) with the hit point p and normal n held fixed (the
    module doc): its value is t itself."""
    return t


@_implicit_range.defjvp
def _implicit_range_jvp(primals, tangents):
    t, n, origin, directions = primals
    _, _, d_origin, d_dirs = tangents
    n = columns(n)
    nv = dot3(n, columns(directions))
    steep = jnp.abs(nv) > 1e-6  # a grazing ray's range is held, not blown up
    nv = jnp.where(steep, nv, -1e-6)
    dt = -(dot3(n, d_origin) + t * jnp.where(steep, dot3(n, columns(d_dirs)), 0.0)) / nv
    return t, dt


def cast_rays(world, d, origin, directions):
    """`cast_scene` on the world's tunnel, reporting MuJoCo geom ids (-1: no hit).

    `d` is unused (the tunnel is static); it stays for symmetry with `mjx.ray`.
    """
    s = scene_of(world)
    dist, col = cast_scene(s, origin, directions)
    return dist, jnp.where(col >= 0, s.geom[jnp.maximum(col, 0)], -1)


def trace_rays(world, d, origin, directions, max_distance=float("inf")):
    """`trace_scene` on the world's tunnel: (range, column, hit)."""
    return trace_scene(scene_of(world), origin, directions, max_distance)
