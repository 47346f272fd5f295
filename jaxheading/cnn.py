"""Method c: a small CNN regresses the open-space centroid from a 128x128 grey image.

Paper section 2.2.3: the input is a 128x128x1 grey image, then two convolution + max-pool
blocks as feature extractors, a fully connected layer, dropout and a sigmoid output
sx in [0, 1] (0 = left edge, 1 = right edge). The paper gives the structure, not the
widths; the defaults are the Keras example it cites: 3x3 'valid' convolutions with 32 and
64 filters (ReLU), 2x2 max-pools, a 128-unit dense layer (ReLU) and dropout 0.5.

    image (H, W, 3) uint8 --grey (OpenCV weights)--> area resize to 128x128 --/255-->
    HeadingCNN --> sx in [0, 1] --(alpha = 1, beta)--> yaw rate (jaxheading.rate)

The resize is `jaxheading.runtime.resize` (area averaging, cv2.INTER_AREA), shared with
the NumPy runtime so both preprocess identically. The model is a Flax NNX module, itself a
pytree: pass it to jitted functions as an argument. `cnn_heading` is pure and unbatched
like the other estimators; dropout only runs when `__call__` gets a key.

Weights leave JAX as a flat dict of NumPy arrays (`weights_dict`), keyed by the module
path: convs.0.kernel (3, 3, 1, 32) HWIO, convs.0.bias, convs.1.kernel, convs.1.bias,
dense.kernel (F, 128), dense.bias, head.kernel (128, 1), head.bias; F = the flattened
(H, W, C) feature map, row-major.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from jaxheading import rate as _rate
from jaxheading._image import area_resize, grey_levels, map_images, split_batch, usable_image
from jaxheading.params import check_params, params_class
from jaxheading.pytree import pytree_dataclass
from jaxheading.runtime import jsonio, schema
from jaxheading.runtime.schema import ARCH_DEFAULT

__all__ = ["Architecture", "HeadingCNN", "CnnParams", "CnnResult", "preprocess",
           "preprocess_grey", "cnn_heading", "weights_dict", "load_weights", "model_from_weights",
           "parameter_count", "load_model", "INPUT_SIZE"]

INPUT_SIZE = ARCH_DEFAULT["size"]


@dataclasses.dataclass(frozen=True)
class Architecture:
    """The network's shape: everything needed to rebuild it from its weights."""

    widths: tuple = tuple(ARCH_DEFAULT["widths"])  # filters per conv + pool block
    dense: int = ARCH_DEFAULT["dense"]
    kernel: int = ARCH_DEFAULT["kernel"]
    dropout: float = ARCH_DEFAULT["dropout"]
    size: int = INPUT_SIZE  # input is size x size x 1

    def __post_init__(self):
        try:  # the schema's check: types, the size limits and the weight count
            schema.METHODS["cnn"].setting("arch").check(self.to_dict())
        except schema.SettingError as bad:
            raise ValueError(f"the CNN must be {bad}") from None

    def feature_side(self) -> int:
        side = self.size
        for _ in self.widths:
            side = (side - self.kernel + 1) // 2
        return side

    def to_dict(self) -> dict:
        return {**dataclasses.asdict(self), "widths": list(self.widths)}

    @classmethod
    def from_dict(cls, data: dict) -> Architecture:
        return cls(**{**data, "widths": tuple(data["widths"])})  # the schema checks each


def max_pool(x):
    """2x2 max-pool, stride 2, 'VALID' (an odd last row / column is dropped), on `(B, H,
    W, C)`: the same values as `nnx.max_pool(x, (2, 2), strides=(2, 2))`.

    Written as a reshape and a max so that its gradient is an elementwise mask that fuses
    with the ReLU's: the windowed form differentiates through `select_and_scatter`, a
    slow op on GPUs. At a tie the gradient is shared among the tied inputs instead of
    going to the first; both are subgradients, and ties are rare off zero.
    """
    b, h, w, c = x.shape
    x = x[:, : h // 2 * 2, : w // 2 * 2]
    return x.reshape(b, h // 2, 2, w // 2, 2, c).max(axis=(2, 4))


def conv_valid(conv: nnx.Conv, x):
    """`conv(x)` for the network's 'VALID', stride-1 convolutions on `(B, H, W, C)`.

    A one-channel input (the first layer) goes as its k*k-wide patches times the (k*k, F)
    kernel: cuDNN runs a one-channel input on a generic kernel without the matrix units
    (on an H100 it was the bfloat16 step's largest kernel, 19% of the step), while a
    matmul uses them; the step went 1.18x faster (BENCHMARKS.md). Same dtypes as flax:
    inputs, kernel and bias in `conv.dtype`, else their common type.
    """
    if conv.in_features != 1:
        return conv(x)
    kh, kw = conv.kernel_size
    oh, ow = x.shape[1] - kh + 1, x.shape[2] - kw + 1
    patches = jnp.stack([x[:, i: i + oh, j: j + ow, 0] for i in range(kh) for j in range(kw)],
                        axis=-1)
    kernel, bias = conv.kernel[...], conv.bias[...]
    dtype = conv.dtype or jnp.result_type(x, kernel)
    y = jnp.matmul(patches.astype(dtype), kernel.reshape(kh * kw, -1).astype(dtype),
                   precision=conv.precision)
    return y + bias.astype(dtype)


def conv_block(conv: nnx.Conv, x):
    """One feature block: the convolution, its 2x2 max-pool, then the ReLU. The paper's
    order is ReLU then pool; both give the same values and the same gradient (the ReLU is
    monotone, and its gradient is 0 wherever the window's maximum is <= 0), but this way
    the ReLU and its gradient run on a quarter of the elements.

    The input is first cropped to the rows and columns the pool keeps: where the output
    side is odd, its last row only feeds the pool's dropped row, so the values and the
    gradient are the same, and the gradient of the convolution needs no negative padding
    (which cuDNN cannot fuse: XLA ran it as a pad and an unfused convolution)."""
    kh, kw = conv.kernel_size
    keep = lambda side, k: side - (side - k + 1) % 2  # an even output side
    x = x[:, : keep(x.shape[1], kh), : keep(x.shape[2], kw)]
    return nnx.relu(max_pool(conv_valid(conv, x)))


class HeadingCNN(nnx.Module):
    """(B, size, size, 1) float in [0, 1] -> (B,) sx in [0, 1].

    `dtype` is the compute dtype of the convolutions and dense layers (flax's `dtype`):
    None, the default, computes in the weights' float32; jnp.bfloat16 casts the weights
    and activations at each layer (mixed-precision training, `TrainSettings.precision`).
    The weights are float32 either way (`param_dtype`), so the two networks share one
    parameter state, and the logit comes out float32. It is not part of `arch`: a bundle
    or a train-cnn folder holds the same weights and rebuilds a float32 network.
    """

    def __init__(self, arch: Architecture = Architecture(), *, dtype=None, rngs: nnx.Rngs):
        self.arch = arch
        chans = (1,) + tuple(arch.widths)
        k = (arch.kernel, arch.kernel)
        layer = dict(dtype=dtype, param_dtype=jnp.float32, rngs=rngs)
        self.convs = nnx.List([nnx.Conv(cin, cout, k, padding="VALID", **layer)
                               for cin, cout in zip(chans[:-1], chans[1:], strict=True)])
        flat = arch.feature_side() ** 2 * chans[-1]
        self.dense = nnx.Linear(flat, arch.dense, **layer)
        self.dropout = nnx.Dropout(arch.dropout)
        self.head = nnx.Linear(arch.dense, 1, **layer)

    def logit(self, x, key=None):
        """(B,) float32, the head's output before the sigmoid: what says whether the net is
        sane (a NaN or inf logit has a sigmoid that may still look like a position)."""
        for conv in self.convs:
            x = conv_block(conv, x)
        x = nnx.relu(self.dense(x.reshape(x.shape[0], -1)))
        x = self.dropout(x, deterministic=key is None, rngs=key)
        # the sigmoid and the losses in float32 whatever the compute dtype (a no-op at it)
        return self.head(x)[:, 0].astype(jnp.float32)

    def __call__(self, x, key=None):
        """`key` turns dropout on (training); without it the network is deterministic."""
        return nnx.sigmoid(self.logit(x, key))


CnnParams = params_class("cnn")  # every field, default and check: the schema's


@pytree_dataclass
class CnnResult:
    """Per image: sx in pixels of the input image (continuous), sx_unit in [0, 1]."""

    sx: jax.Array
    sx_unit: jax.Array
    yaw_rate: jax.Array
    valid: jax.Array


def preprocess(image, size: int = INPUT_SIZE):
    """(H, W[, C]) image, uint8 or float -> (size, size, 1) float32 in [0, 1].

    Grey with OpenCV's weights, then area resampling; unbatched (vmap it).
    """
    return preprocess_grey(grey_levels(jnp.asarray(image)).astype(jnp.float32), size)


def preprocess_grey(grey, size: int = INPUT_SIZE):
    """(H, W) float grey levels in [0, 255] -> (size, size, 1) float32 in [0, 1]: the area
    resize alone, differentiable (the surrogate path of the gradient tuners uses it)."""
    return (area_resize(grey, size, size) / 255.0)[..., None]


def _cnn_core(params: CnnParams, model: HeadingCNN, image) -> CnnResult:
    width = image.shape[1]
    image, usable = usable_image(image)
    levels = grey_levels(image)
    z = model.logit(preprocess_grey(levels.astype(jnp.float32), params.size)[None])[0]
    # As the other camera methods: a constant image has nothing to see, and a NaN / inf or
    # out-of-range pixel, or a NaN / inf logit, is no estimate; then the centre and rate 0.
    valid = usable & (levels.max() > levels.min()) & jnp.isfinite(z)
    sx_unit = jnp.where(valid, nnx.sigmoid(jnp.where(valid, z, 0.0)), 0.5)
    rate, valid = _rate.gate(
        _rate.centroid_to_yaw_rate(sx_unit, 1.0, params.beta, params.max_yaw_rate), valid, params)
    return CnnResult(sx=sx_unit * width, sx_unit=sx_unit, yaw_rate=rate, valid=valid)


def cnn_heading(params: CnnParams, model: HeadingCNN, image) -> CnnResult:
    """Method c on `(H, W)`, `(..., H, W, 1)` or `(..., H, W, 3)` images (uint8 or float)."""
    check_params(params, "cnn")
    if not isinstance(model, HeadingCNN):
        raise TypeError(f"method cnn takes a HeadingCNN model, got {type(model).__name__}")
    split_batch(image)
    if model.arch.size != params.size:
        raise ValueError(f"model takes {model.arch.size}px inputs, params say {params.size}")
    return map_images(lambda im: _cnn_core(params, model, im), image)


def weights_dict(model: HeadingCNN) -> dict[str, np.ndarray]:
    """Flat {path: float32 array} of the model's parameters (the module docstring's keys)."""
    flat = nnx.to_flat_state(nnx.state(model, nnx.Param))
    return {".".join(str(p) for p in path): np.asarray(var.get_value(), np.float32)
            for path, var in flat}


def load_weights(model: HeadingCNN, weights: dict) -> HeadingCNN:
    """Copy `weights` (as from `weights_dict`) into `model`; shapes and keys must match."""
    state = nnx.state(model, nnx.Param)
    flat = nnx.to_flat_state(state)
    expected = {".".join(str(p) for p in path): var for path, var in flat}
    missing, extra = expected.keys() - weights.keys(), weights.keys() - expected.keys()
    if missing or extra:
        raise ValueError(f"CNN weights do not match the architecture: missing "
                         f"{sorted(missing)}, unexpected {sorted(extra)}")
    for name, var in expected.items():
        value = np.asarray(weights[name])
        if value.shape != var.get_value().shape:
            raise ValueError(f"CNN weight {name} has shape {value.shape}, "
                             f"expected {var.get_value().shape}")
        var.set_value(jnp.asarray(value, jnp.float32))
    return model


def model_from_weights(weights: dict, arch: Architecture = Architecture()) -> HeadingCNN:
    """Rebuild a HeadingCNN of `arch` holding `weights`."""
    return load_weights(HeadingCNN(arch, rngs=nnx.Rngs(0)), weights)


def parameter_count(model: HeadingCNN) -> int:
    return int(sum(v.size for v in weights_dict(model).values()))


def _arch_from_shapes(weights: dict, size: int) -> Architecture:
    """The widths, kernel and dense size read off the kernels' shapes."""
    n = sum(1 for k in weights if k.startswith("convs.") and k.endswith(".kernel"))
    kernels = [weights[f"convs.{i}.kernel"] for i in range(n)]
    return Architecture(widths=tuple(int(k.shape[-1]) for k in kernels),
                        dense=int(weights["dense.kernel"].shape[-1]),
                        kernel=int(kernels[0].shape[0]), size=int(size))


def load_model(path, size: int = INPUT_SIZE) -> HeadingCNN:
    """A trained HeadingCNN from a bundle folder (manifest.json), a `train-cnn` output
    folder (weights.npz + arch.json) or a bare weights .npz (architecture read off the
    shapes, input `size`). Errors name the path and what is wrong."""
    from pathlib import Path

    path = Path(path)
    if (path / "manifest.json").exists():
        from jaxheading.runtime.bundle import read_bundle

        bundle = read_bundle(path)
        if bundle.method != "cnn":
            raise ValueError(f"{path}: a {bundle.method} bundle holds no CNN")
        return model_from_weights(bundle.weights["cnn"],
                                  Architecture.from_dict(bundle.estimator["arch"]))
    from jaxheading.runtime.bundle import check_weights, read_npz

    arch = None
    if path.is_dir():
        if (path / "arch.json").exists():
            try:
                arch = Architecture.from_dict(jsonio.loads((path / "arch.json").read_text()))
            except (ValueError, TypeError, KeyError, AttributeError) as err:
                raise ValueError(f"{path / 'arch.json'}: not an architecture ({err})") from None
        path = path / "weights.npz"
    if not path.is_file():
        raise ValueError(f"{path}: no such file (a bundle, a train-cnn folder or a .npz)")
    try:  # every array refused from its .npy header if too large, as a bundle's
        weights = read_npz(path)
    except (ValueError, OSError) as err:
        raise ValueError(f"{path}: cannot read CNN weights: {err}") from None
    try:
        arch = arch or _arch_from_shapes(weights, size)
    except (KeyError, IndexError) as err:
        raise ValueError(f"{path}: not HeadingCNN weights (no {err})") from None
    except ValueError as err:  # shapes that fit no architecture within the limits
        raise ValueError(f"{path}: {err}") from None
    # the bundle's check: the keys and shapes of `arch`, finite real floats
    check_weights("cnn", {"arch": arch.to_dict()}, {"cnn": weights}, str(path))
    return model_from_weights(weights, arch)
