"""NBS: one ViT over both rectified views, a DPT decoder on the left view.

    disparity = W * sigmoid(DPT(encoder(left, right)[left tokens]))

(with `model.decoder.output="signed"`, W * ((1 + a) sigmoid(.) - a), which
reaches down to -a W; see nbs_jax.model.dpt).

There is no cost volume, no 3D convolution and no iterative refinement. A
monocular run passes a zero right image; nothing is special-cased for it.
"""

from __future__ import annotations

from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from nbs_jax.config import ConfigDict
from nbs_jax.errors import ConfigError, InputError
from nbs_jax.model.dpt import DPT, OUTPUTS
from nbs_jax.model.vit import (
    VIT_SIZES,
    AttentionOptions,
    Encoder,
    ViTSize,
    checkpoint_policy,
    default_decoder_layers,
    global_layers,
)

DTYPES = {"float32": jnp.float32, "bfloat16": jnp.bfloat16, "float16": jnp.float16}
DTYPE_ALIASES = {"fp32": "float32", "bf16": "bfloat16", "fp16": "float16"}


def parse_dtype(name: str) -> jnp.dtype:
    name = DTYPE_ALIASES.get(name, name)
    if name not in DTYPES:
        raise ConfigError(
            f"dtype must be one of {sorted(DTYPES)} (or fp32/bf16/fp16), got {name!r}"
        )
    return DTYPES[name]


class NBS(nn.Module):
    """`early_fusion` is a diagnostic baseline, not NBS: the two views are
    concatenated on channels into one 6-channel image, so one patch token sees
    both views and no attention has to route between them. It bounds what the
    decoder, the data and the budget reach once matching is trivial
    (`benchmarks/matching_ladder.py`)."""

    encoder: Encoder
    decoder: DPT
    decoder_layers: tuple[int, ...]
    early_fusion: bool = False

    def __call__(self, left: jax.Array, right: jax.Array) -> jax.Array:
        """left, right: (B, H, W, 3) in [0, 1]. Returns disparity in pixels, (B, H, W) f32."""
        if left.shape != right.shape:
            raise InputError(f"left and right shapes differ: {left.shape} vs {right.shape}")
        if left.ndim != 4 or left.shape[-1] != 3:
            raise InputError(f"expected images of shape (B, H, W, 3), got {left.shape}")
        if self.early_fusion:
            images = jnp.concatenate([left, right], axis=-1)[:, None]
        else:
            images = jnp.stack([left, right], axis=1)
        layers = self.encoder(images, self.decoder_layers)
        prefix = 1 + self.encoder.num_registers
        left_patches = [t[:, 0, prefix:] for t in layers]
        p = self.encoder.patch_size
        grid = (left.shape[1] // p, left.shape[2] // p)
        return self.decoder(left_patches, grid) * left.shape[2]


def vit_size(model_config: ConfigDict) -> ViTSize:
    if model_config.size not in VIT_SIZES:
        raise ConfigError(
            f"model.size must be one of {sorted(VIT_SIZES)}, got {model_config.size!r}"
        )
    size = VIT_SIZES[model_config.size]
    overrides = {k: model_config.get(k, 0) for k in ("width", "depth", "num_heads", "mlp_dim")}
    return ViTSize(**{k: (v or getattr(size, k)) for k, v in overrides.items()})


def decoder_layers(model_config: ConfigDict, depth: int) -> tuple[int, ...]:
    """The encoder layers the DPT reads: `model.decoder.layers`, or the size's default."""
    return tuple(int(i) for i in model_config.decoder.layers) or default_decoder_layers(depth)


def build_encoder(model_config: ConfigDict, **overrides: Any) -> Encoder:
    """The encoder of `model_config`. A scanned one (`model.scan_layers`) ends its
    segments at the decoder's layers, which therefore fix its parameter layout."""
    size = vit_size(model_config)
    if size.width % size.num_heads:
        raise ConfigError(f"width {size.width} is not divisible by num_heads {size.num_heads}")
    kwargs = dict(
        width=size.width,
        depth=size.depth,
        num_heads=size.num_heads,
        mlp_dim=size.mlp_dim,
        patch_size=model_config.patch_size,
        num_registers=model_config.num_registers,
        pos_grid=model_config.pos_grid,
        global_layers=global_layers(model_config.attention_schedule, size.depth),
        view_embedding=model_config.view_embedding,
        attention=model_config.attention,
        block_size=model_config.attention_block_size,
        layerscale_init=model_config.get("layerscale_init", 1e-5),
        remat=model_config.remat,
        # .get: configs saved before these keys existed are unrolled.
        remat_policy=model_config.get("remat_policy", "nothing_saveable"),
        scan_layers=bool(model_config.get("scan_layers", False)),
        dtype=parse_dtype(model_config.dtype),
        options=attention_options(model_config),
        pos_init_std=model_config.init.pos_embed_std,
        view_init_std=model_config.init.view_embed_std,
        pos_init=model_config.init.pos_embed,
    )
    kwargs.update(overrides)
    checkpoint_policy(kwargs["remat_policy"])  # a bad name fails at build, not at trace
    return Encoder(**kwargs)


def attention_options(model_config: ConfigDict, **overrides: Any) -> AttentionOptions:
    rope_values = bool(model_config.get("rope_values", False))
    if rope_values and not model_config.rope:
        raise ConfigError("model.rope_values uses RoPE's tables: set model.rope=true")
    return AttentionOptions(
        mimetic_qk=float(model_config.init.mimetic_qk),
        mimetic_vo=float(model_config.init.mimetic_vo),
        qk_norm=bool(model_config.qk_norm),
        rope=bool(model_config.rope),
        rope_base=float(model_config.rope_base),
        rope_values=rope_values,
        # .get: configs saved before the key existed keep the old backward.
        remat_queries=bool(model_config.get("attention_remat_queries", False)),
        **overrides,
    )


def decoder_output(decoder_config: ConfigDict) -> dict[str, Any]:
    """The DPT's `output` and `negative_range`, checked. Configs saved before
    signed outputs existed lack the keys and get the paper's positive head."""
    output = decoder_config.get("output", "positive")
    a = float(decoder_config.get("negative_range", 0.25))
    if output not in OUTPUTS:
        raise ConfigError(f"model.decoder.output must be one of {OUTPUTS}, got {output!r}")
    if output == "signed" and not a > 0:
        raise ConfigError(f"model.decoder.negative_range must be > 0 for 'signed', got {a}")
    low = -a if output == "signed" else 0.0
    if not low < decoder_config.init_disparity < 1:
        raise ConfigError(
            f"model.decoder.init_disparity must lie in ({low:g}, 1) for output {output!r}, "
            f"got {decoder_config.init_disparity}"
        )
    return {"output": output, "negative_range": a}


def is_signed(config: ConfigDict) -> bool:
    """Whether the model of `config` predicts signed disparity: then losses and
    metrics supervise and score negative ground truth too."""
    return config.model.decoder.get("output", "positive") == "signed"


def build_model(config: ConfigDict, **overrides: Any) -> NBS:
    """The model of `config`. `overrides` replace encoder fields at build time
    (e.g. attention="blocked" or dtype=jnp.bfloat16 for inference)."""
    m = config.model
    dec = m.decoder
    encoder = build_encoder(m, **overrides)
    layers = decoder_layers(m, encoder.depth)
    if len(layers) != 4 or any(not 0 <= i < encoder.depth for i in layers):
        raise ConfigError(
            f"model.decoder.layers must be 4 indices in [0, {encoder.depth}), got {layers}"
        )
    if len(dec.out_channels) != 4:
        raise ConfigError(f"model.decoder.out_channels must have 4 entries, got {dec.out_channels}")
    if int(dec.get("tile_rows", 128)) < 1:
        raise ConfigError(f"model.decoder.tile_rows must be at least 1, got {dec.tile_rows}")
    decoder = DPT(
        features=dec.features,
        out_channels=tuple(dec.out_channels),
        patch_size=m.patch_size,
        init_disparity=dec.init_disparity,
        **decoder_output(dec),
        # .get: configs saved before tiling existed get the default.
        tile_pixels=int(dec.get("tile_pixels", 4_194_304)),
        tile_rows=int(dec.get("tile_rows", 128)),
        remat=bool(dec.get("remat", False)),
        dtype=encoder.dtype,
    )
    return NBS(
        encoder=encoder,
        decoder=decoder,
        decoder_layers=layers,
        early_fusion=bool(m.early_fusion),
    )


def dummy_inputs(
    config: ConfigDict, batch: int = 1, resolution=None
) -> tuple[jax.Array, jax.Array]:
    h, w = resolution or config.resolution
    x = jnp.zeros((batch, h, w, 3), jnp.float32)
    return x, x


def init_params(config: ConfigDict, rng: jax.Array, model: NBS | None = None) -> dict:
    """Initial parameters (unboxed, fp32) at the config's resolution."""
    model = model or build_model(config)
    # Jitted: eager init compiles one small program per initializer and shape.
    init = jax.jit(lambda r: nn.unbox(model.init(r, *dummy_inputs(config))["params"]))
    return init(rng)


def abstract_params(config: ConfigDict, model: NBS | None = None):
    """Parameter shapes/dtypes with their logical axis names, without allocating them."""
    model = model or build_model(config)
    boxed = jax.eval_shape(lambda r: model.init(r, *dummy_inputs(config)), jax.random.key(0))
    return boxed["params"]


def param_logical_axes(config: ConfigDict, model: NBS | None = None):
    """A pytree like the params holding each leaf's logical axes (a PartitionSpec)."""
    return nn.get_partition_spec(abstract_params(config, model))


def count_params(params) -> int:
    return sum(int(x.size) for x in jax.tree.leaves(nn.unbox(params)))
