"""Train the heading CNN (jaxheading.cnn) on sim frames: the paper's recipe by default.

Paper 2.2.3: MAPE loss, Adam with lr 1e-3 and Keras-style decay 5e-6 per update
(lr_t = lr / (1 + decay t)), 200 epochs of 150 steps, 70/30 train/validation split.

Targets (`label`, `LABELS`):
  - "paper": label (i), method a's centroid on the 512x512 frame, with the paper's MAPE
    loss. The CNN then learns method a, bias included.
  - "truth": label (ii), the image x of the farthest visible centreline point
    (`sim.truth`), with a cross-entropy loss on the logit over the frames that have one
    (`soft_cross_entropy`; MAPE divides by the target, and the truth reaches 0 at the
    image's left edge). The CNN then learns where the tunnel goes.
  - "pursuit": label (iii), the image x of the centreline point 2 m ahead
    (`sim.truth.pursuit_x_in`), with the same loss: a steering target. Steered at, it keeps
    the MAV on the centreline, where the farthest visible point cuts the bends
    (BENCHMARKS.md, "What heading regulation alone can do").

Data (train.cnn_data), one of:
  - stream (`images=0`): every step renders a fresh batch from the training tunnels inside
    the jitted step, on the device; the validation set is a fixed draw from the same
    tunnels;
  - pool (`images=N`): N frames rendered once (or read from shards), shuffled and split
    70/30, and each step draws a batch from the 70% part.
Mirroring (`mirror`, on in the CPU and GPU recipes, off in the paper's): each training
frame is flipped left-right with probability 1/2 and its target with it (sx -> 1 - sx,
exact for (ii) and (iii) in continuous pixel coordinates, and for (i) up to method a's
rounding). A tunnel turns either way, so a network that prefers one side has learnt the
training tunnels, not tunnels; this doubles a pool's looks for free.

Either way a held-out set from tunnels never used for training (`test_seeds`) measures
generalisation; that is the figure to compare with the paper's 12.9% validation MAPE.

The step is data parallel: the batch is sharded over a 1-D mesh of every device
(NamedSharding), the parameters replicated; XLA inserts the gradient all-reduce.
Checkpoints (Orbax) are written after every epoch; `train` resumes from the latest.

Precision (`precision`, `PRECISIONS`): "float32", the default, or "bfloat16", mixed
precision for GPUs (bf16 on a CPU is emulated, and slower than float32). The weights, the
optimizer state, the loss and the update stay float32; the step differentiates the same
network built with flax's dtype=bfloat16 (`HeadingCNN(dtype=...)`, param_dtype float32),
which casts the weights and the input at each conv and dense layer and returns a float32
logit, so the gradients arrive float32 through those casts. Evaluation, `weights.npz`
and the bundle use the float32 network. Layout: the convolutions stay flax's NHWC/HWIO
(XLA picks the device layouts), and the bf16 step's lowered program holds exactly the
needed casts more than float32's (per parameter one to bf16 and one of its gradient back,
plus the input, the logit and its cotangent: 19 converts at any batch and loss) and no
more transposes (both have the same two, of the dense kernels' gradients); XLA's CPU
backend compiles it to ~110 converts against float32's 6, emulating bf16 in float32.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import math
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import nnx
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from jaxheading import rate as _rate
from jaxheading.cnn import Architecture, HeadingCNN, weights_dict
from jaxheading.memory import free_bytes
from jaxheading.output import save_figure
from jaxheading.runtime.schema import CNN_LABELS, CNN_PRECISIONS, PAPER
from jaxheading.sim import families as _families
from jaxheading.sim.tunnel import read_json_object
from jaxheading.train.cnn_data import DataSettings, generate, sample_batch, tunnel_set
from jaxheading.train.files import write_atomic
from jaxheading.train.limits import NUMBERS, check_number
from jaxheading.train.report import write_json

__all__ = ["TrainSettings", "CheckpointUnreadable", "LABELS", "PRECISIONS", "mape",
           "soft_cross_entropy", "targets",
           "make_optimizer", "make_step", "mirror_half", "replicate", "evaluate", "train",
           "CPU_DEFAULTS", "GPU_DEFAULTS"]

_EPS = 1e-7  # Keras clips |y| at epsilon in MAPE
LABELS = CNN_LABELS  # what the CNN regresses: label (ii) or (i), the module docstring
PRECISIONS = CNN_PRECISIONS  # the training step's compute dtype, the module docstring


@dataclasses.dataclass(frozen=True)
class TrainSettings:
    """Everything that defines a training run (saved as OUT/settings.json)."""

    epochs: int = PAPER.cnn_epochs
    steps: int = PAPER.cnn_steps  # per epoch
    batch: int = 32
    lr: float = 1e-3
    decay: float = 5e-6
    split: float = 0.7
    images: int = 0  # 0: stream fresh frames every step; N: a pool of N frames
    train_seeds: tuple = tuple(range(100, 116))
    test_seeds: tuple = tuple(range(900, 908))  # held out: never seen in training
    eval_images: int = 512  # per evaluation set
    seed: int = 0
    label: str = "paper"
    family: str = ""  # "": the random tunnels random:SEED; else a family's draws (sim.families)
    precision: str = "float32"  # or "bfloat16": the step's convs and matmuls (module doc)
    mirror: bool = False  # flip half the training frames and their targets (module doc)
    arch: Architecture = Architecture()
    data: DataSettings = DataSettings()

    def __post_init__(self):
        """ValueError naming a field out of its range (`train.limits`, as the flags)."""
        for name in ("epochs", "steps", "batch", "images", "eval_images", "seed"):
            check_number(name, getattr(self, name))
        if self.images and self.images * self.split < self.batch:
            raise ValueError(f"a pool of {self.images} frames holds fewer than one batch "
                             f"({self.batch}) in its {self.split:.0%} training part")
        if not 0 < self.split < 1:
            raise ValueError(f"split must be in (0, 1), got {self.split!r}")
        if not (0 < self.lr < math.inf and 0 <= self.decay < math.inf):  # NaN fails too
            raise ValueError(f"lr must be a finite number > 0 and decay one >= 0, got "
                             f"{self.lr}, {self.decay}")
        if self.label not in LABELS:
            raise ValueError(f"label must be one of {LABELS}, got {self.label!r}")
        if self.precision not in PRECISIONS:
            raise ValueError(f"precision must be one of {PRECISIONS}, got {self.precision!r}")
        if not isinstance(self.mirror, bool):
            raise ValueError(f"mirror must be true or false, got {self.mirror!r}")
        if not isinstance(self.family, str):
            raise ValueError(f"family must be a name or a .json path, got {self.family!r}")
        if self.family:
            _families.load_family(self.family)  # a bad family fails here, in one line
        for name in ("train_seeds", "test_seeds"):
            seeds = getattr(self, name)
            if not isinstance(seeds, tuple):
                raise ValueError(f"{name} must be a tuple of seeds, got {seeds!r}")
            check_number(f"the number of {name}", len(seeds), NUMBERS["cnn_tunnels"])
            for seed in seeds:
                check_number(f"{name}: a seed", seed, NUMBERS["seed"])
        if set(self.train_seeds) & set(self.test_seeds):
            raise ValueError("train and test tunnels overlap: "
                             f"{sorted(set(self.train_seeds) & set(self.test_seeds))}")
        if not (isinstance(self.arch, Architecture) and isinstance(self.data, DataSettings)):
            raise ValueError(f"arch and data must be an Architecture and a DataSettings, got "
                             f"{self.arch!r}, {self.data!r}")

    def to_dict(self) -> dict:
        out = dataclasses.asdict(self)
        out.update(train_seeds=list(self.train_seeds), test_seeds=list(self.test_seeds),
                   arch=self.arch.to_dict())
        return out

    @classmethod
    def from_dict(cls, data: dict) -> TrainSettings:
        """The settings `to_dict` wrote (a field absent: its default); ValueError names an
        unknown or malformed field."""
        if not isinstance(data, dict):
            raise ValueError(f"settings must be an object, got {type(data).__name__}")
        fields = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - fields)
        if unknown:
            raise ValueError(f"unknown settings {unknown}; known: {sorted(fields)}")
        data = dict(data)
        try:
            if "arch" in data:
                data["arch"] = Architecture.from_dict(data["arch"])
            if "data" in data:
                data["data"] = DataSettings(**data["data"])
        except (TypeError, KeyError) as err:
            raise ValueError(f"arch or data: {err}") from None
        for name in ("train_seeds", "test_seeds"):
            if isinstance(data.get(name), list):
                data[name] = tuple(data[name])
        return cls(**data)


# Sized for a 2-core CPU (about 11 minutes): the sim camera's 160x120 frames, a pool,
# the geometric target, 24 tunnels of the `mixed` family (its held-out seeds for the
# test), domain randomisation (BENCHMARKS.md, "Camera methods on two renderers": on the
# second renderer it scores as the plain frames do, and hedges against looks not modelled).
CPU_DEFAULTS = dict(epochs=8, steps=30, batch=32, images=1536, eval_images=128,
                    label="truth", family="mixed", mirror=True,
                    train_seeds=tuple(_families.seeds(_families.FAMILIES["mixed"], "train", 24)),
                    test_seeds=tuple(_families.seeds(_families.FAMILIES["mixed"], "heldout", 3)),
                    data=DataSettings(width=160, height=120, randomise=True))
# The transfer recipe for one GPU: streamed frames (every step a fresh batch), 64 tunnels
# of the mixed family, rendered at 320x240 (the net sees 128x128 either way; a quarter of
# 640x480's rays per frame buys four times the frames).
GPU_DEFAULTS = dict(epochs=40, steps=150, batch=128, images=0, eval_images=1024,
                    label="truth", family="mixed", mirror=True,
                    train_seeds=tuple(_families.seeds(_families.FAMILIES["mixed"], "train", 64)),
                    test_seeds=tuple(_families.seeds(_families.FAMILIES["mixed"], "heldout", 16)),
                    data=DataSettings(width=320, height=240, randomise=True))


def mape(label, pred):
    """Mean absolute percentage error (%), Keras's definition."""
    return 100.0 * jnp.mean(jnp.abs(label - pred) / jnp.maximum(jnp.abs(label), _EPS))


def soft_cross_entropy(target, logit, weight):
    """Mean binary cross-entropy of sigmoid(logit) against targets in [0, 1], over the
    frames with weight 1. Its gradient, sigmoid(logit) - target, does not vanish where
    the sigmoid saturates (an MAE's does: a net pinned at 0 or 1 would stay there)."""
    loss = jnp.maximum(logit, 0) - logit * target + jnp.log1p(jnp.exp(-jnp.abs(logit)))
    return jnp.sum(weight * loss) / jnp.maximum(jnp.sum(weight), 1.0)


def targets(settings: TrainSettings, data: dict):
    """(target, weight) arrays of a batch or pool for the run's `label`."""
    if settings.label == "truth":
        ok = jnp.asarray(data["truth_ok"], jnp.float32)
        return jnp.where(ok > 0, jnp.asarray(data["truth"]), 0.5), ok
    if settings.label == "pursuit":
        target = jnp.asarray(data["pursuit"])
        ok = jnp.isfinite(target).astype(jnp.float32)  # NaN: real images, older shards
        return jnp.where(ok > 0, target, 0.5), ok
    return jnp.asarray(data["label"]), jnp.ones_like(jnp.asarray(data["label"]))


def make_optimizer(settings: TrainSettings):
    """Adam with the Keras time-based decay lr / (1 + decay * update)."""
    schedule = lambda count: settings.lr / (1.0 + settings.decay * count)
    return optax.adam(schedule)


def _mesh():
    return Mesh(np.array(jax.devices()), ("batch",))


def pool_fits_devices(nbytes: int, mesh=None, share: float = 0.5) -> bool:
    """Whether a training pool of `nbytes` takes at most `share` of the free memory of each
    device of the mesh (False where that is unknown): then it lives there whole, and each
    step gathers its batch there. On an H100 the host's gather and transfer of each batch
    held the bfloat16 loop to 34k images/s, against 118k from a pool on the device
    (BENCHMARKS.md, "a pool on the device")."""
    frees = [free_bytes(d) for d in (mesh or _mesh()).devices.flat]
    return all(f is not None and nbytes <= share * f for f in frees)


def replicate(tree, mesh=None):
    """Place `tree` (parameters, optimizer state) whole on every device of the mesh."""
    return jax.device_put(tree, NamedSharding(mesh or _mesh(), PartitionSpec()))


def _step_graphdef(graphdef, settings: TrainSettings):
    """The network the step differentiates: `graphdef` itself at float32; else the same
    network (`settings.arch`, which `graphdef` must be) computing in `settings.precision`,
    over the same float32 parameter state."""
    if settings.precision == "float32":
        return graphdef
    build = lambda dtype: nnx.graphdef(nnx.eval_shape(
        lambda: HeadingCNN(settings.arch, dtype=dtype, rngs=nnx.Rngs(0))))
    if build(None) != graphdef:
        raise ValueError("make_step: graphdef is not that of HeadingCNN(settings.arch)")
    return build(jnp.dtype(settings.precision))


def make_step(graphdef, optimizer, settings: TrainSettings, tunnels=None, mesh=None,
              donate: bool = False, pooled: bool = False):
    """The jitted train step; give it `replicate`d params and optimizer state.

    Batch mode: step(params, opt_state, x, y, w, key) with x, y (target), w (weight) a batch;
    pooled: step(params, opt_state, (x, y, w), pick, key) takes the batch `pick` (int32
    indices) of a pool held on the device, so no batch crosses from the host each step;
    stream mode (`tunnels` given): step(params, opt_state, key) renders its own batch.
    Returns (params, opt_state, loss), the first two replicated like the inputs, so every
    step after the first hits the same compiled program. `graphdef` is the float32
    network's; `settings.precision` picks the compute dtype (params stay float32).
    `donate`: the step updates the params and optimizer state in place, and the arrays
    passed in are deleted; for a loop that keeps only what the step returns (`train`).
    """
    graphdef = _step_graphdef(graphdef, settings)
    mesh = mesh or _mesh()
    batch_sharding = NamedSharding(mesh, PartitionSpec("batch"))
    replicated = NamedSharding(mesh, PartitionSpec())
    jit = lambda fn: jax.jit(fn, out_shardings=(replicated, replicated, replicated),
                             donate_argnums=(0, 1) if donate else ())

    def loss_fn(params, x, y, w, key):
        model = nnx.merge(graphdef, params)
        if settings.label != "paper":
            return soft_cross_entropy(y, model.logit(x, key), w)
        return mape(y, model(x, key))

    def update(params, opt_state, x, y, w, key):
        x, y, w = (jax.lax.with_sharding_constraint(a, batch_sharding) for a in (x, y, w))
        if settings.mirror:
            x, y, key = mirror_half(x, y, key)
        loss, grads = jax.value_and_grad(loss_fn)(params, x, y, w, key)
        updates, opt_state = optimizer.update(grads, opt_state, params)
        return optax.apply_updates(params, updates), opt_state, loss

    if pooled:
        return jit(lambda params, opt_state, pool, pick, key: update(
            params, opt_state, *(a[pick] for a in pool), key))
    if tunnels is None:
        return jit(update)

    def stream(params, opt_state, key):
        k_data, k_drop = jax.random.split(key)
        data = sample_batch(tunnels, settings.data, k_data, settings.batch, mesh=mesh)
        return update(params, opt_state, data["x"], *targets(settings, data), k_drop)

    return jit(stream)


def mirror_half(x, y, key):
    """(x, y, key): each frame of x (B, H, W, C) flipped left-right with probability 1/2,
    its target y in [0, 1] of the width with it (1 - y); a fresh key for what follows."""
    k_flip, key = jax.random.split(key)
    flip = jax.random.bernoulli(k_flip, 0.5, y.shape)
    x = jnp.where(flip[:, None, None, None], x[:, :, ::-1], x)
    return x, jnp.where(flip, 1.0 - y, y), key


def _predict(graphdef, params, x, chunk: int = 256):
    """CNN outputs for x (N, S, S, 1) in fixed-size jitted chunks (dropout off)."""
    run = jax.jit(lambda p, xb: nnx.merge(graphdef, p)(xb))
    out = []
    for start in range(0, len(x), chunk):
        xb = x[start:start + chunk]
        pad = chunk - len(xb)
        if pad:
            xb = np.concatenate([xb, np.repeat(xb[-1:], pad, 0)])
        out.append(np.asarray(run(params, jnp.asarray(xb)))[:chunk - pad])
    return np.concatenate(out)


def evaluate(pred, data: dict, beta: float = _rate.BETA_CONTOUR) -> dict:
    """Errors of predictions sx in [0, 1] against label (i) and truth (ii).

    yaw_rate_mae: mean |rate(pred) - rate(label)| in rad/s with the paper's mapping
    (alpha 1, beta, clipped at the rate limit).
    """
    label = data["label"]
    err = pred - label
    rate = lambda sx: np.clip(-(sx - 0.5) / beta, -_rate.MAX_YAW_RATE, _rate.MAX_YAW_RATE)
    out = dict(mape=float(100 * np.mean(np.abs(err) / np.maximum(np.abs(label), _EPS))),
               mae=float(np.mean(np.abs(err))), rmse=float(np.sqrt(np.mean(err**2))),
               yaw_rate_mae=float(np.mean(np.abs(rate(pred) - rate(label)))))
    # the same keys for any data (NaN where it has no pursuit target or truth): every
    # epoch's history row has the same columns, whatever the set holds
    out.update(dict.fromkeys(("pursuit_mae", "truth_mae", "truth_mape", "label_truth_mae",
                              "side_agreement", "thirds"), math.nan))
    pursuit = np.asarray(data.get("pursuit", np.full(len(pred), np.nan)))
    if np.isfinite(pursuit).any():
        out.update(pursuit_mae=float(np.nanmean(np.abs(pred - pursuit))))
    ok = np.asarray(data["truth_ok"], bool)
    if ok.any():
        truth = data["truth"][ok]
        out.update(truth_mae=float(np.mean(np.abs(pred[ok] - truth))),
                   truth_mape=float(100 * np.mean(np.abs(pred[ok] - truth)
                                                  / np.maximum(np.abs(truth), _EPS))),
                   label_truth_mae=float(np.mean(np.abs(label[ok] - truth))),
                   side_agreement=float(np.mean(np.sign(pred[ok] - 0.5)
                                                == np.sign(truth - 0.5))),
                   thirds=float(np.mean(np.clip(np.floor(3 * pred[ok]), 0, 2)
                                        == np.clip(np.floor(3 * truth), 0, 2))))
    return out


def _write_history(out: Path, history: list[dict]):
    text = io.StringIO()
    writer = csv.DictWriter(text, fieldnames=list(history[0]), lineterminator="\n")
    writer.writeheader()
    writer.writerows(history)
    write_atomic(out / "history.csv", text.getvalue())  # a kill leaves the old or the new


def _read_history(out: Path, last: int) -> list[dict]:
    """The rows of OUT/history.csv up to epoch `last` (none if absent); ValueError naming
    the file if a cell is not a number."""
    path = out / "history.csv"
    if not path.exists():
        return []
    try:
        with path.open() as handle:
            rows = [{k: int(v) if k == "epoch" else float(v) for k, v in row.items()}
                    for row in csv.DictReader(handle)]
    except (OSError, UnicodeDecodeError, ValueError, TypeError) as err:
        raise ValueError(f"{path}: not a history train-cnn wrote ({err})") from None
    return [h for h in rows if h["epoch"] <= last]


def plot_history(out: Path, history: list[dict], label: str = "paper") -> Path | None:
    """MAPE and MAE curves per epoch (train loss, validation, held-out tunnels); None
    where matplotlib is missing (a bare accelerator image: plot history.csv later)."""
    try:
        import matplotlib
    except ImportError:
        return None

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    epochs = [h["epoch"] for h in history]
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6), constrained_layout=True)
    if label != "paper":  # the loss is a cross-entropy: the right-hand axes, for its trend
        axes[1].plot(epochs, [h["train_loss"] for h in history],
                     label="train loss (cross-entropy)")
    else:
        axes[0].plot(epochs, [h["train_loss"] for h in history], label="train loss (MAPE)")
    axes[0].plot(epochs, [h["val_mape"] for h in history], label="validation (30%)")
    axes[0].plot(epochs, [h["test_mape"] for h in history], label="held-out tunnels")
    axes[0].axhline(12.9, color="grey", ls=":", label="paper validation 12.9%")
    axes[0].set(xlabel="epoch", ylabel="MAPE vs label (i) (%)", title="CNN training")
    axes[0].legend(fontsize=8)
    axes[1].plot(epochs, [h["val_mae"] for h in history], label="validation vs (i)")
    axes[1].plot(epochs, [h["test_mae"] for h in history], label="held-out vs (i)")
    if any(math.isfinite(h["test_truth_mae"]) for h in history):
        axes[1].plot(epochs, [h["test_truth_mae"] for h in history],
                     label="held-out vs truth (ii)")
    axes[1].set(xlabel="epoch", ylabel="MAE of sx (fraction of width)")
    axes[1].legend(fontsize=8)
    path = save_figure(fig, out / "curves.png", 110)
    plt.close(fig)
    return path


class TrainingDiverged(FloatingPointError):
    """The loss or the weights went non-finite; the run stops and exports nothing."""


def all_finite(tree) -> bool:
    """Whether every number in the arrays of `tree` is finite (integers always are)."""
    return all(bool(jnp.isfinite(leaf).all()) for leaf in jax.tree.leaves(tree))


def _checkpointer(out: Path):
    import orbax.checkpoint as ocp

    return ocp.CheckpointManager(
        (out / "checkpoints").absolute(),
        options=ocp.CheckpointManagerOptions(max_to_keep=2, create=True))


def _save(manager, epoch: int, params, opt_state, key):
    import orbax.checkpoint as ocp

    tree = dict(params=params, opt_state=opt_state, key=jax.random.key_data(key))
    manager.save(epoch, args=ocp.args.StandardSave(tree))
    manager.wait_until_finished()


class CheckpointUnreadable(Exception):
    """No kept checkpoint of the run restores (a data error: it names the checkpoint)."""


def _restore(manager, params, opt_state, key, log=print):
    """(epoch, params, opt_state, key) of the newest kept checkpoint that restores, or the
    inputs at epoch 0 if none was kept. A newer one that does not restore (a truncated
    or corrupt file) is deleted, and the epochs after the one restored are trained again
    (from (seed, epoch) alone, so to the same weights); CheckpointUnreadable if none does."""
    import orbax.checkpoint as ocp

    target = dict(params=params, opt_state=opt_state, key=jax.random.key_data(key))
    failed = []
    for epoch in sorted(manager.all_steps(), reverse=True):
        try:
            tree = manager.restore(epoch, args=ocp.args.StandardRestore(target))
        except Exception as err:  # orbax raises plain Exceptions for a file cut short
            failed.append((epoch, " ".join(str(err).split())[:200]))
            continue
        for bad, why in failed:
            log(f"checkpoint {manager.directory / str(bad)} does not restore ({why}); "
                f"resuming from epoch {epoch}")
            manager.delete(bad)  # so that epoch can be saved again
        return epoch, tree["params"], tree["opt_state"], jax.random.wrap_key_data(tree["key"])
    if failed:
        epoch, why = failed[0]
        raise CheckpointUnreadable(
            f"{manager.directory / str(epoch)}: the checkpoint does not restore ({why}), nor "
            f"does an older one; delete {manager.directory} to train from the start")
    return 0, params, opt_state, key


def _given_data(settings: TrainSettings, data_dir, real_dir, progress, log=print):
    """(the --data pool, the --real images labelled by method a), each None when not given:
    read before train writes anything to OUT, so a file that cannot be used, or --real
    without --label paper, is refused (an InputError naming the file, or a ValueError) and
    leaves OUT as it was, for the corrected command to run."""
    from jaxheading.train.cnn_data import label_folder, load_shards

    if real_dir is not None and settings.label != "paper":
        raise ValueError("real images have no geometric truth: train on them with "
                         "--label paper")
    shards = None if data_dir is None else load_shards(data_dir)
    real = (None if real_dir is None
            else label_folder(real_dir, settings.data.label_size, progress=progress, log=log))
    return shards, real


def _datasets(settings: TrainSettings, out: Path, progress, shards=None, real=None):
    """(train pool or None, validation set, held-out set, training TunnelSet); `shards` and
    `real` are what `_given_data` read."""
    from jaxheading.train.cnn_data import load_shards, save_shards

    key = jax.random.key(settings.seed)
    train_tunnels = tunnel_set(settings.train_seeds, settings.family)
    test = generate(tunnel_set(settings.test_seeds, settings.family), settings.data,
                    jax.random.fold_in(key, 2), settings.eval_images, progress=progress)
    if settings.images == 0 and shards is None and real is None:
        val = generate(train_tunnels, settings.data, jax.random.fold_in(key, 1),
                       settings.eval_images, progress=progress)
        return None, val, test, train_tunnels
    cache = out / "data"
    pool = shards  # None with --real alone and images=0: the real images are the whole pool
    if pool is None and (cache / "meta.json").exists():
        pool = load_shards(cache)
    elif pool is None and settings.images:
        pool = generate(train_tunnels, settings.data, jax.random.fold_in(key, 3),
                        settings.images, progress=progress)
        save_shards(cache, pool, meta={"seeds": list(settings.train_seeds),
                                       "data": dataclasses.asdict(settings.data)})
    if real is not None:
        pool = real if pool is None else {f: np.concatenate([pool[f], real[f]]) for f in pool}
    order = np.random.default_rng(settings.seed).permutation(len(pool["x"]))
    cut = int(round(settings.split * len(order)))
    train_part = {f: v[order[:cut]] for f, v in pool.items()}
    val = {f: v[order[cut:]] for f, v in pool.items()}
    return train_part, val, test, train_tunnels


def _source_content(data_dir, real_dir) -> dict:
    """Digests of the --data shards and --real images, when given: part of the run's
    identity, so a resume on other frames is refused instead of training on both."""
    import hashlib

    from jaxheading.train.cnn_data import image_paths, shard_paths

    out = {}
    for name, folder, paths in (("data", data_dir, shard_paths), ("real", real_dir, image_paths)):
        if folder is not None:
            digest = hashlib.sha256()
            for path in paths(folder):
                digest.update(path.name.encode() + b"\0" + path.read_bytes())
            out[f"{name}_sha256"] = digest.hexdigest()
    return out


def _family_content(family: str) -> dict:
    """What a family file holds (settings.json keeps its path): part of the run's identity,
    as a sweep's tunnel content is, so a resume after the file changed is refused. A preset
    or random:A-B is its name."""
    if not family or family in _families.FAMILIES or _families.random_family(family):
        return {}
    return {"family_content": _families.family_to_dict(_families.load_family(family))}


def train(settings: TrainSettings, out, progress=None, log=print, data_dir=None,
          real_dir=None, max_seconds: float | None = None) -> dict:
    """Train (or resume) into OUT; returns the summary (also OUT/summary.json).

    `max_seconds` stops after the epoch that passes that much training time (a budget on
    shared machines); the checkpoint lets a later call go on.

    OUT holds settings.json, checkpoints/, history.csv, curves.png, weights.npz,
    arch.json and summary.json. `progress(kind, n)` is told of frames rendered
    ("data") and steps taken ("step").
    """
    out = Path(out)
    sources = _source_content(data_dir, real_dir)  # ValueError for a folder of nothing
    mine = {**settings.to_dict(), **_family_content(settings.family), **sources}
    saved = out / "settings.json"
    if saved.exists():  # a resume may only train for more (or fewer) epochs
        # (settings.json files from before `precision` existed trained at its default)
        previous = read_json_object(saved, "the run's settings", " (as train-cnn writes)")
        theirs = {"precision": TrainSettings.precision, **previous, "epochs": settings.epochs}
        if theirs != json.loads(json.dumps(mine)):
            raise ValueError(f"{out} holds a run with other settings; use another --out")

    def tick(kind):
        return (lambda n: progress(kind, n)) if progress else None

    t0 = time.perf_counter()
    # the given files are read first: a run refused for them leaves OUT as it was
    shards, real = _given_data(settings, data_dir, real_dir, tick("data"), log)
    out.mkdir(parents=True, exist_ok=True)
    write_atomic(saved, json.dumps(mine, indent=1))  # a kill leaves the old file or the new
    pool, val, test, tunnels = _datasets(settings, out, tick("data"), shards, real)
    data_s = time.perf_counter() - t0

    mesh = _mesh()
    model = HeadingCNN(settings.arch, rngs=nnx.Rngs(settings.seed))
    graphdef, params = nnx.split(model)
    optimizer = make_optimizer(settings)
    opt_state = optimizer.init(params)
    key = jax.random.fold_in(jax.random.key(settings.seed), 4)
    manager = _checkpointer(out)
    start, params, opt_state, key = _restore(manager, params, opt_state, key, log)
    params, opt_state = replicate((params, opt_state), mesh)
    if start:
        log(f"resuming after epoch {start} from {out / 'checkpoints'}")
    history = _read_history(out, start) if start else []

    # donated: the loop keeps only what each step returns, so the update goes in place
    # (BENCHMARKS.md, "a donated CNN step")
    batch_sharding = NamedSharding(mesh, PartitionSpec("batch"))
    on_device = None  # the pool's (x, y, w) on every device, where they fit
    if pool is not None:
        pool_y, pool_w = (np.asarray(a) for a in targets(settings, pool))
        if pool_fits_devices(pool["x"].nbytes + pool_y.nbytes + pool_w.nbytes, mesh):
            on_device = replicate((pool["x"], pool_y, pool_w), mesh)
    step = make_step(graphdef, optimizer, settings, tunnels if pool is None else None, mesh,
                     donate=True, pooled=on_device is not None)
    train_s, epoch_s = 0.0, []
    for epoch in range(start + 1, settings.epochs + 1):
        t_epoch = time.perf_counter()
        # Batches drawn from (seed, epoch) alone: a run resumed after epoch k draws what an
        # uninterrupted one does, so both end with the same weights, bit for bit.
        rng = np.random.default_rng([settings.seed, epoch])
        losses = []
        for _ in range(settings.steps):
            key, k_step = jax.random.split(key)
            if pool is None:
                params, opt_state, loss = step(params, opt_state, k_step)
            else:
                pick = rng.integers(0, len(pool["x"]), settings.batch)
                if on_device is not None:  # a gather on the device: 1 KB crosses, not a batch
                    pick = replicate(pick.astype(np.int32), mesh)
                    params, opt_state, loss = step(params, opt_state, on_device, pick, k_step)
                else:
                    x, y, w = jax.device_put((pool["x"][pick], pool_y[pick], pool_w[pick]),
                                             batch_sharding)
                    params, opt_state, loss = step(params, opt_state, x, y, w, k_step)
            losses.append(loss)
            if progress:
                progress("step", 1)
        train_loss = float(np.mean(jax.device_get(losses)))
        # stop before a NaN reaches a checkpoint or export: the losses are those before
        # each update, so the epoch's last update is seen only in the weights it made
        if not (math.isfinite(train_loss) and all_finite((params, opt_state))):
            what = (f"mean loss {train_loss}" if not math.isfinite(train_loss)
                    else "an update made the weights non-finite")
            raise TrainingDiverged(f"training diverged in epoch {epoch} ({what}); nothing "
                                   f"was exported: lower --lr (now {settings.lr:g}) and "
                                   "start again in a new --out")
        epoch_s.append(time.perf_counter() - t_epoch)
        train_s += epoch_s[-1]
        val_m = evaluate(_predict(graphdef, params, val["x"]), val)
        test_m = evaluate(_predict(graphdef, params, test["x"]), test)
        row = {"epoch": epoch, "train_loss": train_loss,
               **{f"val_{k}": v for k, v in val_m.items()},
               **{f"test_{k}": v for k, v in test_m.items()}}
        history.append(row)
        _save(manager, epoch, params, opt_state, key)
        _write_history(out, history)
        unit = "" if settings.label != "paper" else "%"
        log(f"epoch {epoch}/{settings.epochs}: loss {train_loss:.4g}{unit}  val MAPE "
            f"{val_m['mape']:.2f}%  held-out MAPE {test_m['mape']:.2f}%  held-out MAE "
            f"{test_m['mae']:.4f}  vs truth {test_m.get('truth_mae', math.nan):.4f}")
        if max_seconds is not None and train_s > max_seconds:
            log(f"stopping after epoch {epoch}: {train_s:.0f} s of the {max_seconds:.0f} s "
                "budget used")
            break

    if not all_finite(params):  # no epoch trained now: a checkpoint saved after diverging
        raise TrainingDiverged(f"the weights restored from {out / 'checkpoints'} are not "
                               "finite (training diverged); nothing was exported: start "
                               "again in a new --out")
    model = nnx.merge(graphdef, params)
    weights = io.BytesIO()
    np.savez(weights, **weights_dict(model))
    write_atomic(out / "weights.npz", weights.getvalue())
    write_json(out / "arch.json", settings.arch.to_dict())
    if history:
        plot_history(out, history, settings.label)
    last = int(history[-1]["epoch"]) if history else start
    timed = epoch_s[1:] or epoch_s  # the first epoch holds the compile
    summary = dict(
        epochs=last, resumed_from=start, devices=[str(d) for d in jax.devices()],
        data_seconds=round(data_s, 2), train_seconds=round(train_s, 2),
        images_per_second=(round(len(timed) * settings.steps * settings.batch / sum(timed), 1)
                           if timed else None),
        final=history[-1] if history else None,
        label_truth_mae_test=float(np.mean(np.abs(test["label"] - test["truth"])[
            np.asarray(test["truth_ok"], bool)])),
    )
    write_json(out / "summary.json", summary)  # strict: a metric the data lacks is null
    return dict(summary=summary, model=model, history=history)
