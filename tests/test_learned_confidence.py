"""The learned confidence: what the train step's NLL trains, its map from the
head's error scale, the Predictor's fields (alone and combined with the
left-right check), and `nbs predict`'s files. (The head's outputs:
tests/test_model.py; the loss's values and gradients: tests/test_losses.py.)"""

import jax
import jax.numpy as jnp
import numpy as np
from helpers import EXPORT_NATIVE, TINY_MODEL, random_batch, random_params

from nbs_jax.cli import main
from nbs_jax.config import load_config
from nbs_jax.data import io
from nbs_jax.inference import Predictor
from nbs_jax.inference.confidence import LRCheck, lr_consistency
from nbs_jax.inference.learned_confidence import combine, learned_confidence
from nbs_jax.model import build_model
from nbs_jax.train.step import make_loss_fn


def test_the_train_steps_nll_trains_the_scale_head_and_not_the_disparity_head():
    """Through the model: the NLL's gradient reaches the scale head and the layers
    both heads share (head_conv1 and below), never the disparity's own convs."""
    config = load_config("nbs_tiny", [*TINY_MODEL, "resolution=(28,28)", "train.batch_size=1",
                                      "model.decoder.confidence=true"])  # fmt: skip
    loss_fn = make_loss_fn(build_model(config), config)
    batch = random_batch(config)
    grad = jax.jit(jax.grad(lambda p: loss_fn(p, batch, jnp.int32(0))[1]["confidence_nll"]))
    decoder = grad(random_params(config))["decoder"]
    heads = ("head_conv1", "head_conv2", "head_conv3", "scale_conv2", "scale_conv3")
    peak = {k: float(jnp.abs(decoder[k]["kernel"]).max()) for k in heads}
    assert peak["head_conv2"] == peak["head_conv3"] == 0.0
    assert min(peak["scale_conv2"], peak["scale_conv3"], peak["head_conv1"]) > 0


def test_the_map_is_exp_of_minus_b_and_zero_where_b_is_not_finite():
    b = np.array([0.0, 1.0, 2.0, np.nan, np.inf], np.float32)
    np.testing.assert_allclose(learned_confidence(b), [1, np.exp(-1), np.exp(-2), 0, 0])
    np.testing.assert_allclose(learned_confidence(b[:3], tau=2.0), np.exp(-b[:3] / 2))
    assert combine(None, None) is None
    np.testing.assert_array_equal(combine(b[:2], None), b[:2])
    np.testing.assert_allclose(combine(b[:3], np.float32([0.5, 0.5, 2])), [0, 0.5, 4])


def shift_with_scale(params, left, right, shift=3.0):
    """A stand-in model with the head: constant disparity, and b growing along x
    from 0.5 to 1.5 px of the native width."""
    w = left.shape[2]
    disparity = jnp.full(left.shape[:3], shift)
    scale = jnp.broadcast_to(jnp.linspace(0.5, 1.5, w), left.shape[:3])
    return disparity, jnp.log(scale)


def test_predictor_returns_the_learned_confidence_at_the_original_size():
    """b maps back like a disparity (resized, times the width ratio), the confidence
    is exp(-b / 1 px) of that, and with the left-right check `confidence` is the
    product of the two, each factor kept beside it."""
    native_w = EXPORT_NATIVE[1]
    plain = Predictor(shift_with_scale, {}, resolution=EXPORT_NATIVE, patch_size=14)
    left = np.random.default_rng(0).integers(0, 256, (21, 2 * native_w, 3), np.uint8)
    result = plain(left, left)
    assert result.error_scale.shape == result.confidence.shape == (21, 2 * native_w)
    assert result.lr_confidence is None and result.occlusion is None
    # Twice the native width: b doubles, from ~1 px on the left edge to ~3 px on the right.
    np.testing.assert_allclose(result.error_scale[:, [0, -1]], [[1.0, 3.0]] * 21, atol=0.03)
    np.testing.assert_allclose(result.learned_confidence, np.exp(-result.error_scale), rtol=1e-6)
    np.testing.assert_array_equal(result.confidence, result.learned_confidence)
    assert 0 <= result.confidence.min() and result.confidence.max() <= 1
    assert plain(left, mono=True).confidence is not None  # no second view needed

    checked = Predictor(shift_with_scale, {}, resolution=EXPORT_NATIVE, patch_size=14,
                        lr_check=LRCheck(tau=0.5))  # fmt: skip
    both = checked(left, left)
    np.testing.assert_allclose(both.learned_confidence, result.learned_confidence, rtol=1e-6)
    want_lr, _ = lr_consistency(both.disparity, both.disparity_right, LRCheck(tau=0.5))
    np.testing.assert_allclose(both.lr_confidence, want_lr, rtol=1e-6)
    np.testing.assert_allclose(both.confidence, want_lr * result.learned_confidence, rtol=1e-6)


def test_predict_cli_writes_the_learned_confidence(tiny_confidence_checkpoint, tmp_path):
    """A random-weight checkpoint with the head: `_conf` is its learned confidence;
    with --lr-check the product, and both factors are written beside it."""
    root, _, _ = tiny_confidence_checkpoint
    rng = np.random.default_rng(3)
    for name in ("l.png", "r.png"):
        io.write_image(tmp_path / name, rng.integers(0, 256, (23, 31, 3), np.uint8))
    out = tmp_path / "out"
    argv = ["predict", "--checkpoint", str(root), str(tmp_path / "l.png"),
            str(tmp_path / "r.png"), "-o", str(out), "--lr-check"]  # fmt: skip
    assert main(argv) == 0
    conf = np.load(out / "l_conf.npy")
    learned, lr = np.load(out / "l_conf_learned.npy"), np.load(out / "l_conf_lr.npy")
    assert conf.shape == learned.shape == lr.shape == (23, 31) and conf.dtype == np.float32
    assert 0 <= learned.min() and learned.max() <= 1 and learned.std() > 0
    np.testing.assert_allclose(conf, learned * lr, rtol=1e-6)
    conf8 = io.read_image(out / "l_conf.png")[..., 0]
    np.testing.assert_array_equal(conf8, np.round(conf * 255).astype(np.uint8))
    assert (out / "l_occ.png").is_file()
