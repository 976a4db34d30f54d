"""Figures: per-pixel error maps, the demo's side-by-side pair figures and its
loss curve.

`error_map` colours |prediction - ground truth| on a fixed scale
(0..`ERROR_RANGE` px); `write_pair_figures` draws held-out pairs with the
model's and SGBM's disparities and errors; `write_loss_curve` plots a run's
`metrics.jsonl` beside the baselines' EPE.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np

FIGURE_PAIRS = 4  # held-out pairs drawn as *_color.png
FIGURE_TILE_WIDTH = 384  # tiles are upscaled (nearest neighbour) to at least this width
ERROR_RANGE = 4.0  # px: the error maps' colour scale runs from 0 to this (and above)


def _label(image: np.ndarray, text: str) -> np.ndarray:
    """`image` (RGB uint8) with a caption strip on top."""
    scale = image.shape[1] / 256  # the text grows with the tile
    height = int(round(14 * max(scale, 1.0)))
    strip = np.full((height, image.shape[1], 3), 255, np.uint8)
    font = 0.35 * max(scale, 1.0)
    cv2.putText(strip, text, (2, height - 3), cv2.FONT_HERSHEY_SIMPLEX, font, (0, 0, 0), 1,
                cv2.LINE_AA)  # fmt: skip
    return np.concatenate([strip, image], axis=0)


def error_map(prediction: np.ndarray, gt: np.ndarray, limit: float = ERROR_RANGE) -> np.ndarray:
    """|prediction - gt| as inferno RGB uint8 over [0, limit] px (black = exact,
    yellow = limit or more; non-finite predictions are yellow too)."""
    err = np.abs(prediction.astype(np.float64) - gt)
    scaled = np.where(np.isfinite(err), np.clip(err / limit, 0.0, 1.0), 1.0)
    gray = np.round(scaled * 255).astype(np.uint8)
    return cv2.cvtColor(cv2.applyColorMap(gray, cv2.COLORMAP_INFERNO), cv2.COLOR_BGR2RGB)


def write_pair_figures(
    source: Sequence[Mapping[str, Any]],
    predictors: Mapping[str, Callable[[Mapping[str, Any]], np.ndarray]],
    out_dir: Path,
    count: int = FIGURE_PAIRS,
) -> list[Path]:
    """`pairNN_color.png` for the first `count` samples of `source` (held-out
    pairs with ground truth): left view, ground truth, model, the model's
    error, SGBM, SGBM's error (`predictors` holds "model" and "sgbm").
    Disparities share one colour scale (turbo over the ground truth's robust
    range; near is red), errors another (inferno over 0..ERROR_RANGE px). The
    64x128 tiles are upscaled by an integer factor with nearest-neighbour
    sampling, so each pixel stays a visible block."""
    from nbs_jax.inference.predictor import COLOR_PERCENTILES, colorize

    paths = []
    for i in range(min(count, len(source))):
        sample = source[i]
        gt = sample["disparity"]
        maps = {"ground truth": gt}
        maps.update({name: predictors[name](sample) for name in ("model", "sgbm")})
        # One colorize call over the side-by-side maps, clipped to the ground
        # truth's robust range (which the clipped ground truth spans), gives
        # them one scale.
        lo, hi = np.percentile(gt, COLOR_PERCENTILES)
        stacked = np.concatenate([np.clip(m, lo, hi) for m in maps.values()], axis=1)
        coloured = colorize(stacked, np.isfinite(stacked), percentiles=(0.0, 100.0))
        w = gt.shape[1]
        tiles = {"left view": sample["left"]}
        for k, name in enumerate(maps):
            tiles[name] = coloured[:, k * w : (k + 1) * w]
            if name != "ground truth":
                tiles[f"{name} |error| 0-{ERROR_RANGE:g} px"] = error_map(maps[name], gt)
        factor = max(1, -(-FIGURE_TILE_WIDTH // w))  # ceil
        row = [
            _label(cv2.resize(t, None, fx=factor, fy=factor, interpolation=cv2.INTER_NEAREST), n)
            for n, t in tiles.items()
        ]
        gap = np.full((row[0].shape[0], 4, 3), 255, np.uint8)
        figure = np.concatenate([x for tile in row for x in (tile, gap)][:-1], axis=1)
        path = out_dir / f"pair{i:02d}_color.png"
        cv2.imwrite(str(path), cv2.cvtColor(figure, cv2.COLOR_RGB2BGR))
        paths.append(path)
    return paths


def write_loss_curve(workdir: Path, rows: Mapping[str, Any], path: Path) -> Path:
    """Training loss (and its L1 / gradient-matching terms) per logged step, and
    the held-out EPE of the periodic evaluations beside the baselines'."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from nbs_jax.train.writers import read_jsonl

    records = read_jsonl(workdir / "metrics.jsonl")
    train = [r for r in records if "loss" in r]
    evals = [r for r in records if "eval/all/epe" in r]
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6), constrained_layout=True)
    ax = axes[0]
    for key in ("loss", "l1", "gm"):
        points = [(r["step"], r[key]) for r in train if key in r]
        if points:
            ax.plot(*zip(*points, strict=True), label=key)
    ax.set(xlabel="step", ylabel="training loss", title="training loss (mean per log interval)")
    ax.legend()
    ax = axes[1]
    if evals:
        ax.plot([r["step"] for r in evals], [r["eval/all/epe"] for r in evals], "o-", label="model")
    for name, style in (("constant", "--"), ("sgbm", ":")):
        epe = rows.get(name, {}).get("all", {}).get("epe")
        if epe is not None and math.isfinite(epe):
            ax.axhline(epe, linestyle=style, color="gray", label=name)
    final = rows.get("model", {}).get("all", {}).get("epe")
    if final is not None and train:
        ax.plot([train[-1]["step"]], [final], "k*", markersize=10, label="model (final)")
    ax.set(xlabel="step", ylabel="EPE (px)", title="held-out EPE, all pixels")
    ax.legend()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
