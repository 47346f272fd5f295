"""Section 7 of benchmarks.gpu, the peers: our JAX code against the GPU tools a user would
pick for the same job, in the same run, with the agreement of the outputs beside the times.

- Method b (contour_heading, mode 'paper': Otsu, the largest dark 8-connected region, its
  box centre, which is what the peer computes; the default 'band' keeps a centre band of
  the dark class, 'otsu2' a second Otsu level) against a CuPy pipeline on the same
  640x480 RGB uint8 frames: grey (jaxheading's weights), one 256-bin
  histogram per image (one bincount over the batch) and Otsu on all of them at once,
  `cupyx.scipy.ndimage.label` of the stacked dark masks (a 3x3x3 structure whose outer
  planes are zero, so images do not connect), areas by one bincount, each image's largest
  region found in its run of labels, its box centre. Agreement: sx equal / within 1 px.
- Labelling alone: `jaxheading.contour.label_components` (vmapped) against
  `cupyx.scipy.ndimage.label` on the same dark masks (Otsu's), pixels/s; agreement: images
  whose components are the same pixel sets.
- Method a (depth_heading) against CuPy: dark channel with `minimum_filter`, the airlight
  (jaxheading's rule, ties to the lower index), the transmission, `grey_closing`, K-means
  vectorised over the batch (depth.py's k, iterations and evenly spaced init), the darkest
  non-empty cluster's centroid. Agreement: sx within 2 px, mean |dx|.
- The CNN train step (the paper's MAPE loss, Adam, dropout on; section 4's fixed batch)
  against the same network in PyTorch, initialised from our weights (HWIO -> OIHW, the
  dense kernel reordered from NHWC to NCHW flattening): fp32 with TF32 allowed, bf16
  autocast with channels_last, and torch.compile of the bf16 step (skipped with a note
  when it does not compile within TORCH_COMPILE_CAP_S). Our step is timed here too, so
  the ratio is same-run. Agreement: the logits (before the sigmoid, dropout off) of one
  batch, strict fp32 on both sides (the weights' transfer; a note past 1e-3 relative),
  and each timed mode's against ours.

Every row's figure is ours, its baseline the peer: ratio > 1, we win. Each estimator row
returns sx alone on both sides (XLA drops the maps nobody reads). Batch 1 is a batch of
one. The peer runs first and its memory pool is emptied before ours runs; a peer whose
bytes per image (its pool after the smaller batch) do not fit the free memory is skipped
for the larger batches with a note. CuPy and PyTorch calls end in a device
synchronisation; the timing is harness.time_device's (warm-up, then the median).

Without CuPy, PyTorch or a GPU the rows are skipped with a note. In --smoke the CuPy
pipelines run on NumPy + scipy.ndimage (the functions take the array module) and PyTorch
on the CPU, so every line but the device choice runs on a CPU-only machine.
Floors: as sections 2 and 4; labelling: the union-find rounds' ops, 5 B/px (harness.py).
"""

from __future__ import annotations

import copy
import dataclasses
import threading
import time
from collections import OrderedDict
from functools import partial

import jax
import numpy as np
from flax import nnx
from jax.sharding import Mesh

from benchmarks.estimators import tunnel_frames
from benchmarks.gpu import harness
from benchmarks.gpu.cnn import _train_stepper
from benchmarks.gpu.harness import Row, Run
from jaxheading import contour, methods
from jaxheading.cnn import HeadingCNN, weights_dict
from jaxheading.runtime.conventions import GREY_SHIFT, GREY_WEIGHTS
from jaxheading.train.cnn_train import _EPS as MAPE_EPS
from jaxheading.train.cnn_train import TrainSettings, make_optimizer, make_step, replicate

SECTION = "peers"
TORCH_COMPILE_CAP_S = 90.0  # a torch.compile that takes longer is skipped
OURS = {"contour": methods.get("contour").params(mode="paper"),  # plain Otsu, as the peer
        "depth": methods.get("depth").params()}
ITEMS = {"contour": "b (contour, paper)", "depth": "a (depth)",  # row names
         "label": "b's labelling alone, 8-connected"}


# ---------------------------------------------------------------- the array-module pipelines

class ArrayLib:
    """The array module the peer pipelines run on: CuPy and cupyx.scipy.ndimage on the GPU,
    or NumPy and scipy.ndimage on the host (the --smoke stand-in: the same code)."""

    def __init__(self, name: str, xp, ndi):
        self.name, self.xp, self.ndi = name, xp, ndi
        self.gpu = xp is not np
        self.pool = xp.get_default_memory_pool() if self.gpu else None

    def put(self, a):
        return self.xp.asarray(a)

    def host(self, a) -> np.ndarray:
        return a.get() if self.gpu else np.asarray(a)

    def synced(self, fn):
        """fn, ending in a device synchronisation (so the host clock brackets its work)."""
        if not self.gpu:
            return fn
        sync = self.xp.cuda.Device().synchronize
        return lambda *args: (fn(*args), sync())[0]

    def release(self) -> None:
        if self.gpu:
            self.pool.free_all_blocks()

    def held_bytes(self) -> int | None:
        return self.pool.total_bytes() if self.gpu else None

    def free_bytes(self) -> int | None:
        return self.xp.cuda.runtime.memGetInfo()[0] + self.pool.free_bytes() if self.gpu else None


def grey(xp, rgb):
    """(B, H, W) int32 grey levels of (B, H, W, 3) uint8 frames, jaxheading's fixed-point
    BT.601 weights (jaxheading._image.grey_levels)."""
    wr, wg, wb = GREY_WEIGHTS
    r, g, b = (rgb[..., i].astype(xp.int32) for i in range(3))
    return (r * wr + g * wg + b * wb + (1 << (GREY_SHIFT - 1))) >> GREY_SHIFT


def otsu_dark(xp, levels):
    """(dark masks (B, H, W), has two levels (B,)) by Otsu on each image's 256-bin histogram,
    all at once: skimage's criterion w1 w2 (m1 - m2)^2 in float64, its first maximum; dark
    is grey <= t (one level only: t is that level)."""
    b = levels.shape[0]
    offset = (256 * xp.arange(b, dtype=xp.int32))[:, None, None]
    hist = xp.bincount((levels + offset).ravel(), minlength=256 * b).reshape(b, 256)
    w1 = xp.cumsum(hist, 1).astype(xp.float64)
    s1 = xp.cumsum(hist * xp.arange(256), 1).astype(xp.float64)
    w2 = w1[:, -1:] - w1
    ok = (w1 > 0) & (w2 > 0)
    m1 = s1 / xp.where(ok, w1, 1.0)
    m2 = (s1[:, -1:] - s1) / xp.where(ok, w2, 1.0)
    score = xp.where(ok, w1 * w2 * (m1 - m2) ** 2, -1.0)
    occupied = hist > 0
    two = occupied.sum(1) > 1
    t = xp.where(two, xp.argmax(score, 1), xp.argmax(occupied, 1))
    return levels <= t[:, None, None], two


def label_stack(ndi, dark):
    """(labels (B, H, W) int32, count): 8-connected components of every image at once; the
    structure's outer planes are zero, so no component crosses from one image to the next."""
    structure = np.zeros((3, 3, 3), bool)
    structure[1] = True
    return ndi.label(dark, structure)


def contour_sx(lib: ArrayLib, rgb):
    """(B,) method b's sx: Otsu, the largest dark 8-connected region (first in raster order
    on ties), its bounding-box centre x0 + (x1 - x0 + 1) / 2; the image centre without one."""
    xp = lib.xp
    b, _, w, _ = rgb.shape
    dark, two = otsu_dark(xp, grey(xp, rgb))
    labels, n = label_stack(lib.ndi, dark)
    flat = labels.reshape(b, -1)
    areas = xp.bincount(flat.ravel(), minlength=n + 1)
    areas[0] = 0
    # Labels count up in raster order of the stack: each image holds the run first..last.
    first, last = xp.where(flat > 0, flat, n + 1).min(1), flat.max(1)
    counts = xp.maximum(last - first + 1, 0)
    span, total = (int(v) for v in lib.host(xp.stack([counts.max(), counts.sum()])))
    if total != n:
        raise ValueError("ndimage.label did not number the components image by image")
    idx = first[:, None] + xp.arange(max(span, 1))[None, :]
    cand = xp.where(idx <= last[:, None], areas[xp.minimum(idx, n)], -1)
    pick = xp.argmax(cand, 1)
    cols = (labels == (first + pick)[:, None, None]).any(1)
    x0, x1 = xp.argmax(cols, 1), w - 1 - xp.argmax(cols[:, ::-1], 1)
    ok = two & (xp.take_along_axis(cand, pick[:, None], 1)[:, 0] > 0)
    return xp.where(ok, (x0 + x1 + 1) / 2.0, w / 2.0)


def _airlight(xp, x, dark, fraction: float):
    """(B, C): per image the brightest value per channel among the top `fraction` of the
    dark channel, ties at the cut to the lower raster index (lax.top_k in depth.py)."""
    b, h, w, c = x.shape
    n_top = max(1, int(round(fraction * h * w)))
    d = dark.reshape(b, -1)
    kth = d.shape[1] - n_top
    cut = xp.partition(d, kth, axis=1)[:, kth, None]
    above, at = d > cut, d == cut
    room = n_top - above.sum(1, keepdims=True)
    top = above | (at & (xp.cumsum(at, 1, dtype=xp.int32) <= room))
    return xp.where(top[..., None], x.reshape(b, -1, c), xp.float32(-np.inf)).max(1)


def _nearest(xp, values, centres):
    """(B, N) int32 index of each value's nearest centre, ties to the lower index."""
    best, labels = xp.abs(values - centres[:, :1]), xp.zeros(values.shape, xp.int32)
    for j in range(1, centres.shape[1]):
        dist = xp.abs(values - centres[:, j:j + 1])
        labels = xp.where(dist < best, j, labels)
        best = xp.minimum(best, dist)
    return labels


def depth_sx(lib: ArrayLib, rgb):
    """(B,) method a's sx: dark channel, airlight, transmission, depth, grey closing, Lloyd's
    K-means per image (centres evenly spaced in [min, max], an empty cluster keeps its
    centre), the centroid of the darkest non-empty cluster; the image centre if flat."""
    xp, ndi, f32, p = lib.xp, lib.ndi, lib.xp.float32, OURS["depth"]
    b, h, w, _ = rgb.shape
    x = rgb.astype(f32) * f32(1 / 255)
    window = (1, p.patch, p.patch)  # no filter reaches across images
    dark = ndi.minimum_filter(x.min(-1), size=window)
    light = xp.maximum(_airlight(xp, x, dark, p.airlight_fraction), f32(1e-3))
    trans = 1 - f32(p.omega) * ndi.minimum_filter((x / light[:, None, None]).min(-1), window)
    depth = -xp.log(xp.clip(trans, f32(p.t_min), f32(1))) / f32(p.scattering)
    values = ndi.grey_closing(depth, size=(1, p.closing_size, p.closing_size)).reshape(b, -1)
    lo, hi = values.min(1, keepdims=True), values.max(1, keepdims=True)
    centres = lo + (hi - lo) * (xp.arange(p.k, dtype=f32) + f32(0.5)) / f32(p.k)

    def sizes_and_means(labels):
        masks = [labels == j for j in range(p.k)]
        count = xp.stack([m.sum(1) for m in masks], 1)
        total = xp.stack([xp.where(m, values, f32(0)).sum(1) for m in masks], 1)
        return count, total / xp.maximum(count, 1).astype(f32)

    for _ in range(p.iterations):
        count, mean = sizes_and_means(_nearest(xp, values, centres))
        centres = xp.where(count > 0, mean, centres)
    labels = _nearest(xp, values, centres)
    count, _ = sizes_and_means(labels)
    far = xp.argmin(xp.where(count > 0, centres, f32(np.inf)), 1)
    mask = labels == far[:, None]
    xs = (xp.arange(h * w) % w).astype(f32) + f32(0.5)
    sx = xp.where(mask, xs, f32(0)).sum(1) / xp.maximum(mask.sum(1), 1).astype(f32)
    return xp.where(hi[:, 0] > lo[:, 0], sx, f32(w / 2))


def _ours(name: str):
    """Our estimator `name` (the registry's JAX function, OURS' params), jitted, sx alone."""
    est = methods.get(name)
    return jax.jit(lambda x: est.run(OURS[name], x).sx)


PEERS = {  # what -> (our function, the peer's, the peer's name)
    "contour": (_ours("contour"), contour_sx, "Otsu+ndimage.label"),
    "depth": (_ours("depth"), depth_sx, "min_filter+closing+kmeans"),
    "label": (jax.jit(jax.vmap(contour.label_components)),
              lambda lib, dark: label_stack(lib.ndi, dark)[0], "ndimage.label"),
}


# ---------------------------------------------------------------- the PyTorch network

def torch_weights(weights: dict, arch) -> dict[str, np.ndarray]:
    """`jaxheading.cnn.weights_dict` as the state dict of `torch_net` (NumPy arrays)."""
    side, chans = arch.feature_side(), arch.widths[-1]
    out = {}
    for i in range(len(arch.widths)):
        out[f"conv{i}.weight"] = weights[f"convs.{i}.kernel"].transpose(3, 2, 0, 1)  # OIHW
        out[f"conv{i}.bias"] = weights[f"convs.{i}.bias"]
    # JAX flattens the (side, side, C) feature map as (h, w, c), torch (C, side, side) as
    # (c, h, w): reorder the dense kernel's rows, then torch's Linear stores (out, in).
    dense = weights["dense.kernel"].reshape(side, side, chans, arch.dense).transpose(2, 0, 1, 3)
    out["dense.weight"] = dense.reshape(-1, arch.dense).T
    out["head.weight"] = weights["head.kernel"].T
    out.update({f"{name}.bias": weights[f"{name}.bias"] for name in ("dense", "head")})
    return {k: np.ascontiguousarray(v, np.float32) for k, v in out.items()}


def torch_net(torch, arch, weights: dict):
    """jaxheading.cnn.HeadingCNN in PyTorch, holding `weights` (ours): 'valid' convolutions
    with ReLU and 2x2 max-pools, dense + ReLU, dropout, a one-unit head, sigmoid; (B,)."""
    nn = torch.nn
    layers, cin = {}, 1
    for i, width in enumerate(arch.widths):
        layers.update({f"conv{i}": nn.Conv2d(cin, width, arch.kernel), f"relu{i}": nn.ReLU(),
                       f"pool{i}": nn.MaxPool2d(2)})
        cin = width
    layers.update(flatten=nn.Flatten(), dense=nn.Linear(arch.feature_side() ** 2 * cin,
                                                        arch.dense),
                  relu=nn.ReLU(), dropout=nn.Dropout(arch.dropout),
                  head=nn.Linear(arch.dense, 1), sigmoid=nn.Sigmoid(), out=nn.Flatten(0))
    net = nn.Sequential(OrderedDict(layers))
    net.load_state_dict({k: torch.tensor(v) for k, v in torch_weights(weights, arch).items()})
    return net


def torch_stepper(torch, net, settings: TrainSettings, bf16: bool, compiled: bool):
    """step(x, y) -> loss: one training step of `net` as make_step takes it (MAPE on the
    sigmoid, dropout on, Adam at lr / (1 + decay * update)); bf16: autocast, with the net
    and inputs channels_last; compiled: torch.compile of the forward and loss."""
    device = next(net.parameters()).device
    cuda = device.type == "cuda"
    opt = torch.optim.Adam(net.parameters(), lr=settings.lr, fused=cuda)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda t: 1 / (1 + settings.decay * t))

    def loss_fn(x, y):
        with torch.autocast(device.type, torch.bfloat16, enabled=bf16):
            pred = net(x).float()
        return 100 * torch.mean(torch.abs(y - pred) / torch.clamp(torch.abs(y), min=MAPE_EPS))

    loss_of = torch.compile(loss_fn) if compiled else loss_fn
    sync = torch.cuda.synchronize if cuda else (lambda: None)

    def step(x, y):
        opt.zero_grad(set_to_none=True)
        loss = loss_of(x, y)
        loss.backward()
        opt.step()
        sched.step()
        sync()
        return loss

    return step


def _within(seconds: float, fn):
    """fn() in a thread: ('done', its result), ('failed', the error) or ('late', None) when it
    has not returned in `seconds` (it then runs to its end in the background)."""
    box = {}

    def target():
        try:
            box["done"] = fn()
        except Exception as err:
            box["failed"] = err

    thread = threading.Thread(target=target, daemon=True)
    thread.start()
    thread.join(seconds)
    return next(iter(box.items()), ("late", None))


# ---------------------------------------------------------------- the section

def _array_lib(run: Run) -> ArrayLib | None:
    try:
        import cupy
        import cupyx.scipy.ndimage

        if cupy.cuda.runtime.getDeviceCount() < 1:
            raise RuntimeError("no CUDA device")
        return ArrayLib(f"CuPy {cupy.__version__}", cupy, cupyx.scipy.ndimage)
    except Exception as err:  # not installed, no driver, no device
        why = f"{type(err).__name__}: {err}"[:200]
    if run.plan is harness.SMOKE:
        import scipy
        import scipy.ndimage

        run.note(SECTION, f"no CuPy ({why}): its pipelines run on NumPy + scipy.ndimage "
                          "(smoke)")
        return ArrayLib(f"NumPy+SciPy {scipy.__version__}", np, scipy.ndimage)
    run.note(SECTION, f"CuPy rows skipped: {why}")
    return None


def _torch(run: Run):
    """(torch, device) or None after a note."""
    try:
        import torch
    except Exception as err:  # not installed, or its libraries do not load
        run.note(SECTION, f"PyTorch rows skipped: {type(err).__name__}: {err}"[:300])
        return None
    if torch.cuda.is_available():
        return torch, torch.device("cuda")
    if run.plan is harness.SMOKE:
        run.note(SECTION, "PyTorch has no CUDA device: its rows run on the CPU (smoke)")
        return torch, torch.device("cpu")
    run.note(SECTION, "PyTorch rows skipped: torch.cuda.is_available() is False")
    return None


def _cnn_setup(p):
    """Section 4's fixed-batch step at the plan's batch: (settings, JAX weights, the step's
    lower job, its (params, opt_state), rotating (x, y, w) NumPy sets)."""
    settings = TrainSettings(batch=p.cnn_batch)
    model = HeadingCNN(settings.arch, rngs=nnx.Rngs(0))
    weights = weights_dict(model)
    graphdef, params = nnx.split(model)
    optimizer = make_optimizer(settings)
    mesh = Mesh(np.array(jax.devices()), ("batch",))
    state = replicate((params, optimizer.init(params)), mesh)
    step = make_step(graphdef, optimizer, settings, None, mesh)
    rng, s = np.random.default_rng(5), settings.arch.size
    sets = [(rng.random((p.cnn_batch, s, s, 1), np.float32),
             rng.uniform(0.05, 0.95, p.cnn_batch).astype(np.float32),
             np.ones(p.cnn_batch, np.float32)) for _ in range(p.input_sets)]
    on_device = [jax.device_put(xyw) for xyw in sets]
    job = lambda: step.lower(*state, *on_device[0], jax.random.key(1))
    return settings, (graphdef, weights), job, state, sets, on_device


def _agreement(what: str, ours, peer) -> dict:
    if what == "label":  # the same pixel sets, whatever the numbering
        same = [len(np.unique(np.stack([a.ravel(), b.ravel()], 1), axis=0))
                == len(np.unique(a)) == len(np.unique(b)) for a, b in zip(ours, peer, strict=True)]
        return {"n": len(same), "same_components": int(sum(same))}
    dx = np.abs(np.asarray(ours, np.float64) - np.asarray(peer, np.float64))
    return {"n": int(dx.size), "equal": int((dx == 0).sum()), "within_1px": int((dx <= 1).sum()),
            "within_2px": int((dx <= 2).sum()), "max_abs_dx": float(dx.max()),
            "mean_abs_dx": float(dx.mean())}


def _time_peer(run: Run, lib: ArrayLib, what: str, host: list, per_image: dict):
    """(timing, output on the host; labels: the first 8 images) of the peer of `what` on
    the `host` input sets, or None after a note. `per_image`: the peer's device bytes per
    image at its last batch; a batch they say does not fit is skipped, and so are larger."""
    batch, name = len(host[0]), f"{lib.name} {PEERS[what][2]}"
    lib.release()
    free, inputs = lib.free_bytes(), sum(x.nbytes for x in host)
    if free is not None and what in per_image:
        need = per_image[what] * batch + inputs
        if need > 0.9 * free:
            run.note(SECTION, f"{name} batch {batch}: needs {need / 1e9:.1f} GB, "
                              f"{free / 1e9:.1f} GB free; skipped")
            return None
    try:
        sets = [(lib.put(x),) for x in host]
        fn = lib.synced(partial(PEERS[what][1], lib))
        t0 = time.perf_counter()
        fn(*sets[0])  # CuPy compiles its kernels on first use: then time_device's warm-up
        first_s = time.perf_counter() - t0
        timing, out = harness.time_device(run, fn, sets)
        timing["first_call_s"] = first_s
        if lib.held_bytes() is not None:
            per_image[what] = (lib.held_bytes() - inputs) / batch
        return timing, lib.host(out[:8] if what == "label" else out)
    except Exception as err:
        run.note(SECTION, f"{name} batch {batch}: "
                          f"{'OOM' if harness.is_oom(err) else 'failed'}: {err!r}"[:300])
        return None
    finally:
        sets = out = None
        lib.release()


def _estimator_rows(run: Run, lib: ArrayLib, compiled: dict, cases: list, pools: dict,
                    size: str) -> None:
    p, rng = run.plan, np.random.default_rng(0)
    done, stopped, per_image = set(), set(), {}
    for what, batch in cases:
        label = f"{ITEMS[what]} {size}"
        if what in stopped:
            continue
        usable = harness.check_compiled(run, SECTION, f"{label} batch {batch}",
                                        compiled[(what, batch)])
        if usable is not None and not run.may_start(what not in done, 5):
            run.note(SECTION, f"{label} batch {batch} and larger skipped: time")
            usable = None
        if usable is None:
            stopped.add(what)
            continue
        exe, compile_s, need = usable
        pool = pools[what]
        host = [pool[rng.integers(0, len(pool), batch)] for _ in range(p.input_sets)]
        run.log(f"{label} batch {batch}: {lib.name}, then ours")
        peer = _time_peer(run, lib, what, host, per_image)  # first: its pool is then emptied
        try:
            timing, out = harness.time_device(run, exe, [(jax.device_put(x),) for x in host])
        except Exception as err:
            run.note(SECTION, f"{label} batch {batch}: "
                              f"{'OOM' if harness.is_oom(err) else 'failed'} "
                              f"({type(err).__name__}); larger batches skipped")
            stopped.add(what)
            continue
        done.add(what)
        pixels = batch * pool.shape[1] * pool.shape[2]
        units = pixels if what == "label" else batch
        row = Row(SECTION, f"{label} vs {lib.name.split()[0]}", batch, units / timing["median_s"],
                  "pixels/s" if what == "label" else "images/s", median_s=timing["median_s"],
                  reps=timing["reps"], compile_s=compile_s, mem_bytes=(need or 0) / batch or None,
                  mem_unit="image",
                  extra={"peak_in_use": harness.peak_in_use(), "warm_s": timing["warm_s"]})
        if what == "label":
            rounds = harness.CONTOUR_ROUNDS.get(size, 5)
            row.set_floor(pixels * rounds * harness.CONTOUR_OPS_PER_ROUND, run.ceil["f32"],
                          pixels * 5, run.ceil["bandwidth"])
        else:
            ops = (harness.DEPTH_OPS_PER_PIXEL if what == "depth"
                   else harness.contour_ops_per_pixel(size))
            row.set_floor(pixels * ops, run.ceil["f32"], pixels * 3, run.ceil["bandwidth"])
        if peer is not None:
            peer_timing, peer_out = peer
            agree = _agreement(what, np.asarray(out[:8] if what == "label" else out), peer_out)
            row.set_baseline(f"{lib.name} {PEERS[what][2]}", units / peer_timing["median_s"],
                             baseline_reps=peer_timing["reps"],
                             baseline_first_call_s=peer_timing["first_call_s"],
                             baseline_bytes_per_image=per_image.get(what), agreement=agree)
            run.log(f"peer {row.baseline_value:,.4g} vs ours {row.value:,.4g} {row.unit}; "
                    f"agreement {agree}")
        run.add(row)


def _cnn_rows(run: Run, tch, compiled, setup) -> None:
    torch, device = tch
    settings, (graphdef, weights), _, state, sets, on_device = setup
    arch, batch = settings.arch, settings.batch
    ours = Row(SECTION, f"CNN train step, fixed {arch.size}x{arch.size} batch", batch, None,
               "images/s")
    usable = harness.check_compiled(run, SECTION, "JAX CNN step", compiled)
    if usable is not None:
        exe, ours.compile_s, need = usable
        step = _train_stepper(exe, *state, list(jax.random.split(jax.random.key(2), 64)),
                              on_device)
        run.log(f"JAX CNN step, batch {batch}")
        timing, (loss, _) = harness.time_device(run, step, [()])
        ours.value, ours.median_s, ours.reps = batch / timing["median_s"], timing["median_s"], \
            timing["reps"]
        ours.mem_bytes, ours.mem_unit = (need or 0) / batch or None, "image"
        ours.extra.update(loss=float(loss), peak_in_use=harness.peak_in_use())
    param_bytes = sum(a.nbytes for a in jax.tree.leaves(state))
    ours.set_floor(batch * 3 * 2 * harness.cnn_forward_macs(arch), run.ceil["default"],
                   sum(a.nbytes for a in sets[0]) + 2 * param_bytes, run.ceil["bandwidth"])

    # The logits of one batch (dropout off), strict float32 on both sides: the weights'
    # transfer. Logits, not sx: an untrained net's sigmoid sits at 0.5 whatever its input.
    with jax.default_matmul_precision("highest"):
        ref = np.asarray(jax.jit(lambda p, x: nnx.merge(graphdef, p).logit(x))(state[0],
                                                                            sets[0][0]))
    base = torch_net(torch, arch, weights).to(device)
    xy = [(torch.from_numpy(x.transpose(0, 3, 1, 2).copy()).to(device),
           torch.from_numpy(y).to(device)) for x, y, _ in sets]

    def logit_diff(net, tf32: bool, bf16: bool) -> dict:
        """max |logit - ours| over the batch, and that over max |ours|."""
        torch.backends.cuda.matmul.allow_tf32 = torch.backends.cudnn.allow_tf32 = tf32
        x = xy[0][0].contiguous(memory_format=torch.channels_last) if bf16 else xy[0][0]
        with torch.no_grad(), torch.autocast(device.type, torch.bfloat16, enabled=bf16):
            out = net.eval()[:-2](x)[:, 0].float().cpu().numpy()  # before the sigmoid
        net.train()
        diff = float(np.abs(out - ref).max())
        return {"max_abs": diff, "rel": diff / max(float(np.abs(ref).max()), 1e-30)}

    strict = logit_diff(base, tf32=False, bf16=False)
    if not strict["rel"] <= 1e-3:
        run.note(SECTION, f"PyTorch's logits differ from ours by {strict['rel']:.2g} "
                          "relative in float32: the weights' transfer is wrong")
    def mode_row(mode: str, bf16: bool, compiled: bool) -> Row | None:
        net = copy.deepcopy(base)  # every mode starts from our weights
        if bf16:
            net = net.to(memory_format=torch.channels_last)
        agree = {"n": batch, "logits_fp32_strict": strict,
                 "logits_this_mode": logit_diff(net, tf32=True, bf16=bf16)}
        step = torch_stepper(torch, net, settings, bf16, compiled)
        args = [(x.contiguous(memory_format=torch.channels_last) if bf16 else x, y)
                for x, y in xy]
        run.log(f"PyTorch CNN step {mode}, batch {batch}")
        t0 = time.perf_counter()  # the first call, untimed: torch.compile compiles in it
        status, result = _within(TORCH_COMPILE_CAP_S, partial(step, *args[0]))
        if status != "done":
            run.note(SECTION, f"PyTorch {mode}: " + (
                f"first call not done within {TORCH_COMPILE_CAP_S:.0f} s (left running in "
                "the background); skipped" if status == "late" else f"failed: {result!r}"[:300]))
            return None
        first_s = time.perf_counter() - t0
        timing, loss = harness.time_device(run, step, args)
        row = dataclasses.replace(ours, item=f"{ours.item} vs PyTorch {mode}",
                                  extra=dict(ours.extra))
        row.set_baseline(f"PyTorch {torch.__version__} {mode}", batch / timing["median_s"],
                         baseline_reps=timing["reps"], baseline_loss=loss.item(),
                         baseline_first_call_s=first_s, baseline_device=str(device),
                         agreement=agree)
        run.log(f"PyTorch {mode}: {row.baseline_value:,.1f} images/s; forward {agree}")
        return row

    modes = {"fp32 (TF32)": (False, False), "bf16 channels_last": (True, False),
             "bf16 channels_last, torch.compile": (True, True)}
    added = False
    for mode, (bf16, compiled_mode) in modes.items():
        if not run.may_start(not added, 10 + (TORCH_COMPILE_CAP_S if compiled_mode else 0)):
            run.note(SECTION, f"PyTorch {mode} skipped: time")
            continue
        try:
            row = mode_row(mode, bf16, compiled_mode)
        except Exception as err:
            run.note(SECTION, f"PyTorch {mode}: {'OOM' if harness.is_oom(err) else 'failed'}: "
                              f"{err!r}"[:300])
            continue
        if row is not None:
            run.add(row)
            added = True
    if not added and ours.value is not None:
        run.add(ours)
    torch.backends.cuda.matmul.allow_tf32 = torch.backends.cudnn.allow_tf32 = True
    if device.type == "cuda":
        torch.cuda.empty_cache()


def measure(run: Run) -> None:
    p = run.plan
    lib, tch = _array_lib(run), _torch(run)
    if lib is None and tch is None:
        return
    w, h, batches = p.image_sizes[0]
    size = f"{w}x{h}"
    jobs, cases, pools = {}, [], {}
    if lib is not None:
        run.log(f"synthetic {size} frames and their dark masks")
        base = tunnel_frames(p.base_frames, h, w, seed=1)
        frames = np.ascontiguousarray(np.concatenate([base, base[:, :, ::-1]]))
        pools = {"contour": frames, "depth": frames,
                 "label": otsu_dark(np, grey(np, frames))[0]}
        cases = [(what, b) for what in ("contour", "depth") for b in batches]
        cases += [("label", b) for b in batches if b > 1]
        jobs = {(what, b): (lambda what=what, b=b: PEERS[what][0].lower(jax.ShapeDtypeStruct(
            (b, *pools[what].shape[1:]), pools[what].dtype))) for what, b in cases}
    setup = _cnn_setup(p) if tch is not None else None
    if setup is not None:
        jobs["cnn"] = setup[2]
    compiled = harness.compile_all(run, jobs)
    if lib is not None:
        _estimator_rows(run, lib, compiled, cases, pools, size)
    if setup is not None:
        _cnn_rows(run, tch, compiled["cnn"], setup)
    run.save()
