"""A count model of the ray kernel's tree walk (`sim.ray_kernel`), in NumPy: per block of
rays, how many node tests, box pre-tests and slab tests the walk runs with bounding
spheres (the kernel until 2026-12-25) or world-axis bounding boxes (the kernel now), for
groups of G boxes: the tree with its children in list order (the kernel's walk of short
lists) or outwards from the box nearest the origin (tried on 2026-12-25, not kept), or
the sweep of groups from the origin's (the kernel's walk of long lists). It predicts a
change before a GPU measures it.

    python -m benchmarks.tree_counts [--lengths 30,600] [--poses 3] [--groups 4,8]
                                     [--kinds sphere,box] [--orders list,outward,sweep]
                                     [--sensor camera|lidar]

The camera frames (160x120, in the camera's tile order, blocks of `FRAME_BLOCK`) or lidar
scans (360 beams, blocks of `BLOCK`) are cast from `--poses` random poses of mjolkudd's
cross-section continued to each length, as `benchmarks.raycast` casts them; every walk
must find the same nearest hits as the plain slab test (asserted). The weighted cost
counts ~20 operations per node or pre-test and ~60 per slab test
(benchmarks/GPU_NOTES.md). Slow: ~1 min per camera pose at 600 m on a 2-core CPU.
"""

from __future__ import annotations

import argparse
import dataclasses

import numpy as np

_SLACK = (1e-4, 1e-3)  # sim.ray_kernel's margins (relative, m)


def _slab(pos, rot, half, origin, dirs):
    """(rays, boxes) distance to each box (inf: miss), `rays._box_hits`' arithmetic."""
    local_o = np.einsum("bji,bj->bi", rot, origin - pos)
    local_d = np.einsum("bji,rj->rbi", rot, dirs)
    local_d = np.where(np.abs(local_d) < 1e-12, 1e-12, local_d)
    t1, t2 = (-half - local_o) / local_d, (half - local_o) / local_d
    near, far = np.minimum(t1, t2).max(-1), np.maximum(t1, t2).min(-1)
    return np.where(far >= np.maximum(near, 0), np.where(near >= 0, near, far), np.inf)


def _sphere_met(bound, dirs, best):
    centre, r2 = bound
    if r2 < 0:
        return False
    cd = dirs @ centre
    h2 = r2 - np.sum((centre - cd[:, None] * dirs) ** 2, -1)
    root = np.sqrt(np.maximum(h2, 0))
    return bool(np.any((h2 >= 0) & (cd + root >= 0) & (cd - root < best)))


def _box_met(bound, dirs, best):
    low, high = bound
    if np.any(low > high):
        return False
    inv = 1 / np.where(np.abs(dirs) < 1e-12, 1e-12, dirs)
    t1, t2 = low * inv, high * inv
    near, far = np.minimum(t1, t2).max(-1), np.maximum(t1, t2).min(-1)
    return bool(np.any((far >= np.maximum(near, 0)) & (near < best)))


def _levels(leaves, group, kind, depth):
    """Bounds of each level above the leaves, lowest first (as sim.ray_kernel._tree)."""
    levels, (a, b) = [], leaves
    for _ in range(depth):
        if kind == "sphere":
            c, r2 = a.reshape(-1, group, 3), b.reshape(-1, group)
            live = r2 >= 0
            mid = np.where(live[..., None], c, 0).sum(1) / np.maximum(live.sum(1), 1)[:, None]
            reach = np.linalg.norm(c - mid[:, None], axis=-1) + np.sqrt(np.maximum(r2, 0))
            r = np.where(live, reach, 0).max(1) * (1 + _SLACK[0]) + _SLACK[1]
            a, b = mid, np.where(live.any(1), r**2, -1.0)
        else:
            a, b = a.reshape(-1, group, 3).min(1), b.reshape(-1, group, 3).max(1)
        levels.append((a, b))
    return levels


def outward(k, lo, n, c0):
    """The k-th of the n indices lo ... lo + n - 1 outwards from c0 (clipped into them):
    c0, c0 + 1, c0 - 1, ... while both sides last, then the longer side's rest in turn
    (`sim.ray_kernel`'s visiting order)."""
    c = min(max(c0, lo), lo + n - 1)
    left, right = c - lo, lo + n - 1 - c
    m = min(left, right)
    if k <= 2 * m:
        return c + (k + 1) // 2 if k % 2 else c - k // 2
    return c + (k - m) if right > left else c - (k - m)


def walk_counts(pos, rot, half, origin, dirs, group, kind, block=64, order="list"):
    """(node tests, box pre-tests, slab tests) summed over blocks, and the nearest hits.
    `order` "outward" visits each node's children outwards from the box whose centre is
    nearest the origin; "sweep" walks the groups along the list from it (`_sweep_counts`)."""
    n = len(pos)
    depth = 1
    while -(-n // group**depth) > group:
        depth += 1
    padded = -(-n // group**depth) * group**depth
    t = np.full((len(dirs), padded), np.inf)
    t[:, :n] = _slab(pos, rot, half, origin, dirs)
    rel = pos - origin
    home = int(np.argmin(np.sum(rel**2, -1)))
    if kind == "sphere":
        r = np.linalg.norm(half, axis=-1) * (1 + _SLACK[0]) + _SLACK[1]
        leaves = (np.r_[rel, np.zeros((padded - n, 3))], np.r_[r**2, -np.ones(padded - n)])
    else:
        reach = np.einsum("bij,bj->bi", np.abs(rot), half)
        grow = lambda c, side: c + side * (np.abs(c) * _SLACK[0] + _SLACK[1])
        leaves = (np.r_[grow(rel - reach, -1), np.full((padded - n, 3), 1e30)],
                  np.r_[grow(rel + reach, 1), np.full((padded - n, 3), -1e30)])
    levels = _levels(leaves, group, kind, depth)
    met = _sphere_met if kind == "sphere" else _box_met
    counts, nearest = np.zeros(3, int), np.full(len(dirs), np.inf)
    if order == "sweep":
        return _sweep_counts(leaves, levels[0], t, group, home, dirs, block, counts, nearest)
    for start in range(0, len(dirs), block):
        nearest[start:start + block] = _walk_block(
            dirs[start:start + block], t[start:start + block], leaves, levels, group, met,
            counts, home if order == "outward" else None)
    return counts, nearest


def _sweep_counts(leaves, groups, t, group, home, dirs, block, counts, nearest):
    """The groups of `group` boxes in list order, walked from the start box's group
    forwards, then backwards from the group before it; each way stops at the first group
    beyond which no group's bounds come nearer the origin than the block's farthest best
    hit (a suffix minimum of the groups' distances, per cast)."""
    low, high = groups
    live = np.all(low <= high, -1)
    # the distance from the origin (0, bounds are origin-relative) to each group's bounds
    dist = np.where(live, np.linalg.norm(np.maximum(np.maximum(low, -high), 0), axis=-1),
                    np.inf)
    fwd = np.minimum.accumulate(dist[::-1])[::-1]  # min over j >= i
    bwd = np.minimum.accumulate(dist)  # min over j <= i
    start_group = home // group
    for start in range(0, len(dirs), block):
        d, hits = dirs[start:start + block], t[start:start + block]
        best = np.full(len(d), np.inf)
        for way, bound in ((range(start_group, len(dist)), fwd),
                           (range(start_group - 1, -1, -1), bwd)):
            for i in way:
                if bound[i] > best.max():
                    break
                counts[0] += 1
                if not _box_met((low[i], high[i]), d, best):
                    continue
                for b in range(i * group, (i + 1) * group):
                    counts[1] += 1
                    if _box_met((leaves[0][b], leaves[1][b]), d, best):
                        counts[2] += 1
                        best = np.minimum(best, hits[:, b])
        nearest[start:start + block] = best
    return counts, nearest


def _walk_block(d, hits, leaves, levels, group, met, counts, home=None):
    """One block's walk in the kernel's order: depth first, children in list order, or
    outwards from box `home`'s position at their level."""
    best = np.full(len(d), np.inf)

    def children(level, lo, n):  # nodes lo ... lo + n - 1 of `level`, in visiting order
        if home is None:
            return [(level, lo + k) for k in range(n)]
        return [(level, outward(k, lo, n, home // group**level)) for k in range(n)]

    stack = children(len(levels), 0, len(levels[-1][0]))[::-1]
    while stack:
        level, i = stack.pop()
        bounds = leaves if level == 0 else levels[level - 1]
        counts[1 if level == 0 else 0] += 1
        if not met((bounds[0][i], bounds[1][i]), d, best):
            continue
        if level == 0:
            counts[2] += 1
            best = np.minimum(best, hits[:, i])
        else:
            stack += children(level - 1, i * group, group)[::-1]
    return best


def main(argv=None):
    import jax
    import jax.numpy as jnp

    from jaxheading.sim.camera import CameraParams, pixel_rays, to_tiles
    from jaxheading.sim.lidar import beam_angles, sensor_pose
    from jaxheading.sim.ray_kernel import BLOCK, FRAME_BLOCK
    from jaxheading.sim.rays import scene_of
    from jaxheading.sim.truth import random_pose
    from jaxheading.sim.tunnel import PRESETS
    from jaxheading.sim.world import CAMERA_OFFSET, LIDAR_OFFSET, make_world

    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--lengths", default="30,600", help="tunnel lengths, m")
    p.add_argument("--poses", type=int, default=3)
    p.add_argument("--groups", default="4,8", help="children per node")
    p.add_argument("--kinds", default="sphere,box", help="bounds: sphere, box")
    p.add_argument("--orders", default="list", help="walks: list, outward (trees), sweep")
    p.add_argument("--sensor", default="camera", choices=("camera", "lidar"))
    args = p.parse_args(argv)
    if args.sensor == "camera":
        body = np.asarray(to_tiles(pixel_rays(CameraParams(width=160, height=120))), np.float64)
        offset, block = CAMERA_OFFSET, FRAME_BLOCK
    else:
        angles = np.asarray(beam_angles(360), np.float64)
        body = np.stack([np.cos(angles), np.sin(angles), np.zeros_like(angles)], -1)
        offset, block = LIDAR_OFFSET, BLOCK
    kinds = [(k, o) for k in args.kinds.split(",") for o in args.orders.split(",")]
    print("| tunnel m | bounds | order | G | node tests | box pre-tests | slab tests | ~ops "
          "| vs the first |")
    print("|---:|---|---|---:|---:|---:|---:|---:|---:|")
    for length in (float(v) for v in args.lengths.split(",")):
        world = make_world(dataclasses.replace(PRESETS["mjolkudd"], length=length))
        s = scene_of(world)
        live = np.asarray(s.live)[:s.box_pos.shape[0]]
        pos, rot, half = (np.asarray(a, np.float64)[live]
                          for a in (s.box_pos, s.box_rot, s.box_half))
        keys = jax.random.split(jax.random.key(0), args.poses)
        qpos = np.asarray(jax.vmap(lambda k, w=world: random_pose(w, k))(keys))
        for group in (int(g) for g in args.groups.split(",")):
            totals = {}
            for q in qpos:
                origin, r = (np.asarray(a, np.float64)
                             for a in sensor_pose(jnp.asarray(q), offset))
                dirs = body @ r.T
                want = _slab(pos, rot, half, origin, dirs).min(-1)
                for kind, order in kinds:
                    counts, got = walk_counts(pos, rot, half, origin, dirs, group, kind,
                                              block, order)
                    np.testing.assert_array_equal(got, want)  # the walk drops no hit
                    totals[kind, order] = totals.get((kind, order), 0) + counts
            blocks = args.poses * -(-len(body) // block)
            ops = {k: float(np.dot(v / blocks, [20, 20, 60])) for k, v in totals.items()}
            for (kind, order), v in totals.items():
                node, pre, slab = v / blocks
                name = "spheres" if kind == "sphere" else "world-axis boxes"
                print(f"| {length:g} | {name} | {order} | {group} | {node:.1f} | {pre:.1f} "
                      f"| {slab:.1f} | {ops[kind, order]:.0f} "
                      f"| {ops[kinds[0]] / ops[kind, order]:.2f} |", flush=True)


if __name__ == "__main__":
    main()
