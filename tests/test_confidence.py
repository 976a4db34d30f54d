"""Left-right consistency: the oracle's two views agree on visible pixels and not on
occluded ones; the mirrored pass gives the right view; the Predictor and CLI wiring."""

import jax.numpy as jnp
import numpy as np
import pytest
from helpers import TINY_MODEL, random_params

from nbs_jax.checkpoint import save_checkpoint
from nbs_jax.cli import main
from nbs_jax.config import load_config
from nbs_jax.data import io
from nbs_jax.data.synthetic import SyntheticStereo
from nbs_jax.errors import ConfigError, InputError
from nbs_jax.inference import Predictor
from nbs_jax.inference.confidence import (
    LRCheck,
    lr_consistency,
    lr_disagreement,
    mirrored_pass,
)
from nbs_jax.inference.predictor import model_forward

NATIVE = (28, 42)
TINY = [*TINY_MODEL, f"resolution={NATIVE}"]


def scenes(n=6):
    """Held-out-style procedural scenes with occlusions and both views' ground truth."""
    return SyntheticStereo.from_spec(f"{n}@seed=5,h=64,w=128,max_disp=16")


# --------------------------------------------------------------------------- the check


def test_an_oracle_is_confident_where_both_views_see_the_point():
    """The synthetic source's own left and right disparities as the two passes:
    confidence 1 on every non-occluded pixel, low on the occluded ones."""
    occluded_conf, flagged, occluded_total = [], 0, 0
    for sample in scenes():
        nocc = sample["nocc"]
        assert 0.02 < (~nocc).mean() < 0.5  # the scenes do have occlusions
        conf, occ = lr_consistency(sample["disparity"], sample["disparity_right"])
        assert conf.dtype == np.float32 and conf.min() >= 0 and conf.max() <= 1
        np.testing.assert_allclose(conf[nocc], 1.0, atol=1e-4)
        assert not occ[nocc].any()  # no visible pixel is called occluded
        occluded_conf.append(conf[~nocc])
        flagged += occ[~nocc].sum()
        occluded_total += (~nocc).sum()
    occluded_conf = np.concatenate(occluded_conf)
    assert occluded_conf.mean() < 0.1, occluded_conf.mean()
    assert flagged / occluded_total > 0.9  # recall of the 1-px mask, measured 0.97


def test_disagreement_samples_the_right_view_linearly_and_flags_the_frame():
    h, w = 2, 10
    d_left = np.full((h, w), 2.5, np.float32)
    d_right = np.tile(np.arange(w, dtype=np.float32), (h, 1))  # d_R(x) = x
    diff = lr_disagreement(d_left, d_right)
    x = np.arange(w)
    expected = np.where(x - 2.5 >= 0, np.abs(2.5 - (x - 2.5)), np.inf)  # d_R(x - 2.5)
    np.testing.assert_allclose(diff, np.broadcast_to(expected, (h, w)), rtol=1e-6)
    conf, occ = lr_consistency(d_left, d_right, LRCheck(tau=2.0, threshold=0.75))
    np.testing.assert_allclose(conf, np.exp(-expected / 2.0)[None].repeat(h, 0), rtol=1e-6)
    np.testing.assert_array_equal(occ[0], expected > 0.75)
    assert (conf[:, :3] == 0).all() and occ[:, :3].all()  # x - d < 0: out of the right frame

    d_left[0, 5] = np.nan  # a non-finite prediction
    d_right[1, 1] = np.inf  # a non-finite right view
    d_left[1, 2] = 2.0  # x_r = 0 exactly: only d_R(0) counts, not the inf beside it
    diff = lr_disagreement(d_left, d_right)
    assert np.isinf(diff[0, 5])
    assert np.isinf(diff[1, 3]) and np.isinf(diff[1, 4])  # x_r = 0.5, 1.5 touch pixel 1
    assert diff[1, 2] == 2.0 and diff[1, 5] == 0.0  # x_r = 2.5: between finite pixels 2, 3


def test_bad_inputs():
    with pytest.raises(InputError, match="one shape"):
        lr_disagreement(np.zeros((4, 5)), np.zeros((4, 6)))
    for bad in (0, -1.0, float("nan"), float("inf")):
        with pytest.raises(ConfigError, match="must be positive"):
            LRCheck(tau=bad)
        with pytest.raises(ConfigError, match="must be positive"):
            LRCheck(threshold=bad)


def test_the_mirrored_pass_is_the_swapped_mirrored_pair():
    """One call of the model on a doubled batch; its second half, mirrored back, is
    the model's answer for (mirror(right), mirror(left))."""
    calls = []

    def red_channel(params, left, right):  # a stand-in model that also records its batch
        calls.append(left.shape)
        return left[..., 0] * 10 + right[..., 1]

    rng = np.random.default_rng(0)
    left, right = rng.uniform(0, 1, (2, 3, 5, 7, 3)).astype(np.float32)
    d_left, d_right = mirrored_pass(red_channel)(None, jnp.asarray(left), jnp.asarray(right))
    assert calls == [(6, 5, 7, 3)]
    np.testing.assert_allclose(d_left, left[..., 0] * 10 + right[..., 1], rtol=1e-6)
    np.testing.assert_allclose(d_right, right[..., 0] * 10 + left[..., 1], rtol=1e-6)


# --------------------------------------------------------------------------- the predictor


def shift_oracle(params, left, right, max_shift=8):
    """Per image, the constant shift s with right(x - s) closest to left(x)."""
    costs = jnp.stack(
        [
            jnp.abs(left - jnp.roll(right, s, axis=2))[:, :, max_shift:].mean(axis=(1, 2, 3))
            for s in range(max_shift)
        ]
    )
    shift = jnp.argmin(costs, axis=0).astype(jnp.float32)
    return jnp.broadcast_to(shift[:, None, None], left.shape[:3])


def test_predictor_lr_check_with_a_perfect_matcher():
    """A pair shifted by s px: both passes find s, so the confidence is 1 except in
    the s columns whose points leave the right image, which are occluded."""
    predictor = Predictor(shift_oracle, {}, resolution=NATIVE, patch_size=14, batch_size=2,
                          lr_check=True)  # fmt: skip
    rng = np.random.default_rng(0)
    pairs = []
    for shift in (3, 5, 2):
        texture = rng.uniform(0, 1, (NATIVE[0], NATIVE[1] + shift, 3)).astype(np.float32)
        pairs.append((texture[:, : NATIVE[1]], texture[:, shift : shift + NATIVE[1]], shift))
    results = predictor([p[0] for p in pairs], [p[1] for p in pairs])  # two batches of 2
    for (_, _, shift), result in zip(pairs, results, strict=True):
        np.testing.assert_allclose(result.disparity, shift)
        np.testing.assert_allclose(result.disparity_right, shift)
        np.testing.assert_allclose(result.confidence[:, shift:], 1.0)
        assert (result.confidence[:, :shift] == 0).all()
        np.testing.assert_array_equal(result.occlusion.any(axis=0), np.arange(NATIVE[1]) < shift)


@pytest.fixture(scope="module")
def tiny():
    config = load_config("nbs_tiny", TINY)
    return config, random_params(config), model_forward(config)


def test_predictor_lr_check_runs_the_model_on_the_mirrored_pair(tiny):
    """At another input size (resized): the left view's disparity is the plain
    predictor's, the right view's is the plain predictor's on the mirrored,
    swapped pair, mirrored back, and the confidence is their agreement."""
    config, params, forward = tiny
    plain = Predictor(forward, params, resolution=NATIVE, patch_size=14)
    checked = Predictor(forward, params, resolution=NATIVE, patch_size=14, batch_size=2,
                        lr_check=LRCheck(tau=0.5, threshold=2.0))  # fmt: skip
    rng = np.random.default_rng(1)
    left, right = rng.integers(0, 256, (2, 33, 50, 3), np.uint8)
    result = checked(left, right)
    assert plain(left, right).confidence is None
    np.testing.assert_allclose(result.disparity, plain(left, right).disparity, atol=1e-4)
    mirrored = plain(right[:, ::-1], left[:, ::-1]).disparity[:, ::-1]
    np.testing.assert_allclose(result.disparity_right, mirrored, atol=1e-4)
    conf, occ = lr_consistency(result.disparity, mirrored, LRCheck(tau=0.5, threshold=2.0))
    np.testing.assert_allclose(result.confidence, conf, atol=1e-3)
    assert result.confidence.shape == result.occlusion.shape == (33, 50)
    with pytest.raises(InputError, match="mono"):
        checked(left, right, mono=True)


# --------------------------------------------------------------------------- the CLI


def test_predict_cli_writes_confidence_and_occlusion(tiny, tmp_path, capsys):
    config, params, _ = tiny
    save_checkpoint(tmp_path / "run", 1, params, config)
    rng = np.random.default_rng(2)
    for name in ("l.png", "r.png"):
        io.write_image(tmp_path / name, rng.integers(0, 256, (23, 31, 3), np.uint8))
    out = tmp_path / "out"
    argv = ["predict", "--checkpoint", str(tmp_path / "run"), str(tmp_path / "l.png"),
            str(tmp_path / "r.png"), "-o", str(out), "--lr-check",
            "--occ-threshold", "0.5"]  # fmt: skip
    assert main(argv) == 0
    conf = np.load(out / "l_conf.npy")
    assert conf.shape == (23, 31) and conf.dtype == np.float32
    assert 0 <= conf.min() and conf.max() <= 1
    conf8 = io.read_image(out / "l_conf.png")[..., 0]  # gray, read as RGB
    np.testing.assert_array_equal(conf8, np.round(conf * 255).astype(np.uint8))
    occ = io.read_image(out / "l_occ.png")[..., 0]
    assert set(np.unique(occ)) <= {0, 255}
    # The mask is the disagreement above 0.5 px, i.e. confidence below exp(-0.5).
    np.testing.assert_array_equal(occ == 255, conf < np.exp(-0.5))

    assert main([*argv[:7], "--lr-tau", "2"]) == 2
    assert "need --lr-check" in capsys.readouterr().err
    assert main([*argv, "--mono"]) == 2
    assert "--mono has only one" in capsys.readouterr().err
