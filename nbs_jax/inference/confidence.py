"""Left-right consistency: a confidence and an occlusion mask, without retraining.

NBS is trained with view-swapping flips, so mirroring both images and swapping
them makes a valid pair whose left view is the mirrored right image. The
model's disparity of that pair, mirrored back, is the right view's disparity
d_R (right pixel x shows the point of left pixel x + d_R(x)). `mirrored_pass`
runs both passes in one batch.

A left pixel x whose point both cameras see appears at x_r = x - d_L(x) in the
right view, where d_R(x_r) = d_L(x). So the disagreement

    diff(x) = |d_L(x) - d_R(x - d_L(x))|     (d_R sampled linearly along the row)

is 0 for a perfect matcher on visible pixels. Where the point is hidden in the
right view, x_r shows a nearer surface, whose disparity is larger; where
x_r falls outside the right image, the point left the frame (diff = inf). From
the disagreement, with `LRCheck(tau, threshold)`:

    confidence = exp(-diff / tau)      in [0, 1]: 1 at agreement, 1/e at diff = tau
    occlusion  = diff > threshold      (or x_r outside the image, or a non-finite map)

Both are in the pixels the maps are given in (`Predictor` uses the input's
original size). The defaults, tau = threshold = 1 px, flag what the KITTI
benchmark would call an outlier at its tightest threshold.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from nbs_jax.errors import ConfigError, InputError

# (params, left, right) -> disparity, or a pytree of such maps
ApplyFn = Callable[[Any, jax.Array, jax.Array], Any]


@dataclasses.dataclass(frozen=True)
class LRCheck:
    """How disagreement maps to confidence (`tau`, px) and to occlusion (`threshold`, px)."""

    tau: float = 1.0
    threshold: float = 1.0

    def __post_init__(self):
        for name in ("tau", "threshold"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ConfigError(f"left-right check: {name} must be positive, got {value}")


def mirrored_pass(apply_fn: ApplyFn) -> Callable[[Any, jax.Array, jax.Array], tuple]:
    """`apply_fn(params, left, right) -> d_left` -> `fn(params, left, right) ->
    (d_left, d_right)`, the right view's disparity from the mirrored, swapped
    pair, both from one call of `apply_fn` on a batch of twice the size.

    `apply_fn` may return any pytree of (B, H, W) maps, e.g. (disparity,
    log-scale) of a model with the confidence head; then each of the two is
    that pytree, the right view's maps mirrored back."""

    def both(params: Any, left: jax.Array, right: jax.Array) -> tuple[Any, Any]:
        n = left.shape[0]
        flip = lambda x: jnp.flip(x, axis=2)  # (B, H, W, C) or (B, H, W): mirror the width
        out = apply_fn(
            params,
            jnp.concatenate([left, flip(right)], axis=0),
            jnp.concatenate([right, flip(left)], axis=0),
        )
        return jax.tree.map(lambda x: x[:n], out), jax.tree.map(lambda x: flip(x[n:]), out)

    return both


def lr_disagreement(d_left: np.ndarray, d_right: np.ndarray) -> np.ndarray:
    """|d_L(x) - d_R(x - d_L(x))| per left pixel, (..., H, W) float32; inf where
    x - d_L(x) is outside [0, W - 1] or either map is not finite there."""
    d_left = np.asarray(d_left, np.float64)
    d_right = np.asarray(d_right, np.float64)
    if d_left.shape != d_right.shape or d_left.ndim < 2:
        raise InputError(
            f"left and right disparities must be (..., H, W) of one shape, got "
            f"{d_left.shape} and {d_right.shape}"
        )
    w = d_left.shape[-1]
    with np.errstate(invalid="ignore"):
        xr = np.arange(w, dtype=np.float64) - d_left
        inside = np.isfinite(xr) & (xr >= 0) & (xr <= w - 1)
    xr = np.where(inside, xr, 0.0)
    x0 = np.floor(xr).astype(np.int64)
    x1 = np.minimum(x0 + 1, w - 1)
    t = xr - x0
    r0 = np.take_along_axis(d_right, x0, axis=-1)
    r1 = np.take_along_axis(d_right, x1, axis=-1)
    # At t = 0 only r0 counts, even if r1 is not finite (inf * 0 would be NaN).
    with np.errstate(invalid="ignore"):
        sampled = np.where(t > 0, r0 + t * (r1 - r0), r0)
        diff = np.abs(d_left - sampled)
    return np.where(inside & np.isfinite(diff), diff, np.inf).astype(np.float32)


def lr_consistency(
    d_left: np.ndarray, d_right: np.ndarray, check: LRCheck = LRCheck()
) -> tuple[np.ndarray, np.ndarray]:
    """(confidence float32 in [0, 1], occlusion bool) of the left view; see the module doc."""
    diff = lr_disagreement(d_left, d_right)
    confidence = np.exp(-diff / np.float32(check.tau)).astype(np.float32)
    return confidence, diff > check.threshold
