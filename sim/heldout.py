"""Held-out camera frames with their geometric truth, drawn by either renderer.

A frame set is `n` random poses (`sim.truth.random_pose_in`) spread round robin over the
tunnels of some family draws, each with the truth (the image x of the farthest visible
centreline point, `sim.truth`), rendered by

  - "sim": the project's ray-cast camera (`sim.camera.render_scene`), or
  - "gl":  MuJoCo's OpenGL renderer (`sim.gl_render.GLRenderer`), an independent one,
  - "gl-raw": the same, its 8-bit linear colour as it is (no sensor noise, no gamma: a
    camera whose response nobody modelled, much darker in the far field),

with the same poses, the same intrinsics and each tunnel's own sensor values (its family
draw's dust, LED power, exposure, noise). Same (draws, camera, n, seed): same poses and
truth for both renderers, so their figures compare frame for frame.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from jaxheading.sim.bank import camera_with
from jaxheading.sim.camera import CameraParams, render_scene
from jaxheading.sim.rays import scene_of
from jaxheading.sim.truth import centreline_of, farthest_visible_x_in, random_pose_in

__all__ = ["RENDERERS", "frame_set", "score"]

RENDERERS = ("sim", "gl", "gl-raw")


@jax.jit
def _poses_and_truth(line, scene, camera, keys):
    def one(key):
        qpos = random_pose_in(line, key)
        x, ok = farthest_visible_x_in(line, scene, camera, qpos)
        return qpos, x, ok

    return jax.vmap(one)(keys)


@jax.jit
def _render_sim(scene, camera, qpos, keys):
    return jax.vmap(lambda q, k: render_scene(scene, camera, q, k)[0])(qpos, keys)


def frame_set(draws, camera: CameraParams, n: int, seed: int, renderer: str = "sim",
              batch: int = 32, progress=None) -> dict:
    """`n` frames over `draws` (a list of `sim.families.Draw`), as host arrays:

    image (n, H, W, 3) uint8, truth (n,) image x in px, truth_ok (n,) bool,
    qpos (n, 7), tunnel (n,) index into `draws`.
    """
    from jaxheading.sim.world import make_world

    if renderer not in RENDERERS:
        raise ValueError(f"renderer must be one of {RENDERERS}, got {renderer!r}")
    if n < 1 or not draws:
        raise ValueError(f"need n >= 1 and at least one tunnel, got {n}, {len(draws)}")
    counts = [len(range(t, n, len(draws))) for t in range(len(draws))]
    parts = []
    for t, (d, count) in enumerate(zip(draws, counts, strict=True)):
        if not count:
            continue
        world = make_world(d.spec)
        line, scene = centreline_of(world), scene_of(world)
        cam = camera_with(camera, d.sensors)
        k_pose, k_noise = jax.random.split(jax.random.fold_in(jax.random.key(seed), t))
        keys = jax.random.split(k_pose, count)
        qpos, truth, ok = jax.device_get(_poses_and_truth(line, scene, cam, keys))
        k_noise = jax.random.split(k_noise, count)
        if renderer == "sim":
            images = np.concatenate([
                np.asarray(_render_sim(scene, cam, jnp.asarray(qpos[i:i + batch]),
                                       k_noise[i:i + batch]))
                for i in range(0, count, batch)])
        else:
            from jaxheading.sim.gl_render import GLRenderer

            with GLRenderer(d.spec, cam) as gl:
                images = np.stack([gl.linear(q) if renderer == "gl-raw" else gl.render(q, k)
                                   for q, k in zip(qpos, k_noise, strict=True)])
        parts.append(dict(image=images, truth=np.asarray(truth, np.float32),
                          truth_ok=np.asarray(ok, bool), qpos=np.asarray(qpos, np.float32),
                          tunnel=np.full(count, t, np.int32)))
        if progress:
            progress(count)
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


def score(sx, truth, truth_ok, width: float) -> dict:
    """Figures of estimates `sx` (px) against the truth (px) on the frames with one:

    error: mean |sx - truth| / width; side: fraction with sx on the truth's side of the
    image centre; corr: Pearson correlation of sx and truth; thirds: fraction in the same
    third of the image (a left / centre / right classifier's accuracy); frames: count.
    Non-finite estimates count as wrong (error 0.5, wrong side and third).
    """
    ok = np.asarray(truth_ok, bool)
    sx = np.asarray(sx, np.float64)[ok] / width
    truth = np.asarray(truth, np.float64)[ok] / width
    if not ok.any():
        return dict(frames=0, error=float("nan"), side=float("nan"), corr=float("nan"),
                    thirds=float("nan"))
    finite = np.isfinite(sx)
    err = np.where(finite, np.abs(sx - truth), 0.5)
    side = finite & (np.sign(sx - 0.5) == np.sign(truth - 0.5))
    third = lambda x: np.clip(np.floor(3 * x), 0, 2)
    corr = (float(np.corrcoef(sx[finite], truth[finite])[0, 1])
            if finite.sum() > 2 and np.std(sx[finite]) > 0 else float("nan"))
    return dict(frames=int(ok.sum()), error=float(err.mean()), side=float(side.mean()),
                corr=corr, thirds=float((finite & (third(sx) == third(truth))).mean()))
