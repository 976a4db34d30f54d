"""The learned confidence: the confidence head's error scale as a value in [0, 1].

A model with `model.decoder.confidence` predicts, per pixel, s = log b where
b (pixels) is the Laplace scale of its disparity error, i.e. the error it
expects: E|d - gt| = b under that Laplacian (`nbs_jax.losses`). For users
b is mapped to

    confidence = exp(-b / tau)      in [0, 1]: 1/e where b = tau (1 px)

the form and scale of the left-right check's exp(-diff / tau)
(`nbs_jax.inference.confidence`), so that both read as an error estimate in
pixels seen through one map. It is monotone in s, so it ranks pixels as s
does (a sparsification AUC is the same for either); `Prediction.error_scale`
keeps b itself. Where b is not finite (a "pad"-mode crop) the confidence is 0.

With both available (`--lr-check` on a model with the head) the predictor's
`confidence` is their product, exp(-(b + diff) / tau): a pixel is trusted
only if the head expects a small error and the two views agree, and the
product is the confidence of the two error estimates added. Each factor is
kept beside it (`learned_confidence`, `lr_confidence`).
"""

from __future__ import annotations

import numpy as np

TAU = 1.0  # px, as the left-right check's default


def learned_confidence(error_scale: np.ndarray, tau: float = TAU) -> np.ndarray:
    """exp(-b / tau), float32 in [0, 1]; 0 where b is not finite."""
    b = np.asarray(error_scale, np.float32)
    with np.errstate(invalid="ignore"):
        confidence = np.exp(-b / np.float32(tau))
    return np.where(np.isfinite(b), confidence, 0.0).astype(np.float32)


def combine(*confidences: np.ndarray | None) -> np.ndarray | None:
    """The product of the given confidence maps (None ones left out); None if none."""
    given = [np.asarray(c, np.float32) for c in confidences if c is not None]
    if not given:
        return None
    out = given[0]
    for c in given[1:]:
        out = out * c
    return out.astype(np.float32)
