"""Probes of a trained model beyond its own held-out set: other resolutions,
and how well a confidence ranks its errors.

    resolution_probe    the held-out scenes rendered at k x the training size,
                        disparities scaled by k, run at their own size
                        (`resolution="input"`) and brought to the native one
    sparsification_row  per-image sparsification AUC of each ranking in RANKINGS

`nbs demo` writes both into results.json (`resolution`, `confidence`);
`benchmarks/resolution.py` and `benchmarks/confidence.py` print them as tables.
Everything here scores synthetic specs (`nbs_jax.data.synthetic`), whose
ground truth is exact at any size.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np

from nbs_jax.data.synthetic import SyntheticStereo
from nbs_jax.errors import ConfigError

RESOLUTION_SCALES = (1.0, 1.5, 2.0)
# The two ways a checkpoint runs a pair of another size (nbs_jax.inference.predictor).
MODES = ("input", "native")
RANKINGS = ("learned", "lr-check", "product", "oracle", "random")


def scale_label(scale: float) -> str:
    return f"{scale:g}x"


def scaled_source(spec: str, scale: float, patch_size: int = 1) -> SyntheticStereo:
    """The synthetic source of `spec` (no "synthetic:" prefix) rendered at `scale`
    times its size, rounded to whole patches, with its disparity range scaled
    by the width's actual ratio: the same scenes, seen by a camera of k times
    the resolution."""
    source = SyntheticStereo.from_spec(spec)
    if not scale > 0:
        raise ConfigError(f"resolution scale must be positive, got {scale}")
    h, w = (
        max(patch_size, round(n * scale / patch_size) * patch_size)
        for n in (source.height, source.width)
    )
    ratio = w / source.width
    lo, hi = source.disparity_range
    return dataclasses.replace(source, height=h, width=w, min_disp=lo * ratio, max_disp=hi * ratio)


def score(source: Any, predict: Callable[[Mapping[str, Any]], np.ndarray]) -> dict[str, Any]:
    """EPE and bad@X, all and non-occluded pixels, per-image means
    (`nbs_jax.eval.runner.evaluate`)."""
    from nbs_jax.eval.runner import evaluate

    result = evaluate(source, predict, averaging="per_image", progress=False)
    return {region: result[region] for region in ("all", "noc")}


def resolution_probe(
    checkpoint: str,
    spec: str,
    scales: Sequence[float] = RESOLUTION_SCALES,
    *,
    modes: Sequence[str] = MODES,
    extra: Mapping[str, Callable[[float], Callable[[Mapping[str, Any]], np.ndarray]]] = {},
) -> dict[str, Any]:
    """{"data", "scales": {"1x": {mode: score}}, "epe_ratio": {mode: ...}}.

    "input" runs each pair at its own size; "native" resizes it to the
    checkpoint's training size and back (disparity rescaled). `extra` adds rows
    (e.g. SGBM): name -> scale -> predict function. epe_ratio is, per row,
    (EPE at the largest scale / that scale) / (EPE at 1x): 1 when the error
    grows exactly with the pixel size.
    """
    from nbs_jax.inference import Predictor

    if not modes:
        raise ConfigError(f"resolution_probe needs at least one of the modes {MODES}")
    predictors = {
        mode: Predictor.from_checkpoint(checkpoint, resolution="input" if mode == "input" else None)
        for mode in modes
    }
    # The predictors hold the checkpoint's config: no third restore for the patch size.
    patch = int(next(iter(predictors.values())).config.model.patch_size)
    table: dict[str, dict[str, Any]] = {}
    for scale in scales:
        source = scaled_source(spec, scale, patch)
        row = {"size": [source.height, source.width], "max_disp": source.disparity_range[1]}
        for mode, predictor in predictors.items():
            row[mode] = score(source, lambda s, p=predictor: p(s["left"], s["right"]).disparity)
        for name, make in extra.items():
            row[name] = score(source, make(scale))
        table[scale_label(scale)] = row
    first, last = scale_label(scales[0]), scale_label(scales[-1])
    rows = [*modes, *extra]
    ratio = {
        name: table[last][name]["all"]["epe"]
        / (scales[-1] / scales[0])
        / table[first][name]["all"]["epe"]
        for name in rows
    }
    return {"data": spec, "scales": table, "epe_ratio": ratio}


def sparsification_row(samples: Sequence[Mapping[str, Any]], results: Sequence[Any]) -> dict:
    """EPE and the per-image mean AUC of each ranking in RANKINGS, for
    `Predictor(lr_check=...)` results (NaN for the learned and product rankings
    of a model without the confidence head)."""
    from nbs_jax.eval import metrics

    aucs: dict[str, list[float]] = {k: [] for k in RANKINGS}
    epe = []
    for sample, result in zip(samples, results, strict=True):
        region = metrics.valid_gt(sample["disparity"], sample.get("valid"))
        error = np.abs(result.disparity - sample["disparity"])[region]
        epe.append(error.mean())
        lr = metrics.sparsification(error, result.lr_confidence[region])
        aucs["lr-check"].append(lr["auc"])
        aucs["oracle"].append(lr["oracle_auc"])
        aucs["random"].append(lr["random_auc"])
        has_head = result.learned_confidence is not None
        for name, conf in (("learned", result.learned_confidence), ("product", result.confidence)):
            auc = metrics.sparsification(error, conf[region])["auc"] if has_head else np.nan
            aucs[name].append(auc)
    return {"epe": float(np.mean(epe)), **{k: float(np.mean(v)) for k, v in aucs.items()}}


def confidence_probe(predictor: Any, sets: Mapping[str, str]) -> dict[str, Any]:
    """{set name: sparsification_row} over each synthetic spec of `sets`, with
    a `Predictor(lr_check=...)`; each row also holds its AUCs as multiples of
    the random ranking's (`*_vs_random`)."""
    out = {}
    for name, spec in sets.items():
        source = SyntheticStereo.from_spec(spec)
        samples = [source[i] for i in range(len(source))]
        results = predictor([s["left"] for s in samples], [s["right"] for s in samples])
        row = sparsification_row(samples, results)
        for key in ("learned", "lr-check", "product", "oracle"):
            row[f"{key}_vs_random"] = row[key] / row["random"]
        out[name] = {"data": spec, "pairs": len(samples), **row}
    return out
