"""Masked L1 and multi-scale gradient matching: values, masking, gradients."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from nbs_jax import losses
from nbs_jax.config import base_config
from nbs_jax.errors import ConfigError, InputError

# Eager jax dispatches op by op; compiled, each test case runs in milliseconds.
l1 = jax.jit(losses.l1_loss, static_argnames="reduction")
gm = jax.jit(losses.gradient_matching_loss, static_argnames=("scales", "reduction"))
nll = jax.jit(losses.laplace_nll_loss, static_argnames="reduction")


def _total(config=None):
    return jax.jit(lambda p, g, v: losses.total_loss(p, g, v, config))


def _grad(config=None):
    return jax.jit(jax.grad(lambda p, g, v: losses.total_loss(p, g, v, config)[0]))


def _reference_gm(pred, gt, valid, scales):
    """Per-image MiDaS gradient matching, written as plain loops over pairs."""
    per_image = []
    for p, g, v in zip(pred, gt, valid, strict=True):
        mask = v & np.isfinite(g) & (g > 0)
        if not mask.any():
            continue
        total = 0.0
        for k in range(scales):
            s = 2**k
            d, m = (p - np.where(mask, g, 0))[::s, ::s], mask[::s, ::s]
            grad = 0.0
            h, w = d.shape
            for y in range(h):
                for x in range(w):
                    if x + 1 < w and m[y, x] and m[y, x + 1]:
                        grad += abs(d[y, x + 1] - d[y, x])
                    if y + 1 < h and m[y, x] and m[y + 1, x]:
                        grad += abs(d[y + 1, x] - d[y, x])
            total += grad / max(m.sum(), 1)
        per_image.append(total)
    return float(np.mean(per_image)) if per_image else 0.0


def _batch(seed=0, b=2, h=9, w=11):
    rng = np.random.default_rng(seed)
    gt = rng.uniform(1.0, 20.0, (b, h, w)).astype(np.float32)
    pred = gt + rng.normal(0.0, 2.0, (b, h, w)).astype(np.float32)
    valid = rng.uniform(size=(b, h, w)) > 0.25
    gt[0, 0, :3] = np.inf  # holes the dataset marks with inf/nan/0
    gt[1, 2, 4] = np.nan
    gt[1, 5, 5] = 0.0
    return pred, gt, valid


def test_l1_hand_computed():
    pred = np.array([[[1.0, 2.0], [3.0, 4.0]]], np.float32)
    gt = np.array([[[2.0, np.inf], [1.0, 0.0]]], np.float32)  # only (0,0) and (1,0) count
    assert float(l1(pred, gt)) == pytest.approx((1.0 + 2.0) / 2)
    valid = np.array([[[True, True], [False, True]]])
    assert float(l1(pred, gt, valid)) == pytest.approx(1.0)


def test_gm_hand_computed():
    # D = pred - gt = [[0, 1, 3], [2, 2, 2]] with all pixels valid, one scale:
    # x pairs |1-0| + |3-1| + 0 + 0 = 3, y pairs |2-0| + |2-1| + |2-3| = 4 -> 7 / 6.
    gt = np.full((1, 2, 3), 5.0, np.float32)
    pred = gt + np.array([[[0, 1, 3], [2, 2, 2]]], np.float32)
    assert float(gm(pred, gt, scales=1)) == pytest.approx(7 / 6)
    # Scale 2 keeps pixels (0,0) and (0,2): one x pair |3 - 0| over 2 valid pixels.
    assert float(gm(pred, gt, scales=2)) == pytest.approx(7 / 6 + 1.5)


@pytest.mark.parametrize("scales", [1, 4])
def test_gm_matches_loop_reference(scales):
    pred, gt, valid = _batch()
    got = float(gm(pred, gt, valid, scales=scales))
    assert got == pytest.approx(_reference_gm(pred, gt, valid, scales), rel=1e-5)


def test_gm_zero_for_constant_offset_while_l1_is_not():
    _, gt, valid = _batch()
    gt = np.round(gt * 64) / 64  # on a 1/64 grid pred - gt is exactly the offset
    pred = np.where(np.isfinite(gt), gt, 0.0) + 3.5
    assert float(gm(pred, gt, valid)) == 0.0
    assert float(l1(pred, gt, valid)) == 3.5


def test_invariant_to_values_in_invalid_regions():
    pred, gt, valid = _batch()
    mask = np.asarray(losses.valid_mask(gt, valid))
    rng = np.random.default_rng(1)
    pred2 = np.where(mask, pred, rng.uniform(-1e4, 1e4, pred.shape)).astype(np.float32)
    gt2 = np.where(mask, gt, rng.choice([np.inf, -np.inf, np.nan, 0.0, 1e6], gt.shape))
    gt2 = gt2.astype(np.float32)
    total = _total(base_config().loss)
    a, terms_a = total(pred, gt, valid)
    b, terms_b = total(pred2, gt2, valid)
    assert float(a) == float(b)
    assert float(terms_a["gm"]) == float(terms_b["gm"]) > 0


def test_gradients_finite_and_zero_outside_mask():
    pred, gt, valid = _batch()
    gt = gt.copy()
    gt[0, 3, :] = np.nan
    gt[1, :, 2] = -np.inf
    grad = np.asarray(_grad()(pred, gt, valid))
    assert np.isfinite(grad).all()
    mask = np.asarray(losses.valid_mask(gt, valid))
    assert (grad[~mask] == 0).all()
    assert np.abs(grad[mask]).sum() > 0


def test_safe_zero_without_valid_pixels():
    pred, gt, valid = _batch()
    empty = valid.copy()
    empty[1] = False
    for reduction in losses.REDUCTIONS:
        total = _total({"gm_weight": 1.0, "gm_scales": 2, "reduction": reduction})
        both, _ = total(pred, gt, empty)
        first, _ = total(pred[:1], gt[:1], empty[:1])
        assert float(both) == pytest.approx(float(first), rel=1e-6)  # empty image adds 0
    none = np.zeros_like(valid)
    loss, terms = _total()(pred, gt, none)
    assert float(loss) == 0.0 and float(terms["valid_fraction"]) == 0.0
    assert (np.asarray(_grad()(pred, gt, none)) == 0).all()


def test_reductions_differ_only_in_weighting():
    pred, gt, valid = _batch()
    full = np.ones_like(valid)
    gt = np.abs(np.nan_to_num(gt, nan=1.0, posinf=1.0)) + 1.0  # every pixel valid
    per_image = l1(pred, gt, full, reduction="per_image")
    pooled = l1(pred, gt, full, reduction="pooled")
    assert float(per_image) == pytest.approx(float(pooled), rel=1e-6)  # equal counts
    sparse = full.copy()
    sparse[0, 1:] = False  # image 0: one row; image 1: dense
    ref = np.abs(pred - gt)
    expected_per_image = (ref[0, 0].mean() + ref[1].mean()) / 2
    expected_pooled = np.concatenate([ref[0, 0], ref[1].ravel()]).mean()
    got = l1(pred, gt, sparse, reduction="per_image")
    assert float(got) == pytest.approx(expected_per_image, rel=1e-5)
    got = l1(pred, gt, sparse, reduction="pooled")
    assert float(got) == pytest.approx(expected_pooled, rel=1e-5)


def test_gradients_match_finite_differences_float64():
    rng = np.random.default_rng(2)
    gt = rng.uniform(1.0, 5.0, (2, 5, 6))
    gt[0, 1, 2] = np.inf
    gt[1, 3, 0] = np.nan
    valid = rng.uniform(size=gt.shape) > 0.2
    # Keep |D| differences away from 0 so that every |.| is differentiable here.
    pred = gt + rng.choice([-1.0, 1.0], gt.shape) * rng.uniform(0.3, 1.0, gt.shape)
    pred = np.where(np.isfinite(pred), pred, 2.0) + np.arange(pred.size).reshape(pred.shape) * 0.37
    config = {"gm_weight": 0.7, "gm_scales": 3, "reduction": "per_image"}
    with jax.enable_x64(True):
        f = jax.jit(lambda p: losses.total_loss(p, jnp.asarray(gt), jnp.asarray(valid), config)[0])
        p0 = jnp.asarray(pred, jnp.float64)
        grad = np.asarray(jax.grad(f)(p0))
        assert grad.dtype == np.float64
        eps = 1e-6
        numeric = np.zeros_like(pred)
        for idx in np.ndindex(pred.shape):
            e = np.zeros_like(pred)
            e[idx] = eps
            numeric[idx] = (float(f(p0 + e)) - float(f(p0 - e))) / (2 * eps)
    np.testing.assert_allclose(grad, numeric, rtol=1e-6, atol=1e-8)


def test_total_loss_is_l1_plus_weighted_gm_and_jits():
    pred, gt, valid = _batch()
    config = base_config().loss
    with config.unlocked():
        config.gm_weight = 0.25
    loss, terms = _total(config)(pred, gt, valid)
    l1_value = float(l1(pred, gt, valid))
    gm_value = float(gm(pred, gt, valid, scales=config.gm_scales))
    assert float(loss) == pytest.approx(l1_value + 0.25 * gm_value, rel=1e-6)
    assert float(terms["l1"]) == pytest.approx(l1_value, rel=1e-6)
    loss_bf16, _ = _total(config)(jnp.asarray(pred, jnp.bfloat16), gt, valid)
    assert loss_bf16.dtype == jnp.float32 and np.isfinite(float(loss_bf16))


def test_bad_arguments_raise_project_errors():
    pred, gt, valid = _batch()
    with pytest.raises(ConfigError, match="reduction"):
        losses.total_loss(pred, gt, valid, {"reduction": "mean"})
    with pytest.raises(ConfigError, match="gm_scales"):
        losses.gradient_matching_loss(pred, gt, valid, scales=0)
    with pytest.raises(InputError, match="shape"):
        losses.l1_loss(pred[:, :4], gt, valid)


# --------------------------------------------------------------------------- confidence NLL


def test_laplace_nll_hand_computed():
    # Valid pixels (0,0): |1 - 2| e^0 + 0 = 1 and (1,0): |3 - 1| e^-ln2 + ln2 = 1 + ln2;
    # (0,1) has inf gt and (1,1) gt 0, and their huge s must not reach the value.
    pred = np.array([[[1.0, 2.0], [3.0, 4.0]]], np.float32)
    gt = np.array([[[2.0, np.inf], [1.0, 0.0]]], np.float32)
    s = np.array([[[0.0, -1e4], [np.log(2.0), -1e4]]], np.float32)
    assert float(nll(pred, s, gt, None)) == pytest.approx((1 + 1 + np.log(2)) / 2, rel=1e-6)


def test_laplace_nll_stops_the_residual_and_trains_the_scale():
    """The NLL sends no gradient into the disparity, so with the head the
    disparity's gradient is the L1 + GM one; into s it is (1 - |d - gt| e^-s) / n
    on valid pixels (per image, n = valid count) and 0 elsewhere."""
    pred, gt, valid = _batch()
    s = np.random.default_rng(1).normal(0.5, 0.5, pred.shape).astype(np.float32)
    config = base_config().loss
    with config.unlocked():
        config.confidence_weight = 0.5
        config.gm_scales = 1  # compiles faster; the GM term is still in the gradient
    total = lambda p, s: losses.total_loss(p, gt, valid, config, log_scale=s)
    d_pred, d_s = jax.jit(jax.grad(lambda p, s: total(p, s)[0], argnums=(0, 1)))(pred, s)
    np.testing.assert_allclose(d_pred, _grad(config)(pred, gt, valid), rtol=1e-6, atol=1e-9)
    mask = valid & np.isfinite(gt) & (gt > 0)
    n = mask.sum(axis=(1, 2), keepdims=True) * pred.shape[0]  # per image, then the batch mean
    residual = np.abs(pred - np.where(mask, gt, 0))
    want = np.where(mask, 0.5 * (1 - residual * np.exp(-s)) / n, 0.0)
    np.testing.assert_allclose(d_s, want, rtol=1e-4, atol=1e-7)
    loss, terms = jax.jit(total)(pred, s)
    assert float(loss) == pytest.approx(
        float(_total(config)(pred, gt, valid)[0]) + 0.5 * float(terms["confidence_nll"]), rel=1e-6
    )
    # The scale that minimises the NLL is the residual: exp(s) learns E|error|.
    best = np.log(np.maximum(residual, 1e-3))
    at_best = float(nll(pred, best, gt, valid))
    assert at_best < float(nll(pred, best + 0.1, gt, valid))
    assert at_best < float(nll(pred, best - 0.1, gt, valid))
    with pytest.raises(ConfigError, match="confidence_weight"):
        losses.total_loss(pred, gt, valid, {"confidence_weight": -1.0}, log_scale=s)
    with pytest.raises(InputError, match="log_scale"):
        losses.laplace_nll_loss(pred, s[:, :4], gt, valid)
