"""Converters from other frameworks' checkpoints to NBS parameters.

`nbs_jax.convert.dinov2` maps DINOv2 torch checkpoints (official, timm and
Hugging Face layouts) onto the encoder; `nbs_jax.convert.reference` rebuilds
the torch model to check a conversion numerically (needs the `torch` extra).
"""

from nbs_jax.convert.dinov2 import (
    FORMATS,
    Dinov2Source,
    convert_dinov2,
    detect_format,
    encoder_param_shapes,
    inspect_dinov2,
    load_encoder_checkpoint,
    load_torch_state,
    run_dinov2,
    save_encoder_checkpoint,
)

__all__ = [
    "FORMATS",
    "Dinov2Source",
    "convert_dinov2",
    "detect_format",
    "encoder_param_shapes",
    "inspect_dinov2",
    "load_encoder_checkpoint",
    "load_torch_state",
    "run_dinov2",
    "save_encoder_checkpoint",
]
