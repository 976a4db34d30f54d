"""Inference: the batched `Predictor`, depth and point clouds, and `jax.export` bundles.

`Predictor` and `Prediction` load lazily, so that importing the standalone
loader `nbs_jax.inference.bundle_runner` pulls in neither the model nor the data code.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from nbs_jax.inference.predictor import Prediction, Predictor

__all__ = ["Prediction", "Predictor"]


def __getattr__(name: str) -> Any:
    if name in __all__:
        from nbs_jax.inference import predictor

        return getattr(predictor, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
