"""The culled ray caster (sim.rays) against MuJoCo's C mj_ray, in tunnels long enough that
culling is used, and the properties culling must keep: sizes that do not grow with the
tunnel, batches of different tunnels, gradients, and flights equal to the unculled ones."""

from __future__ import annotations

import dataclasses
import itertools

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from jaxheading.sim import rays
from jaxheading.sim import tunnel as tn
from jaxheading.sim.world import make_world

LONG = dataclasses.replace(tn.PRESETS["mjolkudd"], length=600.0)  # see-through S: |y| < 0.25
CLUTTERED = tn.TunnelSpec(length=120.0, width=3.0, height=2.8, s_amplitude=2.0,
                          s_wavelength=40.0, clutter=40, segment_length=1.0, seed=11)


@pytest.fixture(scope="module", params=["long", "cluttered", "mine790"])
def world(request):
    spec = {"long": LONG, "cluttered": CLUTTERED, "mine790": tn.PRESETS["mine790"]}
    return make_world(spec[request.param])


def _mj_ray(world, origins, dirs):
    """mj_ray (float64) per ray from per-ray origins: distance (inf: none), geom id."""
    model, data = world.model, mujoco.MjData(world.model)
    mujoco.mj_forward(model, data)
    groups = np.array([i == tn.WALL_GROUP for i in range(6)], np.uint8)
    gid, dist, geom = np.zeros(1, np.int32), [], []
    for o, v in zip(origins, dirs, strict=True):
        d = mujoco.mj_ray(model, data, o, v, groups, 1, world.mav_body, gid)
        dist.append(np.inf if d < 0 else d)
        geom.append(gid[0] if d >= 0 else -1)
    return np.array(dist), np.array(geom)


def _rays(world, rng, n_origins=6, per=200):
    """Origins along the tunnel (start, middle, end, near a wall) and rays: a third aimed
    down or back along the tunnel (the long ones), the rest uniform."""
    meta = world.meta
    n = len(meta.s)
    origins, dirs = [], []
    for i in np.linspace(10, n - 10, n_origins).astype(int):
        side = rng.uniform(-1, 1) * (meta.half_width[i] - 0.35)  # up to 0.35 m from a wall
        o = meta.centre[i] + side * meta.normal[i] + [0.0, 0.0, rng.uniform(0.4, 2.0)]
        along = meta.tangent[i] * rng.choice([-1.0, 1.0], (per // 3, 1))
        v = np.concatenate([along + rng.normal(0, 0.03, (per // 3, 3)),
                            rng.normal(size=(per - per // 3, 3))])
        origins.append(np.repeat(o[None], per, 0))
        dirs.append(v / np.linalg.norm(v, axis=1, keepdims=True))
    return np.concatenate(origins), np.concatenate(dirs)


def _assert_casts_equal_mj_ray(world, scene, origins, dirs, per, kernel, route=None):
    """The cast of rays in groups of `per` from one origin each, with the box test
    `kernel` and the `route` of `cast_scene`, against mj_ray; returns mj_ray's
    distances."""
    cast = jax.jit(jax.vmap(lambda o, v: rays.cast_scene(scene, o, v, kernel=kernel,
                                                         route=route)))
    got, col = cast(jnp.asarray(origins[::per], jnp.float32),
                    jnp.asarray(dirs.reshape(-1, per, 3), jnp.float32))
    got, col = np.asarray(got).ravel(), np.asarray(col).ravel()
    want, geom = _mj_ray(world, origins, dirs)
    assert np.array_equal(np.isinf(got), np.isinf(want))
    hit = np.isfinite(want)
    # float32 against float64: 1e-4 m near, a few float32 ulps of the range far away
    np.testing.assert_allclose(got[hit], want[hit], atol=1e-4, rtol=1e-6)
    # only near-ties (coplanar boxes overlapping at seams) may name another geom
    assert np.mean(np.asarray(scene.geom)[col[hit]] == geom[hit]) > 0.97
    return want


def test_culled_casts_equal_mj_ray_far_and_near(world):
    scene = rays.scene_of(world)
    assert not rays._small(scene)  # the culled path is the one under test
    rng = np.random.default_rng(0)
    origins, dirs = _rays(world, rng)
    per = 200
    if world.spec is LONG:  # and down the strip |y| < 0.25 that sees through the long S
        for x in (40.0, 320.0):
            v = np.array([1.0, 0.0, 0.0]) * rng.choice([-1.0, 1.0], (per, 1))
            v = v + rng.normal(0, 0.004, (per, 3))
            origins = np.concatenate([origins, np.repeat([[x, 0.0, 1.2]], per, 0)])
            dirs = np.concatenate([dirs, v / np.linalg.norm(v, axis=1, keepdims=True)])
    want = _assert_casts_equal_mj_ray(world, scene, origins, dirs, per, "xla")
    hit = np.isfinite(want)
    assert np.sum(want > 2 * rays.REACH + 10) > 5  # rays that needed the sweep
    if world.spec is LONG:
        assert want[hit].max() > 100  # down the see-through strip of the long S
        assert np.sum(~hit) > 0  # and out of the open end


@pytest.mark.parametrize("route", ["every", "cells"])
def test_the_pallas_box_kernel_casts_equal_mj_ray(world, route):
    """The GPU's box test (sim.ray_kernel, here in Pallas's interpreter) in the culled
    cast and in one pass over every geom (the kernel's tree of bounds culls), against
    MuJoCo's C mj_ray like the XLA path above."""
    origins, dirs = _rays(world, np.random.default_rng(5), n_origins=3, per=96)
    want = _assert_casts_equal_mj_ray(world, rays.scene_of(world), origins, dirs, 96,
                                      "pallas", route)
    assert np.sum(want > 2 * rays.REACH + 10) > 5  # rays that needed the sweep


def test_scene_normals_equal_mj_ray_normals(world):
    """The surface normals that shade the camera's pixels and give the range its gradient,
    at the cast's hits, against the normal MuJoCo's C mj_ray reports for the same ray
    (float64): boxes' faces and capsules' sides, clutter included."""
    origins, dirs = _rays(world, np.random.default_rng(3), n_origins=6, per=120)
    scene = rays.scene_of(world)
    o, v = jnp.asarray(origins, jnp.float32), jnp.asarray(dirs, jnp.float32)
    dist, col = jax.jit(jax.vmap(lambda a, b: rays.cast_scene(scene, a, b[None])))(o, v)
    dist, col = np.asarray(dist)[:, 0], np.asarray(col)[:, 0]
    hit = col >= 0
    points = o + jnp.asarray(np.where(hit, dist, 1.0))[:, None] * v
    got = np.asarray(jax.jit(rays.scene_normals)(scene, jnp.asarray(np.maximum(col, 0)),
                                                  points, v))
    model, data = world.model, mujoco.MjData(world.model)
    mujoco.mj_forward(model, data)
    groups = np.array([i == tn.WALL_GROUP for i in range(6)], np.uint8)
    gid, normal, same, caps = np.zeros(1, np.int32), np.zeros(3), 0, 0
    for k in np.nonzero(hit)[0]:
        mujoco.mj_ray(model, data, origins[k], dirs[k], groups, 1, world.mav_body, gid, normal)
        if gid[0] != scene.geom[col[k]]:  # a coplanar neighbour at a seam: another normal
            continue
        same += 1
        caps += col[k] >= scene.box_pos.shape[0]
        np.testing.assert_allclose(got[k], normal, atol=2e-3)
    np.testing.assert_allclose(np.linalg.norm(got[hit], axis=-1), 1.0, atol=1e-6)
    assert np.all(np.sum(got[hit] * dirs[hit], -1) <= 0)  # facing the ray
    assert same > 0.95 * hit.sum()
    if world.spec.clutter:
        assert caps > 0  # pipes (capsules) among the hits


def test_the_kernel_bounds_skip_drops_no_hit_from_far_away():
    """Rays at box corners (where a box touches its bounds) from up to 500 m away, one box
    and a block of rays at one of its corners per cast, so a wrongly skipped box is a lost
    hit: the kernel gives the XLA slab test's distances, and exactly what it gives without
    the skip (the property; the XLA test is the reference for the slab arithmetic). Bounds
    1% of the box too small fail it. (An H200 once lost such hits 300 m away with a bounding
    sphere test written as r^2 - |c|^2 + (c.d)^2; the CPU does not reproduce that, so the
    GPU benchmark's difference column is the check there: BENCHMARKS.md.)"""
    from jaxheading.sim import ray_kernel

    world = make_world(LONG)
    scene = rays.scene_of(world)
    meta = world.meta
    mid = int(np.argmin(np.abs(meta.s - meta.s[-1] / 2)))
    ids = np.argsort(np.linalg.norm(np.asarray(scene.box_pos) - meta.centre[mid], axis=1))[:6]
    pos, rot, half = (np.asarray(a, np.float64)[ids]
                      for a in (scene.box_pos, scene.box_rot, scene.box_half))
    signs = np.array(list(itertools.product([-1.0, 1.0], repeat=3)))
    corners = pos[:, None] + np.einsum("kij,ksj->ksi", rot, signs * half[:, None])
    one_box = lambda a: jnp.repeat(jnp.asarray(a, jnp.float32)[:, None], 8, 1).reshape(
        -1, 1, *a.shape[1:])  # (boxes x corners, 1, ...)
    box = (one_box(pos), one_box(rot), one_box(half), jnp.ones((len(ids) * 8, 1), bool))
    rng = np.random.default_rng(6)
    block = ray_kernel.BLOCK
    for away in (5.0, 200.0, 500.0):
        i = int(np.argmin(np.abs(meta.s - (meta.s[mid] + away))))
        o = meta.centre[i] + [0.0, 0.0, 1.0]
        v = corners.reshape(-1, 1, 3) + rng.normal(0, 2e-3, (len(ids) * 8, block, 3)) - o
        v = jnp.asarray(v / np.linalg.norm(v, axis=-1, keepdims=True), jnp.float32)
        o = jnp.broadcast_to(jnp.asarray(o, jnp.float32), (len(v), 3))
        xla = jax.vmap(lambda p, r, h, lv, o, v: rays._box_hits(p, r, h, lv, o, v)[:, 0])
        want = np.asarray(xla(*box, o, v))
        kernel = jax.vmap(lambda p, r, h, lv, o, v, skip: ray_kernel.cast_boxes(
            p, r, h, lv, o, v, rays.EXACT, skip=skip)[0], in_axes=(0,) * 6 + (None,))
        got, plain = (np.asarray(kernel(*box, o, v, skip)) for skip in (True, False))
        np.testing.assert_array_equal(got, plain)
        hit = np.isfinite(want)
        assert 0.2 < hit.mean() < 0.8  # grazing: about half the rays hit
        # against XLA's slab test: the same arithmetic, compiled apart, so a ray exactly
        # at an edge may round to hit in one and miss in the other (1 in 1536 seen)
        assert np.mean(np.isinf(got) == ~hit) > 0.995
        hit &= np.isfinite(got)
        np.testing.assert_allclose(got[hit], want[hit], rtol=1e-6, atol=1e-5)


def _camera_casts(world, scene, boxes, size, poses, seed):
    """The listed `boxes` (arrays as `rays._box_hits` takes them) and camera frames of
    `size` (W, H) from `poses` random poses along the tunnel: (box, origins, directions)."""
    from jaxheading.sim.camera import CameraParams, pixel_rays
    from jaxheading.sim.lidar import sensor_pose
    from jaxheading.sim.truth import random_pose
    from jaxheading.sim.world import CAMERA_OFFSET

    box = (scene.box_pos[boxes], scene.box_rot[boxes], scene.box_half[boxes],
           scene.live[boxes])
    body = pixel_rays(CameraParams(width=size[0], height=size[1])).reshape(-1, 3)
    keys = jax.random.split(jax.random.key(seed), poses)
    qpos = jax.vmap(lambda k: random_pose(world, k))(keys)
    origin, rot = jax.vmap(lambda q: sensor_pose(q, CAMERA_OFFSET))(qpos)
    return box, origin, jnp.einsum("nj,bij->bni", body, rot, precision=rays.EXACT)


def test_both_walks_give_the_flat_walks_bits(world):
    """The kernel's two walks against their flat walks (every box): the tree (groups of
    boxes, groups of groups, each skipped by one world-axis box; also with every box's
    bounds tested, groups of 16, and no bounds per box) against every box in list order,
    and the sweep (groups walked from the origin's each way until no group left can hold
    a nearer hit; also in groups of 16 and of 1, from the list's first group, without
    stops and without bounds per box) against every box without stops. The same
    distances and list positions to the bit, from poses all along the tunnel, for camera
    frames and a list that is not a whole number of groups; the two flat walks agree to
    float32 rounding.
    Every box's corners lie inside its bounds by the margin, every node's bounds hold its
    children's, and each cast's stopping distances are no farther than the float64
    distance to any group on their side."""
    from jaxheading.sim import ray_kernel

    scene = rays.scene_of(world)
    boxes = scene.wide_boxes[rays.scene_size(world)[2] // 2][:-3]  # not whole groups
    box, origin, dirs = _camera_casts(world, scene, boxes, (32, 24), 6, seed=1)
    run = lambda **kw: [np.asarray(a) for a in jax.jit(jax.vmap(
        lambda o, v: ray_kernel.cast_boxes(*box, o, v, rays.EXACT, **kw)))(origin, dirs)]
    group = ray_kernel.GROUP
    plain = run(skip=False)
    walks = {"tree": run(), "tree, groups of 1": run(group=1),
             "tree, no box bounds": run(box_bounds=False),
             "tree, groups of 16": run(group=ray_kernel.LONG_GROUP)}
    # the sweep's own flat walk: every box, no stops (its slab test computes the local
    # origin in the kernel, so its distances round apart from the tree's)
    sweep_plain = run(walk="sweep", group=1, box_bounds=False, stops=False)
    sweeps = {f"sweep {kw}": run(walk="sweep", **kw) for kw in (
        {}, {"group": ray_kernel.LONG_GROUP}, {"group": 1}, {"from_start": True},
        {"stops": False}, {"box_bounds": False})}
    assert len(boxes) <= ray_kernel.LONG_LIST and ray_kernel.tree_depth(len(boxes), group) == 2
    assert len(boxes) % group and np.isfinite(plain[0]).mean() > 0.05  # hits near the list
    for reference, family in ((plain, walks), (sweep_plain, sweeps)):
        for name, got in family.items():
            for a, b in zip(got, reference, strict=True):
                np.testing.assert_array_equal(a, b, err_msg=name)
    hit = np.isfinite(plain[0])
    assert np.array_equal(np.isfinite(sweep_plain[0]), hit)
    np.testing.assert_allclose(sweep_plain[0][hit], plain[0][hit], rtol=1e-6)
    # lidar-sized casts of long lists sweep in 16s (a 600 m tunnel's scans), the rest in 8s
    assert [ray_kernel.group_for(n, 360) for n in (61, 512, 1202)] == [8, 8, 16]
    assert ray_kernel.group_for(1202, 19200) == 8
    pos, rot, half, live = (np.asarray(a, np.float64) for a in box)
    live = live.astype(bool)
    signs = np.array(list(itertools.product([-1.0, 1.0], repeat=3)))
    corners = pos[:, None] + np.einsum("kij,ksj->ksi", rot, signs * half[:, None])
    o = np.asarray(origin[0], np.float64)
    tree_params, tree_levels = ray_kernel._tree(
        ray_kernel._local_params(*box, origin[0], rays.EXACT), group)
    assert tree_params.shape[1] == group ** 2 * tree_levels[-1].shape[1] <= group ** 3
    world = ray_kernel._padded(ray_kernel._world_params(*box, rays.EXACT), group)
    groups = ray_kernel._enclose(world[16:22], group)
    # each live box's eight corners (float64) inside its bounds, by 1 mm: the tree's from
    # the origin, the sweep's in world coordinates; each node's bounds hold its children's
    for params, levels, shift in ((tree_params, tree_levels, o), (world, [groups], 0.0)):
        bounds = np.asarray(params[16:22], np.float64)[:, :len(pos)].T
        inside = corners[live] - shift
        assert np.all(inside - bounds[live, None, :3] >= 1e-3 - 1e-6)
        assert np.all(bounds[live, None, 3:] - inside >= 1e-3 - 1e-6)
        for child, parent in zip([params[16:22], *levels], levels, strict=False):
            child, parent = np.asarray(child), np.asarray(parent)
            up = np.arange(child.shape[1]) // group
            alive = np.all(child[:3] <= child[3:], axis=0)
            assert np.all(child[:3, alive] >= parent[:3, up[alive]])
            assert np.all(child[3:, alive] <= parent[3:, up[alive]])
            assert np.array_equal(~np.all(parent[:3] <= parent[3:], axis=0),
                                  ~alive.reshape(-1, group).any(1))
    # the sweep's stopping distances: never beyond the float64 distance to a group on
    # their side; it starts at the group of the box whose centre is nearest
    low, high = (np.asarray(groups, np.float64)[k:k + 3] for k in (0, 3))
    for o in np.asarray(origin, np.float64):
        cast = np.asarray(ray_kernel._cast_inputs(box[0], box[3], groups, jnp.asarray(
            o, jnp.float32), group), np.float64)
        start, reach = int(cast[3]), cast[4:]
        gap = np.maximum(np.maximum(low - o[:, None], o[:, None] - high), 0)
        dist = np.where(np.all(low <= high, 0), np.linalg.norm(gap, axis=0), np.inf)
        for i in range(len(dist)):
            side = dist[i:] if i >= start else dist[:i + 1]
            assert reach[i] <= side.min()
        centre = np.where(live, np.linalg.norm(pos - o, axis=1), np.inf)
        assert centre[start * group:(start + 1) * group].min() <= centre.min() + 1e-3


def test_the_walk_from_the_origin_reports_the_first_of_equal_hits():
    """The sweep starts at the group of the box nearest the origin, yet of two boxes at the
    same distance it reports the first in the list, as the flat walk and the tree do: a
    box listed at 0 and again near the end, next to the box nearest the origin (the
    start), so the sweep meets the later copy first, and must go on back to the first."""
    from jaxheading.sim import ray_kernel

    n = 40
    pos = np.zeros((n, 3), np.float32)
    pos[1:n - 2, 0] = -50.0 - 3.0 * np.arange(n - 3)  # behind the origin: never hit
    pos[0] = pos[n - 2] = (5.0, 0.0, 0.0)  # the box the rays hit, listed twice
    pos[n - 1] = (0.0, 3.0, 0.0)  # nearest the origin, off the rays' path
    rot = np.broadcast_to(np.eye(3, dtype=np.float32), (n, 3, 3))
    half = np.full((n, 3), 0.5, np.float32)
    box = tuple(map(jnp.asarray, (pos, rot, half, np.ones(n, bool))))
    angles = np.linspace(-0.05, 0.05, 2 * ray_kernel.BLOCK)
    dirs = jnp.asarray(np.stack([np.cos(angles), np.sin(angles), 0 * angles], -1), jnp.float32)
    origin = jnp.zeros(3, jnp.float32)
    group = ray_kernel.GROUP
    groups = ray_kernel._enclose(ray_kernel._padded(ray_kernel._world_params(
        *box, rays.EXACT), group)[16:22], group)
    start = ray_kernel._cast_inputs(box[0], box[3], groups, origin, group)[3]
    assert int(start) == (n - 1) // group
    for kw in ({}, {"from_start": True}, {"group": 1}, {"skip": False}, {"walk": "tree"}):
        kw = {"walk": "sweep", **kw}
        t, c = (np.asarray(a) for a in ray_kernel.cast_boxes(*box, origin, dirs, rays.EXACT,
                                                             **kw))
        np.testing.assert_allclose(t, 4.5 / np.cos(angles), rtol=1e-6)
        assert np.all(c == 0), kw


@pytest.mark.skipif(jax.default_backend() != "gpu", reason="needs a GPU: the compiled "
                    "Triton kernel (the CPU runs it interpreted, above)")
def test_the_compiled_kernel_keeps_every_hit_from_anywhere_in_a_long_tunnel():
    """On a GPU: the middle cell's list cast from random poses all along 600 m (up to 300 m
    away), as benchmarks.raycast --box-test does, where a first sphere test lost hits."""
    from jaxheading.sim import ray_kernel

    world = make_world(LONG)
    scene = rays.scene_of(world)
    boxes = scene.cell_boxes[rays.scene_size(world)[2] // 2]
    box, origin, dirs = _camera_casts(world, scene, boxes, (80, 60), 64, seed=0)
    xla = jax.jit(jax.vmap(lambda o, v: rays._nearest(rays._box_hits(*box, o, v))[0]))
    kernel = jax.jit(jax.vmap(lambda o, v: ray_kernel.cast_boxes(
        *box, o, v, rays.EXACT, interpret=False)[0]))
    want, got = np.asarray(xla(origin, dirs)), np.asarray(kernel(origin, dirs))
    assert np.array_equal(np.isinf(got), np.isinf(want)) and np.isfinite(want).any()
    hit = np.isfinite(want)
    np.testing.assert_allclose(got[hit], want[hit], rtol=1e-6, atol=1e-4)
    # the whole tunnel as one list, walked down the kernel's tree, against mj_ray
    origins, dirs = _rays(world, np.random.default_rng(6), n_origins=8, per=256)
    _assert_casts_equal_mj_ray(world, scene, origins, dirs, 256, "pallas", "every")


def test_the_kernel_is_chosen_per_platform_when_lowered():
    """'auto' lowers the Pallas kernel for CUDA and XLA's test for the CPU, in one trace:
    a program placed on the host CPU of a GPU machine must not meet the GPU kernel. A
    long tunnel is one pass down the kernel's tree on CUDA, the cells' sweep (a while
    loop) on the CPU."""
    from jaxheading.sim import ray_kernel

    scene = rays.scene_of(make_world(LONG))
    cast = jax.jit(lambda o, v: rays.cast_scene(scene, o, v, kernel="auto"))
    args = (jnp.zeros(3), jnp.ones((64, 3)) / np.sqrt(3.0))
    text = {p: cast.trace(*args).lower(lowering_platforms=(p,)).as_text()
            for p in ("cuda", "cpu")}
    assert "triton" in text["cuda"] and "triton" not in text["cpu"]
    assert "stablehlo.while" in text["cpu"] and "stablehlo.while" not in text["cuda"]
    with pytest.raises(ValueError, match="ray kernel 'cuda'"):
        ray_kernel.nearest_listed(None, None, None, None, None, None, kernel="cuda")


@pytest.mark.parametrize("walk", ray_kernel_walks := ("tree", "sweep"))
def test_the_kernels_capsules_equal_the_row_wise_test(world, walk):
    """The capsules tested in the ray kernel after its walk of the boxes (each skipped by
    its bounds), against XLA's row-wise test that the mj_ray tests check: the same
    distances to float32 rounding, the same geom, the capsules at list positions after
    the boxes; of a box and a capsule at one distance the box, and of two copies of a
    capsule the first."""
    from jaxheading.sim import ray_kernel

    assert ray_kernel.WALKS == ray_kernel_walks
    scene = rays.scene_of(world)
    n_box, n_cap = scene.box_pos.shape[0], scene.cap_pos.shape[0]
    if not n_cap:
        pytest.skip("no capsules in this tunnel")
    box = (scene.box_pos, scene.box_rot, scene.box_half, scene.live[:n_box])
    cap = (scene.cap_pos, scene.cap_rot, scene.cap_size, scene.live[n_box:])
    origins, dirs = _rays(world, np.random.default_rng(5), per=300)
    o = jnp.asarray(origins[::300], jnp.float32)
    v = jnp.asarray(dirs.reshape(-1, 300, 3), jnp.float32)
    rows = lambda box, cap: jax.jit(jax.vmap(lambda o, v: rays._then_capsules(
        rays._nearest(rays._box_hits(*box, o, v)), cap, box[0].shape[0], o, v)))(o, v)
    kernel = lambda box, cap: jax.jit(jax.vmap(lambda o, v: ray_kernel.cast_boxes(
        *box, o, v, rays.EXACT, caps=cap, walk=walk)))(o, v)
    (t, c), (t_rows, c_rows) = (tuple(map(np.asarray, f(box, cap))) for f in (kernel, rows))
    on_cap = np.isfinite(t) & (c >= n_box)
    assert on_cap.sum() >= 5  # some rays meet a capsule first
    hit = np.isfinite(t_rows)
    assert np.array_equal(np.isfinite(t), hit)
    np.testing.assert_allclose(t[hit], t_rows[hit], rtol=1e-6, atol=1e-5)
    # XLA's row-wise min may swap boxes within float32 rounding (`rays._nearest`), at seams
    swapped = hit & (c != c_rows)
    assert swapped.mean() < 0.01 and np.all(c[swapped] < n_box) and np.all(c_rows[swapped] < n_box)
    assert np.array_equal(c[on_cap], c_rows[on_cap])
    twice = tuple(jnp.concatenate([a, a]) for a in cap)  # every capsule tied with a copy
    t2, c2 = map(np.asarray, kernel(box, twice))
    np.testing.assert_array_equal(t2, t)
    assert np.array_equal(c2[on_cap], c[on_cap])  # the first copy
    # a box whose face and a capsule's side both lie 4.5 m down the rays: the box
    ray_x = jnp.tile(jnp.asarray([[1.0, 0.0, 0.0]], jnp.float32), (ray_kernel.BLOCK, 1))
    one = lambda centre, shape: (jnp.asarray([centre], jnp.float32), jnp.eye(3)[None],
                                 jnp.asarray([shape], jnp.float32), jnp.ones(1, bool))
    face, side = one((5.0, 0.0, 0.0), (0.5, 0.5, 0.5)), one((5.0, 0.0, 0.0), (0.5, 1.0))
    far = one((50.0, 0.0, 0.0), (0.5, 0.5, 0.5))
    for boxes, want in (((face,), 0), ((far,), 1)):
        t, c = ray_kernel.cast_boxes(*boxes[0], jnp.zeros(3), ray_x, rays.EXACT, caps=side,
                                     walk=walk)
        np.testing.assert_array_equal(np.asarray(t), 4.5)
        np.testing.assert_array_equal(np.asarray(c), want)


def test_max_distance_reports_farther_hits_as_none():
    world = make_world(LONG)
    scene = rays.scene_of(world)
    rng = np.random.default_rng(1)
    o = jnp.asarray([40.0, 0.0, 1.2], jnp.float32)  # on the long S's see-through strip
    v = np.concatenate([rng.normal(size=(100, 3)),
                        [1.0, 0.0, 0.0] * rng.choice([-1.0, 1.0], (100, 1))
                        + rng.normal(0, 0.004, (100, 3))])
    v = jnp.asarray(v / np.linalg.norm(v, axis=1, keepdims=True), jnp.float32)
    cast = jax.jit(rays.cast_scene)
    full, _ = cast(scene, o, v)
    cut, col = cast(scene, o, v, 18.0)
    full, cut, col = (np.asarray(a) for a in (full, cut, col))
    near = full <= 18.0
    assert near.any() and (~near).any()
    np.testing.assert_array_equal(cut[near], full[near])
    assert np.all(np.isinf(cut[~near])) and np.all(col[~near] == -1)


def test_lists_do_not_grow_with_the_tunnel():
    short, long = (rays.scene_size(make_world(dataclasses.replace(LONG, length=length)))
                   for length in (300.0, 2000.0))
    assert long[0] > 6 * short[0]  # boxes: the scene grows
    assert long[3:] == short[3:]  # every list's width does not


def test_a_batch_of_different_tunnels_is_one_vmap():
    worlds = [make_world(LONG), make_world(CLUTTERED)]
    stacked = rays.stack_scenes(worlds)
    rng = np.random.default_rng(2)
    origins, dirs = [], []
    for w in worlds:
        o, v = _rays(w, rng, n_origins=1, per=150)
        origins.append(o[0])
        dirs.append(v)
    got, _ = jax.jit(jax.vmap(rays.cast_scene))(
        stacked, jnp.asarray(np.stack(origins), jnp.float32),
        jnp.asarray(np.stack(dirs), jnp.float32))
    for i, w in enumerate(worlds):
        alone, _ = jax.jit(rays.cast_scene)(rays.scene_of(w),
                                            jnp.asarray(origins[i], jnp.float32),
                                            jnp.asarray(dirs[i], jnp.float32))
        np.testing.assert_array_equal(np.asarray(got[i]), np.asarray(alone))


def test_range_gradient_is_finite_and_matches_finite_differences():
    world = make_world(LONG)
    scene = rays.scene_of(world)
    rng = np.random.default_rng(3)
    origins, dirs = _rays(world, rng, n_origins=1, per=60)
    v = jnp.asarray(dirs, jnp.float32)

    def total(o):
        t, _, hit = rays.trace_scene(scene, o, v, 18.0)
        return jnp.sum(jnp.where(hit, t, 0.0))

    o = jnp.asarray(origins[0], jnp.float32)
    g = np.asarray(jax.jit(jax.grad(total))(o))
    total = jax.jit(total)
    assert np.all(np.isfinite(g))
    eps = 1e-3
    for axis in range(3):
        step = jnp.zeros(3).at[axis].set(eps)
        fd = (total(o + step) - total(o - step)) / (2 * eps)
        # hits that switch geoms within +-1 mm move the sum by a little: 2% + 0.05 m
        assert abs(float(fd) - g[axis]) <= 0.02 * abs(g[axis]) + 0.05


def test_flight_in_a_long_tunnel_equals_the_unculled_one(monkeypatch):
    from jaxheading.params import default_params
    from jaxheading.sim.rollout import FlightConfig, fly

    world = make_world(LONG)
    config = FlightConfig(method="lidar", duration=5.0)
    keys = jax.random.split(jax.random.key(4), 2)
    flight = lambda k: fly(world, config, default_params("lidar"), k)[0]
    culled = jax.jit(flight)(keys)
    monkeypatch.setattr(rays, "_small", lambda s: True)  # every ray against every geom
    every = jax.jit(flight)(keys)
    for name in ("progress", "rms_lateral", "min_clearance", "rms_yaw_rate"):
        np.testing.assert_allclose(np.asarray(getattr(culled, name)),
                                   np.asarray(getattr(every, name)), rtol=1e-5, atol=1e-6)
    assert float(np.min(culled.progress)) > 2.0  # they flew


def test_a_2_km_tunnel_flies():
    from jaxheading.params import default_params
    from jaxheading.sim.rollout import FlightConfig, fly

    world = make_world(dataclasses.replace(LONG, length=2000.0))
    config = FlightConfig(method="lidar", duration=4.0)
    metrics, _ = jax.jit(lambda k: fly(world, config, default_params("lidar"), k))(
        jax.random.split(jax.random.key(5), 2))
    assert np.all(np.isfinite(np.asarray(metrics.rms_lateral)))
    assert not np.any(np.asarray(metrics.crashed))
    assert np.all(np.asarray(metrics.progress) > 1.0)


def _dots(jaxpr):
    """Every dot_general's precision in a jaxpr, sub-jaxprs (loops, conds) included."""
    from jax.extend.core import jaxprs_in_params

    found = []
    for eqn in jaxpr.eqns:
        if eqn.primitive.name == "dot_general":
            found.append(eqn.params["precision"])
        for sub in jaxprs_in_params(eqn.params):
            found.extend(_dots(sub))
    return found


def test_every_geometric_dot_is_exact_float32():
    """A GPU runs default-precision float32 dots in TF32, which puts decimetres into
    positions hundreds of metres down a tunnel (the culled cast then skipped geometry on an
    H100): the lidar scan, the camera, the truth and the metrics ask for HIGHEST."""
    from jaxheading.sim.bank import tunnel_of
    from jaxheading.sim.camera import CameraParams, render_scene_linear
    from jaxheading.sim.lidar import LidarSensor, lidar_scan_scene
    from jaxheading.sim.metrics import locate
    from jaxheading.sim.truth import centreline_of, farthest_visible_x_in, pursuit_x_in

    world = make_world(LONG)
    scene, line, camera = rays.scene_of(world), centreline_of(world), CameraParams(width=8,
                                                                                   height=6)
    middle = world.meta.centre[len(world.meta.s) // 2] + [0, 0, 1.0]
    qpos = jnp.asarray(world.model.qpos0, jnp.float32).at[:3].set(jnp.asarray(middle))
    cluttered = tunnel_of(make_world(CLUTTERED)).arrays  # the metrics' dots are the clutter's
    traced = {
        "lidar": (lambda q: lidar_scan_scene(scene, LidarSensor(), q, jax.random.key(0))),
        "camera": (lambda q: render_scene_linear(scene, camera, q)),
        "truth": (lambda q: farthest_visible_x_in(line, scene, camera, q)),
        "pursuit": (lambda q: pursuit_x_in(line, camera, q)),
        "metrics": (lambda q: locate(cluttered, q[:3], jnp.int32(100))),
    }
    for name, fn in traced.items():
        dots = _dots(jax.make_jaxpr(fn)(qpos).jaxpr)
        assert dots, f"{name}: no dot found, so this test checks nothing there"
        highest = (jax.lax.Precision.HIGHEST, jax.lax.Precision.HIGHEST)
        assert all(p == highest for p in dots), f"{name}: {dots}"


@pytest.mark.parametrize("m", [1, 3, 20])
def test_narrow_matmul_equals_a_float64_matmul(m):
    """The multiply-adds that replace 3-wide GEMMs (pixel rays, texture phases) equal
    NumPy's float64 product to float32 rounding, at the coordinates of a 2 km tunnel,
    batched as the sensors batch them."""
    rng = np.random.default_rng(m)
    a = (rng.standard_normal((4, 50, 3)) * [2000.0, 5.0, 3.0]).astype(np.float32)
    b = rng.standard_normal((3, m)).astype(np.float32)
    want = a.astype(np.float64) @ b.astype(np.float64)
    got = jax.jit(jax.vmap(lambda x: rays.narrow_matmul(x, b)))(a)
    scale = np.abs(a.astype(np.float64)) @ np.abs(b.astype(np.float64))
    assert got.shape == want.shape and got.dtype == jnp.float32
    assert np.all(np.abs(np.asarray(got, np.float64) - want) <= 4 * 2**-24 * scale)
