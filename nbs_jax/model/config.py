"""`ModelConfig`: the typed, checked form of a config's `model` section.

`ModelConfig.from_config(config.model)` is built once, checks every value,
and is passed whole to the encoder, its blocks and the attention, so that no
module reads the `ConfigDict` or repeats a field list. It is a frozen
dataclass, hence hashable, as Flax module attributes must be. Keyword
overrides replace fields after the config is read (`attention="blocked"`,
`dtype=jnp.bfloat16` for inference).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp

from nbs_jax.config import ConfigDict
from nbs_jax.errors import ConfigError


@dataclass(frozen=True)
class ViTSize:
    width: int
    depth: int
    num_heads: int
    mlp_dim: int


# DINOv2 sizes (g needs SwiGLU, which we do not implement) plus small sizes for CPU.
VIT_SIZES: dict[str, ViTSize] = {
    "test": ViTSize(32, 4, 2, 64),
    "tiny": ViTSize(192, 12, 3, 768),
    "S": ViTSize(384, 12, 6, 1536),
    "B": ViTSize(768, 12, 12, 3072),
    "L": ViTSize(1024, 24, 16, 4096),
}

# DINOv2/Depth-Anything's intermediate layers for the DPT decoder.
_DECODER_LAYERS = {24: (4, 11, 17, 23), 12: (2, 5, 8, 11)}

SCHEDULES = ("nbs", "da3", "all_local", "all_global")

# What the backward pass may keep from a rematerialised block's forward
# (`model.remat_policy`); everything else is recomputed.
REMAT_POLICIES = {
    # Only the block's input: the least memory, one extra forward per block.
    "nothing_saveable": jax.checkpoint_policies.nothing_saveable,
    # Every matmul output too (attention scores included): only elementwise
    # work is recomputed, and most activations are kept.
    "dots_saveable": jax.checkpoint_policies.dots_saveable,
    # Matmuls without batch dimensions, i.e. the projections and MLP but not
    # the per-head q.k and attention.v products, whose (N x N) scores dominate.
    "dots_with_no_batch_dims_saveable": jax.checkpoint_policies.dots_with_no_batch_dims_saveable,
}

DTYPES = {"float32": jnp.float32, "bfloat16": jnp.bfloat16, "float16": jnp.float16}
DTYPE_ALIASES = {"fp32": "float32", "bf16": "bfloat16", "fp16": "float16"}

# The DPT's output activations (nbs_jax.model.dpt).
OUTPUTS = ("positive", "signed")


def parse_dtype(name: str) -> jnp.dtype:
    name = DTYPE_ALIASES.get(name, name)
    if name not in DTYPES:
        raise ConfigError(
            f"dtype must be one of {sorted(DTYPES)} (or fp32/bf16/fp16), got {name!r}"
        )
    return DTYPES[name]


def checkpoint_policy(name: str):
    """The `jax.checkpoint` policy of a `model.remat_policy` name."""
    if name not in REMAT_POLICIES:
        raise ConfigError(
            f"model.remat_policy must be one of {tuple(REMAT_POLICIES)}, got {name!r}"
        )
    return REMAT_POLICIES[name]


def default_decoder_layers(depth: int) -> tuple[int, ...]:
    if depth in _DECODER_LAYERS:
        return _DECODER_LAYERS[depth]
    return tuple(sorted({max(0, round(depth * (k + 1) / 4) - 1) for k in range(4)}))


def global_layers(schedule: str | Sequence[int], depth: int) -> tuple[int, ...]:
    """0-based indices of the global-attention layers.

    "nbs" is the paper's text: 1-based layers 1-7 local, then every other layer
    from 8 to 24 global, i.e. 0-based 7, 9, ..., 23. "da3" is Depth Anything 3's
    0-based 9, 11, ..., 23. Other depths scale the first global layer
    proportionally and keep the alternation ending on the last layer.
    """
    if isinstance(schedule, str):
        if schedule == "all_local":
            return ()
        if schedule == "all_global":
            return tuple(range(depth))
        first = {"nbs": 7, "da3": 9}.get(schedule)
        if first is None:
            raise ConfigError(
                f"model.attention_schedule must be one of {SCHEDULES} or a tuple of "
                f"layer indices, got {schedule!r}"
            )
        start = first * depth // 24
        return tuple(i for i in range(start, depth) if (depth - 1 - i) % 2 == 0)
    layers = tuple(sorted(int(i) for i in schedule))
    if any(not 0 <= i < depth for i in layers) or len(set(layers)) != len(layers):
        raise ConfigError(
            f"attention_schedule {schedule!r} must be distinct indices in [0, {depth})"
        )
    return layers


def vit_size(model_config: ConfigDict) -> ViTSize:
    """`model.size`, with any non-zero width/depth/num_heads/mlp_dim override."""
    if model_config.size not in VIT_SIZES:
        raise ConfigError(
            f"model.size must be one of {sorted(VIT_SIZES)}, got {model_config.size!r}"
        )
    size = VIT_SIZES[model_config.size]
    overrides = {k: model_config[k] for k in ("width", "depth", "num_heads", "mlp_dim")}
    return ViTSize(**{k: (v or getattr(size, k)) for k, v in overrides.items()})


@dataclass(frozen=True)
class ModelConfig:
    """Every setting of the network, checked. Field names follow the config keys
    (`model.X`, `model.init.X` and `model.decoder.X` as `decoder_X`).

    The from-scratch options (`qk_norm`, `rope`, `rope_values`, `mimetic_*`,
    `pos_init*`, `view_init_std`) are off by default: with DINOv2 weights (the
    paper's configs) none is needed, and each changes the network;
    nbs_jax.model.from_scratch says what each does and when to use it.
    """

    width: int
    depth: int
    num_heads: int
    mlp_dim: int
    patch_size: int = 14
    num_registers: int = 4
    pos_grid: int = 148
    absolute_pos: bool = True
    global_layers: tuple[int, ...] = ()
    view_embedding: bool = True
    layerscale_init: float = 1e-5
    early_fusion: bool = False
    dtype: Any = jnp.float32  # compute dtype; parameters stay float32

    # Attention: the implementation (nbs_jax.ops.attention) and its block.
    attention: str = "auto"
    attention_block_size: int = 256
    # Not a network option (same outputs and gradients): "blocked" attention's
    # backward-pass memory (nbs_jax.ops.attention.blocked_attention).
    attention_remat_queries: bool = False

    # Memory and compile time; the network is the same either way.
    remat: bool = False
    remat_policy: str = "nothing_saveable"  # a key of REMAT_POLICIES
    scan_layers: bool = False

    # From scratch (nbs_jax.model.from_scratch).
    qk_norm: bool = False
    rope: bool = False
    rope_base: float = 100.0
    rope_values: bool = False
    mimetic_qk: float = 0.0
    mimetic_vo: float = 0.0
    pos_init: str = "normal"
    pos_init_std: float = 0.02
    view_init_std: float = 0.02

    # The DPT decoder (nbs_jax.model.dpt).
    decoder_layers: tuple[int, ...] = ()
    decoder_features: int = 256
    decoder_out_channels: tuple[int, ...] = (128, 256, 512, 1024)
    decoder_init_disparity: float = 0.05
    decoder_output: str = "positive"
    decoder_negative_range: float = 0.25
    decoder_tile_pixels: int = 4_194_304
    decoder_tile_rows: int = 128
    decoder_remat: bool = False
    # A second output, the log-scale of the disparity's error (nbs_jax.model.dpt).
    decoder_confidence: bool = False
    # Image features in the head, channels (0: off, the paper's; nbs_jax.model.dpt).
    decoder_image_guide: int = 0

    # Sow the q and k of global blocks into "intermediates", for the attention
    # auxiliary loss and the routing diagnostic (nbs_jax.routing). Set by the
    # train step, never by a config; adds no parameter.
    capture_qk: bool = False

    def __post_init__(self) -> None:
        if self.width % self.num_heads:
            raise ConfigError(f"width {self.width} is not divisible by num_heads {self.num_heads}")
        checkpoint_policy(self.remat_policy)  # a bad name fails at build, not at trace
        if not self.absolute_pos and not self.rope:
            raise ConfigError(
                "model.absolute_pos=false leaves the tokens without positions: set model.rope=true"
            )
        if self.rope_values and not self.rope:
            raise ConfigError("model.rope_values uses RoPE's tables: set model.rope=true")
        if self.pos_init not in ("normal", "sincos"):
            raise ConfigError(
                f"model.init.pos_embed must be 'normal' or 'sincos', got {self.pos_init!r}"
            )

    def check_decoder(self) -> ModelConfig:
        """Checks the decoder's settings (an encoder built alone needs none of
        them, e.g. a 2-layer test encoder has no 4 layers to read); returns self."""
        layers = self.decoder_layers
        if len(layers) != 4 or any(not 0 <= i < self.depth for i in layers):
            raise ConfigError(
                f"model.decoder.layers must be 4 indices in [0, {self.depth}), got {layers}"
            )
        if len(self.decoder_out_channels) != 4:
            raise ConfigError(
                f"model.decoder.out_channels must have 4 entries, got {self.decoder_out_channels}"
            )
        if self.decoder_tile_rows < 1:
            raise ConfigError(
                f"model.decoder.tile_rows must be at least 1, got {self.decoder_tile_rows}"
            )
        if self.decoder_output not in OUTPUTS:
            raise ConfigError(
                f"model.decoder.output must be one of {OUTPUTS}, got {self.decoder_output!r}"
            )
        a = self.decoder_negative_range
        if self.signed and not a > 0:
            raise ConfigError(f"model.decoder.negative_range must be > 0 for 'signed', got {a}")
        low = -a if self.signed else 0.0
        if not low < self.decoder_init_disparity < 1:
            raise ConfigError(
                f"model.decoder.init_disparity must lie in ({low:g}, 1) for output "
                f"{self.decoder_output!r}, got {self.decoder_init_disparity}"
            )
        return self

    @property
    def head_dim(self) -> int:
        return self.width // self.num_heads

    @property
    def prefix(self) -> int:
        """Tokens before a view's patches: cls and the registers."""
        return 1 + self.num_registers

    @property
    def signed(self) -> bool:
        """Whether disparity may be negative (`model.decoder.output="signed"`)."""
        return self.decoder_output == "signed"

    def replace(self, **changes: Any) -> ModelConfig:
        unknown = set(changes) - {f.name for f in dataclasses.fields(self)}
        if unknown:
            raise ConfigError(f"unknown model fields {sorted(unknown)}")
        return dataclasses.replace(self, **changes)

    @classmethod
    def from_config(cls, m: ConfigDict, **overrides: Any) -> ModelConfig:
        """The checked `ModelConfig` of a config's `model` section, with `overrides`."""
        size = vit_size(m)
        dec, init = m.decoder, m.init
        fields = dict(
            width=size.width,
            depth=size.depth,
            num_heads=size.num_heads,
            mlp_dim=size.mlp_dim,
            patch_size=int(m.patch_size),
            num_registers=int(m.num_registers),
            pos_grid=int(m.pos_grid),
            absolute_pos=bool(m.get("absolute_pos", True)),
            global_layers=global_layers(m.attention_schedule, size.depth),
            view_embedding=bool(m.view_embedding),
            layerscale_init=float(m.layerscale_init),
            early_fusion=bool(m.early_fusion),
            dtype=parse_dtype(m.dtype),
            attention=m.attention,
            attention_block_size=int(m.attention_block_size),
            attention_remat_queries=bool(m.attention_remat_queries),
            remat=bool(m.remat),
            remat_policy=m.remat_policy,
            scan_layers=bool(m.scan_layers),
            qk_norm=bool(m.qk_norm),
            rope=bool(m.rope),
            rope_base=float(m.rope_base),
            rope_values=bool(m.rope_values),
            mimetic_qk=float(init.mimetic_qk),
            mimetic_vo=float(init.mimetic_vo),
            pos_init=init.pos_embed,
            pos_init_std=float(init.pos_embed_std),
            view_init_std=float(init.view_embed_std),
            decoder_layers=tuple(int(i) for i in dec.layers) or default_decoder_layers(size.depth),
            decoder_features=int(dec.features),
            decoder_out_channels=tuple(int(c) for c in dec.out_channels),
            decoder_init_disparity=float(dec.init_disparity),
            decoder_output=dec.output,
            decoder_negative_range=float(dec.negative_range),
            decoder_tile_pixels=int(dec.tile_pixels),
            decoder_tile_rows=int(dec.tile_rows),
            decoder_remat=bool(dec.remat),
            decoder_confidence=bool(dec.confidence),
            decoder_image_guide=int(dec.get("image_guide", 0)),
        )
        unknown = set(overrides) - set(fields) - {"capture_qk"}
        if unknown:
            raise ConfigError(f"unknown model fields {sorted(unknown)}")
        return cls(**{**fields, **overrides})
