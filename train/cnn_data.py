"""Labelled tunnel images for the heading CNN, rendered on the device.

One sample: a random tunnel of the set, a random pose in it (`sim.truth.random_pose_in`),
the camera frame (`sim.camera.render_scene`, noise from the key; with
`DataSettings.randomise`, `sim.randomise.render_randomised`: lights, walls, dust, sensor,
blur, resolution, FoV and a pitch/roll of the sensor head drawn per frame from the key,
the truth computed with the drawn pose and FoV), and

    x        the CNN input: grey, area-resized to 128x128, in [0, 1] (jaxheading.cnn)
    label    (i) the paper's label: method a's centroid on the frame area-resized to
             512x512 (paper 2.2.3: "[0, 511] -> [0, 1]"), as sx / 512 in [0, 1]
    truth    (ii) the geometric truth: the image x of the farthest visible centreline
             point / W (sim.truth), with `truth_ok` False where none is visible
    pursuit  (iii) a steering target: the image x of the centreline point
             `sim.truth.PURSUIT_LOOKAHEAD` m ahead / W, clipped to the frame
             (`sim.truth.pursuit_x_in`); NaN for real images and older shards

`sample_batch` is pure and jittable, so the training step can draw a fresh batch on the
device with no host round trip. `generate` draws N samples in fixed-size jitted chunks;
`save_shards` / `load_shards` keep them as sharded .npz files for reuse, and
`label_folder` labels a folder of real images with method a the same way.
"""

from __future__ import annotations

import dataclasses
import io
import json
import math
import zipfile
import zlib
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import PartitionSpec as P

import jaxheading as jh
from jaxheading._image import area_resize
from jaxheading.cnn import INPUT_SIZE, preprocess
from jaxheading.runtime.conventions import MAX_PIXELS
from jaxheading.runtime.schema import PAPER
from jaxheading.sim.camera import CameraParams, render_scene
from jaxheading.sim.randomise import Randomisation, render_randomised
from jaxheading.sim.truth import farthest_visible_x_in, pursuit_x_in, random_pose_in, stack_tunnels
from jaxheading.sim.tunnel import LIMITS as TUNNEL_LIMITS
from jaxheading.sim.tunnel import random_tunnel
from jaxheading.sim.world import make_world
from jaxheading.train.files import write_atomic
from jaxheading.train.limits import check_number

__all__ = ["DataSettings", "TunnelSet", "tunnel_set", "sample", "sample_batch", "generate",
           "save_shards", "read_shard", "load_shards", "label_folder", "LABEL_SIZE", "FIELDS"]

LABEL_SIZE = PAPER.cnn_label_size  # paper: the offline labels come from 512x512 images
FIELDS = ("x", "label", "truth", "truth_ok", "pursuit")


@dataclasses.dataclass(frozen=True)
class DataSettings:
    """How frames are made. The render is what the camera delivers before resizing."""

    width: int = PAPER.image_width  # the PS Eye's native 640x480
    height: int = PAPER.image_height
    max_yaw: float = 0.5  # rad off the tangent
    margin: float = 0.6  # m kept from the walls
    label_size: int = LABEL_SIZE
    randomise: bool = False  # domain randomisation, `sim.randomise.Randomisation()`'s ranges

    def __post_init__(self):
        """ValueError naming a field out of its range: what a settings file may hold."""
        side = (int, 2, 8192, False)
        for name in ("width", "height", "label_size"):
            check_number(name, getattr(self, name), side)
        for name, most in (("width * height", self.width * self.height),
                           ("label_size ** 2", self.label_size ** 2)):
            if most > MAX_PIXELS:
                raise ValueError(f"{name} must be at most {MAX_PIXELS} pixels, got {most}")
        check_number("max_yaw", self.max_yaw, ((int, float), 0, math.pi, False))
        check_number("margin", self.margin, ((int, float), 0, TUNNEL_LIMITS["width"] / 2, False))
        if not isinstance(self.randomise, bool):
            raise ValueError(f"randomise must be true or false, got {self.randomise!r}")

    def camera(self) -> CameraParams:
        return CameraParams(width=self.width, height=self.height)


@dataclasses.dataclass(frozen=True)
class TunnelSet:
    """Tunnels stacked for vmap: a `Centreline` and a `Scene` with a leading axis."""

    seeds: tuple
    line: object
    scene: object

    @property
    def size(self) -> int:
        return len(self.seeds)


def tunnel_set(seeds, family: str = "") -> TunnelSet:
    """The tunnels of `seeds`, ready to sample from: `random:SEED` (family ""), or the
    draws of a tunnel family (`sim.families.load_family`; their geometry only: the
    frames' sensor values come from `DataSettings`)."""
    seeds = tuple(int(s) for s in seeds)
    if not seeds:
        raise ValueError("need at least one tunnel seed")
    if family:
        from jaxheading.sim.families import draw, load_family

        fam = load_family(family)
        specs = [draw(fam, s).spec for s in seeds]
    else:
        specs = [random_tunnel(s) for s in seeds]
    line, scene = stack_tunnels([make_world(spec) for spec in specs])
    return TunnelSet(seeds=seeds, line=line, scene=scene)


def _resize_rgb(image, size: int):
    """(H, W, 3) uint8 -> (size, size, 3) uint8, area-resized like the paper's dataset."""
    return jnp.round(area_resize(image.astype(jnp.float32), size, size)).astype(jnp.uint8)


def paper_label(image, size: int = LABEL_SIZE, with_valid: bool = False):
    """Label (i) of one frame: method a's sx on the size x size resize, / size (and its
    valid flag, with `with_valid`)."""
    result = jh.depth_heading(jh.DepthParams(), _resize_rgb(image, size))
    return (result.sx / size, result.valid) if with_valid else result.sx / size


def sample(tunnels: TunnelSet, settings: DataSettings, key):
    """One labelled frame (the module docstring's fields) from a random tunnel and pose."""
    k_tunnel, k_pose, k_noise = jax.random.split(key, 3)
    t = jax.random.randint(k_tunnel, (), 0, tunnels.size)
    line = jax.tree.map(lambda a: a[t], tunnels.line)
    scene = jax.tree.map(lambda a: a[t], tunnels.scene)
    qpos = random_pose_in(line, k_pose, settings.max_yaw, settings.margin)
    camera = settings.camera()
    if settings.randomise:
        image, _, qpos, fov = render_randomised(scene, camera, Randomisation(), qpos, k_noise)
    else:
        (image, _), fov = render_scene(scene, camera, qpos, k_noise), None
    truth_x, truth_ok = farthest_visible_x_in(line, scene, camera, qpos, fov=fov)
    pursuit_x, _ = pursuit_x_in(line, camera, qpos, fov=fov)
    return dict(x=preprocess(image, INPUT_SIZE), label=paper_label(image, settings.label_size),
                truth=truth_x / settings.width, truth_ok=truth_ok,
                pursuit=pursuit_x / settings.width)


def sample_batch(tunnels: TunnelSet, settings: DataSettings, key, batch: int,
                 chunk: int = 32, mesh=None):
    """`batch` samples, each from its own split of `key`: dict of (batch, ...) arrays.

    Rendered `chunk` at a time (a `lax.map` over vmapped chunks): the ray caster's
    (rays x geoms) work per frame is large, and a whole batch at once would not fit.
    With a `mesh` (axis "batch"), each device renders its share of the batch, `chunk` at
    a time.
    """
    keys = jax.random.split(key, batch)
    draw = jax.vmap(lambda k: sample(tunnels, settings, k))

    def chunked(keys):
        n = keys.shape[0]
        if n <= chunk or n % chunk:
            return draw(keys)
        out = jax.lax.map(draw, keys.reshape(n // chunk, chunk))
        return jax.tree.map(lambda a: a.reshape((n,) + a.shape[2:]), out)

    if mesh is None:
        return chunked(keys)
    # each device renders its own slice (shard_map): the GPU ray kernel is a custom call
    # XLA's partitioner has no rule to split
    return jax.shard_map(chunked, mesh=mesh, in_specs=P("batch"), out_specs=P("batch"),
                         check_vma=False)(keys)


def generate(tunnels: TunnelSet, settings: DataSettings, key, n: int, chunk: int = 64,
             progress=None) -> dict:
    """n samples as host NumPy arrays, drawn in jitted chunks of `chunk` (one compile)."""
    if n < 1 or chunk < 1:
        raise ValueError(f"need n >= 1 and chunk >= 1, got {n}, {chunk}")
    draw = jax.jit(lambda k: sample_batch(tunnels, settings, k, chunk, chunk))
    parts = []
    for i in range(-(-n // chunk)):
        parts.append(jax.device_get(draw(jax.random.fold_in(key, i))))
        if progress:
            progress(min(chunk, n - i * chunk))
    return {f: np.concatenate([p[f] for p in parts])[:n] for f in FIELDS}


def save_shards(out, data: dict, shard: int = 4096, meta: dict | None = None) -> list[Path]:
    """Write `data` as OUT/shard_00000.npz ... (`shard` samples each) and OUT/meta.json."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    n = len(data["x"])
    paths = []
    for i, start in enumerate(range(0, n, shard)):
        path = out / f"shard_{i:05d}.npz"
        buffer = io.BytesIO()
        np.savez_compressed(buffer, **{f: data[f][start:start + shard] for f in FIELDS})
        paths.append(write_atomic(path, buffer.getvalue()))
    # meta.json last: a cache without it (a kill while writing) is rendered again
    write_atomic(out / "meta.json", json.dumps({"samples": n, **(meta or {})}, indent=1))
    return paths


def shard_paths(folder) -> list:
    """The shard_*.npz files of `folder`, sorted; ValueError naming it when there are none."""
    if not Path(folder).is_dir():
        raise ValueError(f"{folder}: no such folder (of shard_*.npz files)")
    paths = sorted(Path(folder).glob("shard_*.npz"))
    if not paths:
        raise ValueError(f"{folder}: no shard_*.npz files")
    return paths


def image_paths(folder) -> list:
    """The PNG and JPEG files of `folder`, sorted; ValueError naming it when there are none."""
    if not Path(folder).is_dir():
        raise ValueError(f"{folder}: no such folder (of PNG or JPEG images)")
    paths = sorted(p for p in Path(folder).iterdir()
                   if p.suffix.lower() in (".png", ".jpg", ".jpeg"))
    if not paths:
        raise ValueError(f"{folder}: no PNG or JPEG images")
    return paths


def read_shard(path) -> dict:
    """The FIELDS of one shard `save_shards` wrote (`pursuit` NaN where an older shard lacks
    it). Anything else (not a .npz archive, a damaged one, a field missing or of another
    shape or length, frames holding NaN) is an InputError naming the file; nothing in it is
    ever unpickled."""
    from jaxheading.io import InputError

    try:
        with open(path, "rb") as f:
            if f.read(4) != b"PK\x03\x04":  # else np.load tries it as a pickle, and says so
                raise InputError(f"{path}: not a .npz shard (no zip archive)")
        with np.load(path, allow_pickle=False) as z:
            missing = set(FIELDS) - set(z.files) - {"pursuit"}  # older shards lack it
            if missing:
                raise InputError(f"{path} lacks {sorted(missing)}")
            part = {f: z[f] for f in FIELDS if f in z.files}
    except InputError:
        raise
    except (OSError, EOFError, ValueError, zipfile.BadZipFile, zlib.error) as err:
        raise InputError(f"{path}: not a readable .npz shard ({err})") from None
    n = part["label"].shape[0] if part["label"].ndim == 1 else -1
    part.setdefault("pursuit", np.full(max(n, 0), np.nan, np.float32))
    want = {f: (n, INPUT_SIZE, INPUT_SIZE, 1) if f == "x" else (n,) for f in FIELDS}
    for f, a in part.items():  # what `sample` makes: a frame and four numbers per sample
        if a.shape != want[f] or a.dtype.kind not in "biuf":
            raise InputError(f"{path}: {f} is {a.dtype} of shape {a.shape}; a shard holds "
                             f"N frames x of shape (N, {INPUT_SIZE}, {INPUT_SIZE}, 1) and "
                             f"N numbers each of {', '.join(FIELDS[1:])}")
    if not np.isfinite(part["x"]).all():
        raise InputError(f"{path}: x holds NaN or inf")
    return part


def load_shards(folder) -> dict:
    """Read every shard_*.npz in `folder` back into one dict of arrays (`read_shard`)."""
    from jaxheading.io import InputError

    parts = [read_shard(path) for path in shard_paths(folder)]
    if not sum(len(p["x"]) for p in parts):
        raise InputError(f"{folder}: its shards hold no frames")
    return {f: np.concatenate([p[f] for p in parts]) for f in FIELDS}


def label_folder(folder, size: int = LABEL_SIZE, progress=None, log=print) -> dict:
    """Real images (PNG/JPEG) in `folder`, labelled by method a like the sim frames.

    There is no geometric truth for them: `truth` is NaN and `truth_ok` False. An image
    method a finds nothing in (valid=False: a constant frame) has no label and is left
    out, said in `log`; ValueError naming the file that cannot be read, or when no image
    is left.
    """
    from jaxheading.io import InputError, load_image

    paths = image_paths(folder)
    label = jax.jit(lambda im: (preprocess(im, INPUT_SIZE), *paper_label(im, size, True)))
    xs, labels, unlabelled = [], [], []
    for path in paths:
        try:
            image = load_image(path)
        except (ValueError, OSError) as err:  # an InputError: a data error, named
            raise InputError(f"{path}: {err}") from None
        if image.ndim == 2:
            image = np.repeat(image[..., None], 3, axis=-1)
        x, y, valid = label(jnp.asarray(image[..., :3]))
        if bool(valid):
            xs.append(np.asarray(x))
            labels.append(float(y))
        else:
            unlabelled.append(path.name)
        if progress:
            progress(1)
    if unlabelled:
        log(f"{folder}: {len(unlabelled)} image(s) method a finds nothing in, left out: "
            f"{', '.join(unlabelled[:5])}{' ...' if len(unlabelled) > 5 else ''}")
    if not xs:
        raise ValueError(f"{folder}: method a labels none of its {len(paths)} image(s)")
    n = len(xs)
    return dict(x=np.stack(xs), label=np.asarray(labels, np.float32),
                truth=np.full(n, np.nan, np.float32), truth_ok=np.zeros(n, bool),
                pursuit=np.full(n, np.nan, np.float32))
