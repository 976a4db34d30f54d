"""nbs_jax.eval.probes: scaled held-out scenes and the sparsification rows
(the resolution probe on a trained checkpoint runs in tests/test_demo.py)."""

import dataclasses

import numpy as np
import pytest

from nbs_jax.errors import ConfigError
from nbs_jax.eval import probes

SPEC = "3@seed=5,h=64,w=128,min_disp=1,max_disp=16"


@pytest.mark.parametrize("scale, size", [(1.0, (64, 128)), (1.5, (96, 192)), (2.0, (128, 256))])
def test_scaled_source_is_the_same_scenes_at_k_times_the_size(scale, size):
    source = probes.scaled_source(SPEC, scale, patch_size=8)
    assert (source.height, source.width) == size
    assert source.disparity_range == (scale * 1.0, scale * 16.0)
    assert source[0]["left"].shape == (*size, 3)


def test_the_2x_scene_is_the_1x_scene_scaled():
    # Layouts are drawn in units of the image, so the 2x disparity field is the
    # 1x one, twice the size and twice the value (up to the pixel grid).
    big = probes.scaled_source(SPEC, 2.0, patch_size=8)[0]["disparity"]
    small = probes.scaled_source(SPEC, 1.0, patch_size=8)[0]["disparity"]
    assert (np.abs(big[::2, ::2] / 2 - small) < 0.5).mean() > 0.8


def test_scaled_source_rounds_to_whole_patches_and_rejects_bad_scales():
    source = probes.scaled_source(SPEC, 1.3, patch_size=14)
    assert source.height % 14 == 0 and source.width % 14 == 0
    assert source.disparity_range[1] == pytest.approx(16 * source.width / 128)
    with pytest.raises(ConfigError, match="positive"):
        probes.scaled_source(SPEC, 0.0)


@dataclasses.dataclass
class _Result:
    disparity: np.ndarray
    lr_confidence: np.ndarray
    learned_confidence: np.ndarray | None = None
    confidence: np.ndarray | None = None


def _predictor(quality):
    """A stand-in predictor: ground truth plus noise growing with x; the
    confidences rank pixels by `quality` x the true error (1: the oracle's
    order, 0: no information)."""
    rng = np.random.default_rng(0)

    def predict(lefts, rights):
        out = []
        for left in lefts:
            h, w = left.shape[:2]
            error = np.tile(np.linspace(0, 4, w, dtype=np.float32), (h, 1))
            truth = left[..., 0].astype(np.float32)  # the fake "disparity" below
            guess = quality * error + (1 - quality) * rng.random((h, w)) * 4
            conf = np.exp(-guess)
            out.append(_Result(truth + error, conf, conf, conf * conf))
        return out

    return predict


class _Source:
    def __init__(self, n=2):
        rng = np.random.default_rng(1)
        self.samples = []
        for _ in range(n):
            left = rng.uniform(1, 5, (8, 16, 3)).astype(np.float32)
            self.samples.append({"left": left, "right": left, "disparity": left[..., 0]})

    def __len__(self):
        return len(self.samples)

    def __getitem__(self, i):
        return self.samples[i]


def test_sparsification_row_orders_rankings():
    source = _Source()
    samples = [source[i] for i in range(len(source))]
    informed = probes.sparsification_row(
        samples, _predictor(1.0)([s["left"] for s in samples], None)
    )
    assert informed["epe"] == pytest.approx(2.0, abs=1e-5)
    assert informed["oracle"] == pytest.approx(informed["learned"], rel=1e-6)
    assert informed["oracle"] < 0.7 * informed["random"]
    blind = probes.sparsification_row(samples, _predictor(0.0)([s["left"] for s in samples], None))
    assert blind["learned"] == pytest.approx(blind["random"], rel=0.1)


def test_sparsification_row_without_the_head_gives_nan_learned():
    source = _Source(1)
    results = _predictor(1.0)([source[0]["left"]], None)
    results[0].learned_confidence = results[0].confidence = None
    row = probes.sparsification_row([source[0]], results)
    assert np.isnan(row["learned"]) and np.isnan(row["product"]) and np.isfinite(row["lr-check"])


def test_confidence_probe_reports_multiples_of_random(monkeypatch):
    monkeypatch.setattr(probes.SyntheticStereo, "from_spec", staticmethod(lambda spec: _Source()))
    out = probes.confidence_probe(_predictor(1.0), {"a": "spec-a"})
    row = out["a"]
    assert row["data"] == "spec-a" and row["pairs"] == 2
    assert row["learned_vs_random"] == pytest.approx(row["learned"] / row["random"])
    assert row["oracle_vs_random"] < 0.7
