"""Stereo, depth and monocular-depth metrics (numpy for evaluation, jax for training).

Every metric is computed from per-image *sums* (pixel counts, error sums, bad
pixel counts), so that one record per image gives both aggregations:

- per image: the metric of each image, then the mean over images;
- pooled: the sums added over all images, then one metric.

Which one a benchmark reports (`HEADLINE_AVERAGING`, checked against the
official evaluators):

- KITTI 2015: pooled. The devkit adds outlier and pixel counts over all images
  before dividing (`errors_disp_noc_0[j] += ...`).
- KITTI 2012: per image. The devkit normalises each image, then `statMean`.
  (Both devkits first fill missing predictions by background interpolation;
  here missing predictions follow `nonfinite=` below instead.)
- ETH3D: per image. `ETH3DTwoViewEvaluation` scores one image at a time and
  the leaderboard averages the images.
- Middlebury: per image (the official v3 table weights a few images by 0.5;
  the unweighted mean is reported here).
- SimpleProc / XYZ-IBD / synthetic / folder: the paper does not say; per image,
  like ETH3D and Middlebury. Both aggregations are always in the JSON.

Pixels. "all" = valid ground truth: the dataset's `valid` mask AND gt finite
AND gt > 0. "noc" = all AND the non-occluded mask, where the dataset has one.
With `signed=True` (scoring a `model.decoder.output="signed"` model) the
sign test is dropped, so negative ground truth is scored too.

Disparity metrics, on err = |pred - gt| in pixels: EPE = mean err, RMS =
sqrt(mean err^2), bad@X = % of pixels with err > X for X in 0.5, 1, 2, 4,
D1 = % with err > 3 AND err > 0.05 * |gt| (KITTI's definition; the absolute
value only matters for negative gt).

Non-finite predictions (`nonfinite=`):
- "error" (default): a non-finite prediction is an infinite error. It is bad
  at every threshold, counts for D1, and makes EPE/RMS infinite; nothing is
  silently dropped.
- "drop": the ETH3D evaluator's convention. Predictions that are non-finite or
  outside [-W, W] count as "not estimated", metrics use the estimated pixels
  only, and `coverage` (% of the region estimated) says how many that was.
`coverage` and `nonfinite` (a pixel count) are reported in both modes.

Depth: Z = f * B / (d + doffs), inf where d + doffs <= 0. AbsRel = mean
|Z_pred - Z_gt| / Z_gt, delta_k = share of pixels with max(Z_pred/Z_gt,
Z_gt/Z_pred) < 1.25^k, as fractions (the paper's tables). A prediction that
is not a finite positive depth is an error (AbsRel inf, fails every delta) or
dropped, as above.

Monocular (the paper's "Emergent Monocular Depth"): the predicted disparity
is converted to depth with the calibration, then aligned to the gt depth by a
closed-form least-squares scale and shift over the valid pixels (excluding
non-finite predicted depth from the fit), and AbsRel / delta are computed on
the aligned depth.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from nbs_jax.errors import ConfigError, InputError

THRESHOLDS = (0.5, 1.0, 2.0, 4.0)
D1_ABS, D1_REL = 3.0, 0.05
BAD_KEYS = tuple(f"bad{t:g}" for t in THRESHOLDS)  # bad0.5, bad1, bad2, bad4
STEREO_METRICS = ("epe", "rms", *BAD_KEYS, "d1")
DELTA_POWERS = (1, 2, 3)
DEPTH_METRICS = ("absrel", "delta1", "delta2", "delta3")
NONFINITE_MODES = ("error", "drop")
AVERAGINGS = ("per_image", "pooled")

HEADLINE_AVERAGING = {
    "kitti2015": "pooled",
    "kitti2012": "per_image",
    "eth3d": "per_image",
    "middlebury": "per_image",
}

Sums = dict[str, float]


def headline_averaging(dataset_kind: str) -> str:
    """The aggregation a benchmark's official evaluator reports (default per image)."""
    return HEADLINE_AVERAGING.get(dataset_kind.lower(), "per_image")


def _check_mode(nonfinite: str) -> None:
    if nonfinite not in NONFINITE_MODES:
        raise ConfigError(f"nonfinite must be one of {NONFINITE_MODES}, got {nonfinite!r}")


def _check_shapes(pred: np.ndarray, gt: np.ndarray, *masks: np.ndarray | None) -> None:
    if pred.shape != gt.shape:
        raise InputError(f"prediction shape {pred.shape} does not match ground truth {gt.shape}")
    for m in masks:
        if m is not None and m.shape != gt.shape:
            raise InputError(f"mask shape {m.shape} does not match ground truth {gt.shape}")


def valid_gt(
    gt: np.ndarray, valid: np.ndarray | None = None, *, signed: bool = False
) -> np.ndarray:
    """Pixels with ground truth: finite, > 0 (any sign if `signed`), inside the
    dataset's valid mask."""
    with np.errstate(invalid="ignore"):
        mask = np.isfinite(gt) if signed else np.isfinite(gt) & (gt > 0)
    if valid is not None:
        mask &= np.asarray(valid, bool)
    return mask


def region_masks(
    gt: np.ndarray,
    valid: np.ndarray | None = None,
    nocc: np.ndarray | None = None,
    *,
    signed: bool = False,
) -> dict[str, np.ndarray | None]:
    """{"all": valid gt, "noc": valid gt & non-occluded, or None without a mask}."""
    everything = valid_gt(gt, valid, signed=signed)
    return {"all": everything, "noc": None if nocc is None else everything & np.asarray(nocc, bool)}


# ---------------------------------------------------------------------------
# Disparity metrics.


def disparity_sums(
    pred: np.ndarray, gt: np.ndarray, region: np.ndarray, *, nonfinite: str = "error"
) -> Sums:
    """Poolable sums of one image's disparity errors over `region` (a bool mask).

    `region` should already exclude invalid gt (see `region_masks`).
    """
    _check_mode(nonfinite)
    pred = np.asarray(pred, np.float64)
    gt = np.asarray(gt, np.float64)
    _check_shapes(pred, gt, region)
    p, g = pred[region], gt[region]
    estimated = np.isfinite(p)
    if nonfinite == "drop":  # ETH3DTwoViewEvaluation also rejects |d| > image width
        estimated &= np.abs(np.where(estimated, p, 0.0)) <= pred.shape[-1]
    err = np.where(estimated, np.abs(np.where(estimated, p, 0.0) - g), np.inf)
    if nonfinite == "drop":
        err, g = err[estimated], g[estimated]
    sums = {
        "pixels": float(region.sum()),
        "estimated": float(estimated.sum()),
        "nonfinite": float((~np.isfinite(p)).sum()),
        "count": float(err.size),
        "abs_err": float(err.sum()),
        "sq_err": float(np.square(err).sum()),
        "d1": float(((err > D1_ABS) & (err > D1_REL * np.abs(g))).sum()),
    }
    for key, t in zip(BAD_KEYS, THRESHOLDS, strict=True):
        sums[key] = float((err > t).sum())
    return sums


def stereo_sums(
    pred: np.ndarray,
    gt: np.ndarray,
    valid: np.ndarray | None = None,
    nocc: np.ndarray | None = None,
    *,
    nonfinite: str = "error",
    signed: bool = False,
) -> dict[str, Sums | None]:
    """{"all": sums, "noc": sums or None} for one image."""
    regions = region_masks(np.asarray(gt), valid, nocc, signed=signed)
    return {
        name: None if region is None else disparity_sums(pred, gt, region, nonfinite=nonfinite)
        for name, region in regions.items()
    }


# ---------------------------------------------------------------------------
# Depth metrics.


def disparity_to_depth(
    disparity: np.ndarray, focal: float, baseline: float, doffs: float = 0.0
) -> np.ndarray:
    """Z = f * B / (d + doffs) in the baseline's unit; inf where d + doffs <= 0."""
    d = np.asarray(disparity, np.float64) + float(doffs)
    with np.errstate(divide="ignore", invalid="ignore"):
        depth = float(focal) * float(baseline) / d
    return np.where(np.isfinite(d) & (d > 0), depth, np.inf)


def depth_sums(
    pred_depth: np.ndarray, gt_depth: np.ndarray, region: np.ndarray, *, nonfinite: str = "error"
) -> Sums:
    """Poolable sums of one image's depth errors over `region` (gt depth > 0 there)."""
    _check_mode(nonfinite)
    pred_depth = np.asarray(pred_depth, np.float64)
    gt_depth = np.asarray(gt_depth, np.float64)
    _check_shapes(pred_depth, gt_depth, region)
    region = region & np.isfinite(gt_depth) & (gt_depth > 0)
    p, g = pred_depth[region], gt_depth[region]
    finite = np.isfinite(p)
    if nonfinite == "drop":
        p, g = p[finite], g[finite]
    ok = np.isfinite(p)
    abs_rel = np.full(p.shape, np.inf)
    abs_rel[ok] = np.abs(p[ok] - g[ok]) / g[ok]
    ratio = np.full(p.shape, np.inf)  # a non-positive depth fails every delta threshold
    ok &= p > 0
    ratio[ok] = np.maximum(p[ok] / g[ok], g[ok] / p[ok])
    sums = {
        "pixels": float(region.sum()),
        "estimated": float(finite.sum()),
        "nonfinite": float((~finite).sum()),
        "count": float(p.size),
        "abs_rel": float(abs_rel.sum()),
    }
    for k in DELTA_POWERS:
        sums[f"delta{k}"] = float((ratio < 1.25**k).sum())
    return sums


def fit_scale_shift(pred: np.ndarray, target: np.ndarray, mask: np.ndarray) -> tuple[float, float]:
    """argmin_{s,t} sum_mask (s * pred + t - target)^2, in closed form.

    Non-finite predictions are left out of the fit. With fewer than two
    distinct predicted values the scale is undetermined; then s = 0 and t is
    the target mean (the best constant).
    """
    mask = mask & np.isfinite(pred) & np.isfinite(target)
    x = np.asarray(pred, np.float64)[mask]
    y = np.asarray(target, np.float64)[mask]
    if x.size == 0:
        return 0.0, 0.0
    x_mean, y_mean = x.mean(), y.mean()
    var = np.square(x - x_mean).sum()
    if not var > 0:
        return 0.0, float(y_mean)
    scale = float(((x - x_mean) * (y - y_mean)).sum() / var)
    return scale, float(y_mean - scale * x_mean)


def _calibration(calib: Mapping[str, Any]) -> tuple[float, float, float]:
    try:
        focal, baseline = float(calib["fx"]), float(calib["baseline"])
    except (KeyError, TypeError, ValueError) as e:
        raise InputError(f"calibration needs numeric 'fx' and 'baseline', got {dict(calib)}") from e
    if not (focal > 0 and baseline > 0):
        raise InputError(f"calibration needs fx > 0 and baseline > 0, got {focal}, {baseline}")
    return focal, baseline, float(calib.get("doffs", 0.0) or 0.0)


def stereo_depth_sums(
    pred_disparity: np.ndarray,
    gt_disparity: np.ndarray,
    region: np.ndarray,
    calib: Mapping[str, Any],
    *,
    nonfinite: str = "error",
) -> Sums:
    """Depth metrics of a stereo prediction: both disparities converted with `calib`."""
    focal, baseline, doffs = _calibration(calib)
    pred = disparity_to_depth(pred_disparity, focal, baseline, doffs)
    gt = disparity_to_depth(gt_disparity, focal, baseline, doffs)
    return depth_sums(pred, gt, region, nonfinite=nonfinite)


def mono_depth_sums(
    pred_disparity: np.ndarray,
    gt_disparity: np.ndarray,
    region: np.ndarray,
    calib: Mapping[str, Any],
    *,
    nonfinite: str = "error",
) -> tuple[Sums, tuple[float, float]]:
    """Paper's mono protocol: disparity -> depth, LSQ scale/shift to gt depth, metrics.

    Returns the sums and the fitted (scale, shift).
    """
    focal, baseline, doffs = _calibration(calib)
    pred = disparity_to_depth(pred_disparity, focal, baseline, doffs)
    gt = disparity_to_depth(gt_disparity, focal, baseline, doffs)
    region = region & np.isfinite(gt)
    scale, shift = fit_scale_shift(pred, gt, region)
    finite = np.isfinite(pred)
    aligned = np.full(pred.shape, np.inf)
    aligned[finite] = scale * pred[finite] + shift
    return depth_sums(aligned, gt, region, nonfinite=nonfinite), (scale, shift)


# ---------------------------------------------------------------------------
# From sums to metrics, and aggregation over images.


def metrics_from_sums(sums: Mapping[str, float]) -> dict[str, float] | None:
    """Disparity or depth metrics (by the keys present); None for an empty region."""
    pixels = float(sums["pixels"])
    count = float(sums["count"])
    if pixels <= 0:
        return None
    out: dict[str, float] = {}
    # With nothing estimated ("drop" mode) report the worst result, as ETH3D does.
    if "abs_err" in sums:
        if count > 0:
            out["epe"] = sums["abs_err"] / count
            out["rms"] = float(np.sqrt(sums["sq_err"] / count))
            for key in (*BAD_KEYS, "d1"):
                out[key] = 100.0 * sums[key] / count
        else:
            out.update(epe=np.inf, rms=np.inf, **dict.fromkeys((*BAD_KEYS, "d1"), 100.0))
    elif count > 0:
        out["absrel"] = sums["abs_rel"] / count
        for k in DELTA_POWERS:
            out[f"delta{k}"] = sums[f"delta{k}"] / count
    else:
        out.update(absrel=np.inf, **{f"delta{k}": 0.0 for k in DELTA_POWERS})
    out["coverage"] = 100.0 * sums["estimated"] / pixels
    out["nonfinite"] = float(sums["nonfinite"])
    out["pixels"] = pixels
    return out


def add_sums(items: Iterable[Mapping[str, float]]) -> Sums | None:
    total: Sums | None = None
    for s in items:
        if total is None:
            total = {k: float(v) for k, v in s.items()}
        else:
            for k, v in s.items():
                total[k] += float(v)
    return total


def aggregate(per_image_sums: Sequence[Mapping[str, float] | None]) -> dict[str, Any] | None:
    """{"per_image": mean of per-image metrics, "pooled": metric of summed sums, "images"}.

    Images whose region is missing (None) or empty are left out of both.
    """
    present = [s for s in per_image_sums if s is not None and float(s["pixels"]) > 0]
    if not present:
        return None
    per_image = [metrics_from_sums(s) for s in present]
    keys = [k for k in per_image[0] if k not in ("pixels", "nonfinite")]
    mean = {k: float(np.mean([m[k] for m in per_image])) for k in keys}
    mean["nonfinite"] = float(sum(m["nonfinite"] for m in per_image))
    mean["pixels"] = float(sum(m["pixels"] for m in per_image))
    return {
        "per_image": mean,
        "pooled": metrics_from_sums(add_sums(present)),
        "images": len(present),
    }


# ---------------------------------------------------------------------------
# Batched jax version for periodic evaluation inside training.


def batch_metrics_jax(
    pred: jax.Array,
    gt: jax.Array,
    valid: jax.Array | None = None,
    nocc: jax.Array | None = None,
    *,
    signed: bool = False,
) -> dict[str, dict[str, jax.Array]]:
    """Jit-able per-image disparity sums for a batch (B, H, W), "error" convention.

    Returns {"all": sums, "noc": sums} with each sum of shape (B,) (float32;
    "noc" equals "all" without an occlusion mask). Feed `split_batch_sums` of
    many batches to `aggregate` for per-image and pooled metrics.
    """
    gt = gt.astype(jnp.float32)
    pred = pred.astype(jnp.float32)
    everything = jnp.isfinite(gt) if signed else jnp.isfinite(gt) & (gt > 0)
    if valid is not None:
        everything &= valid.astype(bool)
    regions = {"all": everything}
    regions["noc"] = everything if nocc is None else everything & nocc.astype(bool)
    safe_gt = jnp.where(everything, gt, 0.0)
    finite = jnp.isfinite(pred)
    err = jnp.where(finite, jnp.abs(jnp.where(finite, pred, 0.0) - safe_gt), jnp.inf)
    out = {}
    for name, region in regions.items():
        count = jnp.sum(region, axis=(1, 2)).astype(jnp.float32)

        def total(x, region=region):
            return jnp.sum(jnp.where(region, x, 0.0), axis=(1, 2))

        sums = {
            "pixels": count,
            "estimated": total(finite.astype(jnp.float32)),
            "nonfinite": total((~finite).astype(jnp.float32)),
            "count": count,
            "abs_err": total(err),
            "sq_err": total(jnp.square(err)),
            "d1": total(((err > D1_ABS) & (err > D1_REL * jnp.abs(safe_gt))).astype(jnp.float32)),
        }
        for key, t in zip(BAD_KEYS, THRESHOLDS, strict=True):
            sums[key] = total((err > t).astype(jnp.float32))
        out[name] = sums
    return out


def split_batch_sums(batch_sums: Mapping[str, Mapping[str, Any]]) -> list[dict[str, Sums]]:
    """Per-image {"all": sums, "noc": sums} records from `batch_metrics_jax` output."""
    host = jax.device_get(batch_sums)
    size = np.shape(host["all"]["count"])[0]
    return [
        {r: {k: float(v[i]) for k, v in sums.items()} for r, sums in host.items()}
        for i in range(size)
    ]


# ---------------------------------------------------------------------------
# Sparsification: how well a confidence ranks the errors.
#
# Remove the pixels in order of increasing confidence, 1/steps of them at a
# time, and track the EPE of those that remain: curve[k] is the EPE after
# removing the floor(k * n / steps) least confident pixels, k = 0 .. steps-1.
# AUC = mean(curve), the area under the curve over the removed fraction in
# [0, 1). The oracle ranks by the error itself (the lowest curve any ranking
# can reach at every step); a random ranking's curve is flat at the EPE, in
# expectation. Ties in the confidence are broken at random (seeded), so that
# a saturated confidence does not inherit the pixels' memory order.

SPARSIFICATION_STEPS = 20


def sparsification_curve(
    error: np.ndarray, order: np.ndarray, steps: int = SPARSIFICATION_STEPS
) -> np.ndarray:
    """EPE of the pixels left after removing the first floor(k n / steps) pixels
    of `order` (indices into the flat `error`), for k = 0 .. steps-1."""
    ranked = np.asarray(error, np.float64).reshape(-1)[order]
    n = ranked.size
    if n == 0:
        raise InputError("sparsification needs at least one pixel")
    # tail[m] = sum of ranked[m:], so the EPE after removing m pixels is tail[m] / (n - m).
    tail = np.concatenate([np.cumsum(ranked[::-1])[::-1], [0.0]])
    removed = (np.arange(steps) * n) // steps
    return tail[removed] / (n - removed)


def sparsification(
    error: np.ndarray,
    confidence: np.ndarray,
    *,
    steps: int = SPARSIFICATION_STEPS,
    seed: int = 0,
) -> dict[str, Any]:
    """Sparsification curves and AUCs of one image's errors (1-D, the scored
    region's pixels) ranked by `confidence` (same shape; higher = more
    trusted), by the oracle and at random: {"auc", "oracle_auc", "random_auc",
    "curve", "oracle_curve", "random_curve"}."""
    error = np.asarray(error, np.float64).reshape(-1)
    confidence = np.asarray(confidence, np.float64).reshape(-1)
    if error.shape != confidence.shape:
        raise InputError(f"{confidence.size} confidences for {error.size} errors")
    if steps < 1:
        raise ConfigError(f"sparsification needs at least one step, got {steps}")
    rng = np.random.default_rng(seed)
    tie_break = rng.permutation(error.size)
    confidence = np.where(np.isnan(confidence), -np.inf, confidence)  # NaN: removed first
    rankings = {
        "": np.lexsort((tie_break, confidence)),  # least confident first
        "oracle_": np.argsort(-error, kind="stable"),  # largest error first
        "random_": rng.permutation(error.size),
    }
    out: dict[str, Any] = {}
    for name, order in rankings.items():
        curve = sparsification_curve(error, order, steps)
        out[f"{name}auc"] = float(curve.mean())
        out[f"{name}curve"] = [float(c) for c in curve]
    return out
