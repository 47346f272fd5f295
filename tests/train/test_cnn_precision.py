"""The CNN's training precision (`TrainSettings.precision`): float32 as it always was, and
bfloat16 mixed precision (bf16 convs and matmuls, float32 weights, optimizer and loss).

Tiny network and batch, everything jitted: the steps compile once per precision
(module fixture) and the layout checks only lower.
"""

import json
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from jaxheading.app import cli
from jaxheading.cnn import Architecture, HeadingCNN, weights_dict
from jaxheading.train import cnn_train

ARCH = Architecture(widths=(4, 8), dense=8, size=32)
BATCH = 16
TARGET = 0.9  # the cross-entropy's floor is its entropy
FLOOR = -(TARGET * np.log(TARGET) + (1 - TARGET) * np.log(1 - TARGET))


def _settings(precision):
    return cnn_train.TrainSettings(arch=ARCH, precision=precision, label="truth", lr=5e-3)


def _batch():
    """Frames of noise, the target 0.9 wherever there is one (3 in 4 frames)."""
    x = jax.random.uniform(jax.random.key(0), (BATCH, ARCH.size, ARCH.size, 1))
    ok = (np.arange(BATCH) % 4 != 0).astype(np.float32)
    return x, jnp.where(ok > 0, TARGET, 0.5), jnp.asarray(ok)


@pytest.fixture(scope="module")
def steps():
    """{precision: (step, params, opt_state)}, one compiled step each, the same start."""
    out = {}
    for precision in cnn_train.PRECISIONS:
        settings = _settings(precision)
        graphdef, params = nnx.split(HeadingCNN(ARCH, rngs=nnx.Rngs(0)))
        optimizer = cnn_train.make_optimizer(settings)
        params, opt_state = cnn_train.replicate((params, optimizer.init(params)))
        out[precision] = (cnn_train.make_step(graphdef, optimizer, settings), params, opt_state)
    return out


def _lowered(precision) -> str:
    settings = _settings(precision)
    graphdef, params = nnx.split(HeadingCNN(ARCH, rngs=nnx.Rngs(0)))
    optimizer = cnn_train.make_optimizer(settings)
    step = cnn_train.make_step(graphdef, optimizer, settings)
    return step.lower(params, optimizer.init(params), *_batch(), jax.random.key(1)).as_text()


def _dtypes(tree):
    return {jnp.dtype(leaf.dtype) for leaf in jax.tree.leaves(tree)
            if jnp.issubdtype(leaf.dtype, jnp.floating)}


def test_float32_is_the_default_and_computes_in_float32_alone(steps):
    assert cnn_train.TrainSettings().precision == "float32" == cnn_train.PRECISIONS[0]
    assert "bf16" not in _lowered("float32")  # no cast anywhere: the program it always was
    step, params, opt_state = steps["float32"]
    params, opt_state, loss = step(params, opt_state, *_batch(), jax.random.key(1))
    assert _dtypes((params, opt_state, loss)) == {jnp.dtype(jnp.float32)}


def test_a_bf16_step_keeps_float32_state_and_the_float32_loss(steps):
    losses = {}
    for precision, (step, params, opt_state) in steps.items():
        params, opt_state, losses[precision] = step(params, opt_state, *_batch(),
                                                    jax.random.key(1))  # same dropout too
        # master weights, Adam's moments and the loss: float32 at either precision
        assert _dtypes((params, opt_state, losses[precision])) == {jnp.dtype(jnp.float32)}
    # bf16 keeps 8 bits of mantissa (relative rounding 2**-9 per cast) through a few
    # layers of sums; 2% is far above that and far below a wrong loss
    assert float(losses["bfloat16"]) == pytest.approx(float(losses["float32"]), rel=0.02)


def test_the_bf16_step_casts_only_at_the_layers_and_adds_no_transposes():
    """Per parameter one cast to bf16 and one of its gradient back, plus the input, the
    logit and the logit's cotangent: nothing per step beyond the needed casts, and the
    convolutions keep float32's NHWC/HWIO layout (the same transposes: the dense
    kernels' gradients)."""
    f32, bf16 = _lowered("float32"), _lowered("bfloat16")
    n_params = len(weights_dict(HeadingCNN(ARCH, rngs=nnx.Rngs(0))))
    # float casts only: a max-pool's gradient mask (i1 -> bf16) is no change of precision
    casts = [c for c in re.findall(r"stablehlo\.convert .*bf16", bf16) if "xi1>" not in c]
    assert len(casts) == 2 * n_params + 3, "\n".join(casts)
    assert all("bf16" in line for line in re.findall(r"stablehlo\.convolution.*", bf16))
    assert bf16.count("stablehlo.transpose") == f32.count("stablehlo.transpose")


def test_a_few_bf16_steps_lower_the_loss_as_float32_does(steps):
    """The loss above its floor, of the float32 network without dropout (what `train`
    evaluates and exports), after a few steps of each precision from the same start."""
    x, y, w = _batch()
    graphdef = nnx.graphdef(HeadingCNN(ARCH, rngs=nnx.Rngs(0)))
    excess = jax.jit(lambda p: cnn_train.soft_cross_entropy(
        y, nnx.merge(graphdef, p).logit(x), w) - FLOOR)
    before = float(excess(steps["float32"][1]))
    after = {}
    for precision, (step, params, opt_state) in steps.items():
        for i in range(6):
            params, opt_state, _ = step(params, opt_state, x, y, w, jax.random.key(10 + i))
        after[precision] = float(excess(params))
        assert step._cache_size() == 1  # one compile for every step
    assert before > 0.1 and max(after.values()) < 0.1 * before, (before, after)
    assert after["bfloat16"] == pytest.approx(after["float32"], abs=0.01 * before), after


def test_bad_precisions_and_old_settings_files(tmp_path, monkeypatch, capsys):
    with pytest.raises(ValueError, match=r"precision must be one of \('float32', 'bfloat16'\)"):
        _settings("float16")
    with pytest.raises(SystemExit) as exit_info:  # argparse's choices, in one line
        cli.main(["train-cnn", "--precision", "float16", "--out", str(tmp_path / "cli")])
    assert exit_info.value.code == 2
    assert "--precision: invalid choice: 'float16'" in capsys.readouterr().err
    # saved and read back like the other settings
    settings = _settings("bfloat16")
    assert settings.to_dict()["precision"] == "bfloat16"
    assert cnn_train.TrainSettings.from_dict(json.loads(json.dumps(settings.to_dict()))) \
        == settings
    # a settings.json from before the setting existed resumes as float32 and only so
    old = _settings("float32").to_dict()
    del old["precision"]
    (tmp_path / "settings.json").write_text(json.dumps(old))

    def past_the_check(*args, **kwargs):
        raise RuntimeError("past the settings check")

    monkeypatch.setattr(cnn_train, "_datasets", past_the_check)
    with pytest.raises(RuntimeError, match="past the settings check"):
        cnn_train.train(_settings("float32"), tmp_path)
    (tmp_path / "settings.json").write_text(json.dumps(old))
    with pytest.raises(ValueError, match="other settings"):
        cnn_train.train(settings, tmp_path)
    # make_step derives its bf16 network from settings.arch: a graphdef of another refuses
    other = nnx.split(HeadingCNN(Architecture(widths=(4,), dense=8, size=32),
                                 rngs=nnx.Rngs(0)))[0]
    with pytest.raises(ValueError, match="not that of HeadingCNN"):
        cnn_train.make_step(other, cnn_train.make_optimizer(settings), settings)
