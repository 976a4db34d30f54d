"""Training losses: masked L1, multi-scale gradient matching, and the
Laplacian NLL of the optional confidence head.

The paper ("Training Objective") trains with

    L = L_L1 + w * L_gm,   L_L1 = sum_i M_i |gt_i - pred_i| / sum_i M_i,

where M_i = 1(gt_i > 0), and L_gm is the MegaDepth/MiDaS gradient matching
term: the l1 norm of the x/y finite differences of D = pred - gt, over pixel
pairs whose two pixels are both valid, at K scales, normalised by the valid
count. Here a pixel is valid where gt is finite, > 0 and inside the optional
`valid` mask, so datasets may store inf/nan/0 in their holes. With
`signed=True` (a model with `model.decoder.output="signed"`) the sign test is
dropped: negative gt is supervised, and holes must be marked by `valid` or by
a non-finite value.

Conventions (these are choices; the paper's formulas are per image):
- Scales follow MiDaS' reference `GradientLoss`: scale k takes every 2^k-th
  pixel of D and of the mask (strided subsampling, so the mask at scale k is
  exactly the validity of the pixels that D keeps), and each scale is
  normalised by its own valid count.
- `reduction="per_image"` (default): each image is normalised by its own
  valid count and the batch loss is the mean over the images that have any
  valid pixel, so a sparse-gt image weighs as much as a dense one.
  `reduction="pooled"` normalises once by the batch's valid count (MiDaS'
  `reduction_batch_based`). Images without valid pixels add exactly 0.
- Invalid pixels never reach arithmetic: gt is replaced by 0 there with
  `jnp.where` before the subtraction, so inf/nan in the holes give neither
  NaN values nor NaN gradients.

With the confidence head (`model.decoder.confidence`, not in the paper) the
model also predicts s = log b, b the Laplace scale of the error in pixels,
and `total_loss` adds `loss.confidence_weight` times

    L_nll = sum_i M_i (|sg(pred_i) - gt_i| exp(-s_i) + s_i) / sum_i M_i,

the Laplace NLL without its constant log 2, reduced like the L1. Its minimum
over s is at b = |error|, so exp(s) learns the expected absolute error. The
residual is stopped (sg): without it the NLL's gradient in pred is
exp(-s) sign(pred - gt), an L1 reweighted by the predicted confidence, which
would pull the disparity towards the pixels it is already sure of and give
up on the hard ones (the NLL can lower itself by raising s there instead of
fixing them). Stopped, the NLL has no gradient in pred: the disparity's
own head convolutions are trained by L1 + GM alone, s by the NLL, and the
layers the two heads share (head_conv1 and below, the encoder) get both,
the NLL's scaled by `loss.confidence_weight`.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import jax
import jax.numpy as jnp

from nbs_jax.errors import ConfigError, InputError

REDUCTIONS = ("per_image", "pooled")


def valid_mask(gt: jax.Array, valid: jax.Array | None = None, signed: bool = False) -> jax.Array:
    """Pixels that carry supervision: finite, positive (any sign if `signed`) gt
    inside `valid`."""
    mask = jnp.isfinite(gt) if signed else jnp.isfinite(gt) & (gt > 0)
    if valid is not None:
        mask &= valid.astype(bool)
    return mask


def _check(pred: jax.Array, gt: jax.Array, valid: jax.Array | None) -> None:
    if pred.ndim != 3 or pred.shape != gt.shape:
        raise InputError(
            f"losses expect pred and gt of one shape (B, H, W), got {pred.shape} and {gt.shape}"
        )
    if valid is not None and valid.shape != gt.shape:
        raise InputError(f"valid mask shape {valid.shape} does not match gt shape {gt.shape}")
    if gt.shape[0] == 0:
        raise InputError("losses need a non-empty batch")


def _check_reduction(reduction: str) -> None:
    if reduction not in REDUCTIONS:
        raise ConfigError(f"loss.reduction must be one of {REDUCTIONS}, got {reduction!r}")


def _masked_difference(pred: jax.Array, gt: jax.Array, mask: jax.Array) -> jax.Array:
    """D = pred - gt on valid pixels and 0 elsewhere, never touching invalid gt.

    Computed in at least float32 (a bf16 prediction is upcast), float64 in x64 tests.
    """
    dtype = jnp.result_type(pred.dtype, jnp.float32)
    safe_gt = jnp.where(mask, gt.astype(dtype), 0.0)
    return jnp.where(mask, pred.astype(dtype) - safe_gt, 0.0)


def _normalised(sums: jax.Array, counts: jax.Array) -> jax.Array:
    """Per-image sum / count with 0 (not NaN) for images without valid pixels."""
    return sums / jnp.maximum(counts, 1).astype(sums.dtype)


def _mean_over_supervised(per_image: jax.Array, counts: jax.Array) -> jax.Array:
    has_pixels = counts > 0
    total = jnp.sum(jnp.where(has_pixels, per_image, 0.0))
    return total / jnp.maximum(jnp.sum(has_pixels), 1).astype(per_image.dtype)


def _reduce(sums: jax.Array, counts: jax.Array, reduction: str) -> jax.Array:
    if reduction == "per_image":
        return _mean_over_supervised(_normalised(sums, counts), counts)
    return jnp.sum(sums) / jnp.maximum(jnp.sum(counts), 1).astype(sums.dtype)


def l1_loss(
    pred: jax.Array,
    gt: jax.Array,
    valid: jax.Array | None = None,
    *,
    reduction: str = "per_image",
    signed: bool = False,
) -> jax.Array:
    """Masked mean of |pred - gt| over valid pixels; pred, gt (B, H, W)."""
    _check(pred, gt, valid)
    _check_reduction(reduction)
    mask = valid_mask(gt, valid, signed)
    diff = _masked_difference(pred, gt, mask)
    sums = jnp.sum(jnp.abs(diff), axis=(1, 2))
    counts = jnp.sum(mask, axis=(1, 2))
    return _reduce(sums, counts, reduction)


def _gradient_sums(diff: jax.Array, mask: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Per image: sum of |dD/dx| + |dD/dy| over valid pairs, and the valid count."""
    pair_x = mask[:, :, 1:] & mask[:, :, :-1]
    pair_y = mask[:, 1:, :] & mask[:, :-1, :]
    grad_x = jnp.where(pair_x, jnp.abs(diff[:, :, 1:] - diff[:, :, :-1]), 0.0)
    grad_y = jnp.where(pair_y, jnp.abs(diff[:, 1:, :] - diff[:, :-1, :]), 0.0)
    sums = jnp.sum(grad_x, axis=(1, 2)) + jnp.sum(grad_y, axis=(1, 2))
    return sums, jnp.sum(mask, axis=(1, 2))


def gradient_matching_loss(
    pred: jax.Array,
    gt: jax.Array,
    valid: jax.Array | None = None,
    *,
    scales: int = 4,
    reduction: str = "per_image",
    signed: bool = False,
) -> jax.Array:
    """Multi-scale gradient matching of D = pred - gt (MiDaS `GradientLoss`)."""
    _check(pred, gt, valid)
    _check_reduction(reduction)
    if scales < 1:
        raise ConfigError(f"loss.gm_scales must be >= 1, got {scales}")
    mask = valid_mask(gt, valid, signed)
    diff = _masked_difference(pred, gt, mask)
    full_res_counts = jnp.sum(mask, axis=(1, 2))
    per_image = jnp.zeros(pred.shape[:1], diff.dtype)
    pooled = jnp.zeros((), diff.dtype)
    for k in range(scales):
        step = 2**k
        sums, counts = _gradient_sums(diff[:, ::step, ::step], mask[:, ::step, ::step])
        per_image += _normalised(sums, counts)
        pooled += jnp.sum(sums) / jnp.maximum(jnp.sum(counts), 1).astype(diff.dtype)
    if reduction == "per_image":
        return _mean_over_supervised(per_image, full_res_counts)
    return pooled


def laplace_nll_loss(
    pred: jax.Array,
    log_scale: jax.Array,
    gt: jax.Array,
    valid: jax.Array | None = None,
    *,
    reduction: str = "per_image",
    signed: bool = False,
) -> jax.Array:
    """Masked mean of |sg(pred) - gt| exp(-s) + s over valid pixels, s =
    `log_scale` (log of the Laplace scale in pixels); all (B, H, W). No
    gradient reaches `pred` (the module docstring says why)."""
    _check(pred, gt, valid)
    if log_scale.shape != gt.shape:
        raise InputError(f"log_scale shape {log_scale.shape} does not match gt shape {gt.shape}")
    _check_reduction(reduction)
    mask = valid_mask(gt, valid, signed)
    residual = jnp.abs(_masked_difference(jax.lax.stop_gradient(pred), gt, mask))
    # s is zeroed before exp, not after: where's unused branch would still
    # carry 0 * exp(-s) into the gradient, NaN where exp(-s) overflows.
    s = jnp.where(mask, log_scale.astype(residual.dtype), 0.0)
    nll = jnp.where(mask, residual * jnp.exp(-s) + s, 0.0)
    sums = jnp.sum(nll, axis=(1, 2))
    counts = jnp.sum(mask, axis=(1, 2))
    return _reduce(sums, counts, reduction)


def _get(config: Mapping[str, Any] | None, key: str, default: Any) -> Any:
    if config is None:
        return default
    return config.get(key, default)


def total_loss(
    pred: jax.Array,
    gt: jax.Array,
    valid: jax.Array | None = None,
    loss_config: Mapping[str, Any] | None = None,
    *,
    signed: bool = False,
    log_scale: jax.Array | None = None,
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """L1 + gm_weight * GM, configured by `config.loss`; returns (loss, terms).
    `signed` supervises negative gt too (`nbs_jax.model.is_signed`). With the
    confidence head's `log_scale` (B, H, W), + confidence_weight * NLL.

    The terms dict holds `l1`, `gm`, `loss` and `valid_fraction` (the share of
    supervised pixels in the batch) as scalars for logging; with `log_scale`
    also `confidence_nll` and `error_scale`, the mean predicted b = exp(s) over
    valid pixels (pixels), which a calibrated head keeps near `l1`.
    """
    gm_weight = float(_get(loss_config, "gm_weight", 1.0))
    gm_scales = int(_get(loss_config, "gm_scales", 4))
    reduction = str(_get(loss_config, "reduction", "per_image"))
    l1 = l1_loss(pred, gt, valid, reduction=reduction, signed=signed)
    if gm_weight != 0.0:
        gm = gradient_matching_loss(
            pred, gt, valid, scales=gm_scales, reduction=reduction, signed=signed
        )
    else:  # skip the work, keep the log key
        gm = jnp.zeros((), l1.dtype)
    loss = l1 + gm_weight * gm
    mask = valid_mask(gt, valid, signed)
    valid_fraction = jnp.mean(mask.astype(l1.dtype))
    terms = {"l1": l1, "gm": gm, "valid_fraction": valid_fraction}
    if log_scale is not None:
        weight = float(_get(loss_config, "confidence_weight", 1.0))
        if weight < 0:
            raise ConfigError(f"loss.confidence_weight must be >= 0, got {weight}")
        nll = laplace_nll_loss(pred, log_scale, gt, valid, reduction=reduction, signed=signed)
        loss = loss + weight * nll
        scale = jnp.exp(jnp.where(mask, jax.lax.stop_gradient(log_scale), 0.0))
        terms["confidence_nll"] = nll
        terms["error_scale"] = jnp.sum(jnp.where(mask, scale, 0.0)) / jnp.maximum(
            jnp.sum(mask), 1
        ).astype(l1.dtype)
    return loss, {"loss": loss, **terms}
