"""Periodic held-out evaluation during training, with `nbs_jax.eval.metrics`.

The source is `nbs_jax.data.pipeline.build_eval_source` (by default procedural
synthetic pairs at the training resolution, with seeds disjoint from
training). Pairs of another size are resized to the native resolution
(`nbs_jax.data.sizing`) and scored there, against ground truth resampled the
same way. Every process loads its slice of each global batch; the per-image
sums come back replicated and are aggregated with `nbs_jax.eval.metrics.aggregate`
(per-image means, the synthetic benchmark's headline convention).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from jax.sharding import Mesh

from nbs_jax.config import ConfigDict
from nbs_jax.data import sizing
from nbs_jax.data.pipeline import build_eval_source, to_global_batch
from nbs_jax.errors import ConfigError
from nbs_jax.eval.metrics import aggregate, split_batch_sums
from nbs_jax.model import NBS
from nbs_jax.train import partitioning
from nbs_jax.train.step import make_eval_step

EVAL_METRICS = ("epe", "rms", "bad0.5", "bad1", "bad2", "bad4", "d1")


def _native(sample: dict[str, Any], hw: tuple[int, int]) -> dict[str, np.ndarray]:
    """A sample on the native canvas (a no-op when it is already native)."""
    left, right = sample["left"], sample["right"]
    valid = sample["valid"] & np.isfinite(sample["disparity"])
    disparity = np.where(valid, sample["disparity"], 0).astype(np.float32)
    nocc = sample.get("nocc")
    nocc = valid if nocc is None else (nocc & valid)
    if tuple(left.shape[:2]) != tuple(hw):
        plan = sizing.fit_to(left.shape, hw, "resize")
        left, right = sizing.apply_pair(plan, left, right)
        disparity, new_valid = sizing.apply_disparity(plan, disparity, valid)
        nocc = (sizing.apply(plan, nocc.astype(np.uint8) * 255) >= 128) & new_valid
        valid = new_valid
    return {"left": left, "right": right, "disparity": disparity, "valid": valid, "nocc": nocc}


def _empty(hw: tuple[int, int]) -> dict[str, np.ndarray]:
    """Padding for the last batch: no valid pixel, so no image in the metrics."""
    h, w = hw
    zeros = np.zeros((h, w, 3), np.uint8)
    return {
        "left": zeros,
        "right": zeros,
        "disparity": np.zeros((h, w), np.float32),
        "valid": np.zeros((h, w), bool),
        "nocc": np.zeros((h, w), bool),
    }


class Evaluator:
    """`evaluator(params) -> {"eval/all/epe": ..., "eval/noc/bad1": ..., ...}`."""

    def __init__(
        self,
        config: ConfigDict,
        model: NBS,
        mesh: Mesh,
        rules: partitioning.Rules,
        param_shardings: Any,
    ):
        self.source = build_eval_source(config)
        self.hw = tuple(int(v) for v in config.resolution)
        self.batch = int(config.eval.batch_size)
        shards = partitioning.batch_shards(mesh, rules)
        if self.batch < 1 or self.batch % shards:
            raise ConfigError(
                f"eval.batch_size {self.batch} must be a positive multiple of the mesh's "
                f"{shards} batch shards"
            )
        # The slice of each batch this process feeds (shards divide the batch,
        # so the slices do too).
        self.slice, self.slices = partitioning.process_batch_slice(mesh, rules, self.batch)
        self.mesh = mesh
        self.sharding = partitioning.batch_sharding(mesh, rules)
        self.step = make_eval_step(model, mesh, rules, param_shardings)

    def _local_batch(self, first: int) -> dict[str, np.ndarray]:
        per_process = self.batch // self.slices
        start = first + self.slice * per_process
        samples = [
            _native(self.source[i], self.hw) if i < len(self.source) else _empty(self.hw)
            for i in range(start, start + per_process)
        ]
        return {k: np.stack([s[k] for s in samples]) for k in samples[0]}

    def __call__(self, params: Any) -> dict[str, float]:
        records = []
        for b in range(math.ceil(len(self.source) / self.batch)):
            batch = to_global_batch(self._local_batch(b * self.batch), self.mesh, self.sharding)
            records += split_batch_sums(self.step(params, batch))
        out = {}
        for region in ("all", "noc"):
            summary = aggregate([r[region] for r in records])
            if summary is None:
                continue
            for key in EVAL_METRICS:
                out[f"eval/{region}/{key}"] = float(summary["per_image"][key])
        return out
