"""Optimizers: our Muon transform, parameter groups by path, and the training optimizer."""

from nbs_jax.optim.labels import ADAMW, MUON, decay_mask, matrix_specs, param_labels
from nbs_jax.optim.muon import MatrixSpec, muon, newton_schulz, orthogonalize, scale_by_muon
from nbs_jax.optim.optimizer import build_optimizer, opt_state_logical_axes, warmup_cosine

__all__ = [
    "ADAMW",
    "MUON",
    "MatrixSpec",
    "build_optimizer",
    "decay_mask",
    "matrix_specs",
    "muon",
    "newton_schulz",
    "opt_state_logical_axes",
    "orthogonalize",
    "param_labels",
    "scale_by_muon",
    "warmup_cosine",
]
