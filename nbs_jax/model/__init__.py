"""The network: a ViT over both rectified views and a DPT decoder on the left one.

    nbs.py               `NBS`, `build_model`, parameter init and shapes
    config.py            `ModelConfig`, the typed `config.model` every module reads
    vit.py               the encoder: patch embedding, blocks, local/global scopes
    attention.py         multi-head attention and its view folding (local vs joint)
    from_scratch.py      options for models without pretraining (mimetic init, RoPE)
    dpt.py               the DPT decoder, its disparity and log-scale heads
    pos_embed.py         resampling the learned positional grid to a token grid
    scan.py              the scanned layer layout and conversion between layouts
    sequence_parallel.py attention over token shards (`mesh.sequence > 1`)

The attention kernels themselves (pure functions of q, k, v) are in
`nbs_jax.ops.attention`.
"""

from nbs_jax.model.nbs import (
    NBS,
    abstract_params,
    build_encoder,
    build_model,
    count_params,
    dummy_inputs,
    has_confidence,
    init_params,
    is_signed,
    param_logical_axes,
)

__all__ = [
    "NBS",
    "abstract_params",
    "build_encoder",
    "build_model",
    "count_params",
    "dummy_inputs",
    "has_confidence",
    "init_params",
    "is_signed",
    "param_logical_axes",
]
