"""The NBS encoder: a DINOv2 ViT with registers that reads both views.

Tokens of a view are [cls, registers..., patches...]. Both views share all
weights. Views are stacked on axis 1, so activations are (B, V, N, D):

- a **local** layer folds views into the batch, (B*V, N, D): each image
  attends only to its own tokens, at half the cost of joint attention;
- a **global** layer folds views into the sequence, (B, V*N, D): all tokens
  of both images attend jointly, which is where matching happens.

Positional embeddings are shared by the two views, so a global layer could
not tell whose token it sees. We add a learned per-view embedding (2, D) to
every token of a view (cls and registers included) after the positional
embedding. It is our choice: the paper does not say how views are told apart.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import flax.linen as nn
import jax
import jax.numpy as jnp

from nbs_jax.attention import get_attention
from nbs_jax.errors import ConfigError, InputError
from nbs_jax.pos_embed import resample_grid

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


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


def _logical(init, axes):
    return nn.with_logical_partitioning(init, axes)


def _dense_init():
    return nn.initializers.truncated_normal(0.02)


class HeadProjection(nn.Module):
    """x (..., D) -> (..., H, hd), kernel (D, H, hd).

    Explicit params instead of nn.DenseGeneral, which initialises its kernel
    flattened to 2-D, so a 3-axis logical sharding cannot be applied at init.
    """

    num_heads: int
    head_dim: int
    dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        kernel = self.param(
            "kernel",
            _logical(_dense_init(), ("embed", "heads", "head_dim")),
            (x.shape[-1], self.num_heads, self.head_dim),
        )
        bias = self.param(
            "bias",
            _logical(nn.initializers.zeros, ("heads", "head_dim")),
            (self.num_heads, self.head_dim),
        )
        y = jnp.einsum("...d,dhk->...hk", x.astype(self.dtype), kernel.astype(self.dtype))
        return y + bias.astype(self.dtype)


class HeadOutput(nn.Module):
    """(..., H, hd) -> (..., D), kernel (H, hd, D)."""

    width: int
    dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        kernel = self.param(
            "kernel",
            _logical(_dense_init(), ("heads", "head_dim", "embed")),
            (*x.shape[-2:], self.width),
        )
        bias = self.param("bias", _logical(nn.initializers.zeros, ("embed",)), (self.width,))
        y = jnp.einsum("...hk,hkd->...d", x.astype(self.dtype), kernel.astype(self.dtype))
        return y + bias.astype(self.dtype)


class Attention(nn.Module):
    num_heads: int
    attention: str = "xla"
    block_size: int = 256
    dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        width = x.shape[-1]
        head_dim = width // self.num_heads
        q, k, v = (
            HeadProjection(self.num_heads, head_dim, self.dtype, name=n)(x)
            for n in ("query", "key", "value")
        )
        out = get_attention(self.attention, self.block_size)(q, k, v)
        out = nn.with_logical_constraint(out, ("batch", "length", "heads", "head_dim"))
        return HeadOutput(width, self.dtype, name="out")(out)


class Mlp(nn.Module):
    mlp_dim: int
    dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        width = x.shape[-1]
        x = nn.Dense(
            self.mlp_dim,
            dtype=self.dtype,
            kernel_init=_logical(_dense_init(), ("embed", "mlp")),
            bias_init=_logical(nn.initializers.zeros, ("mlp",)),
            name="fc1",
        )(x)
        x = nn.gelu(x, approximate=False)  # DINOv2 uses exact GELU
        x = nn.with_logical_constraint(x, ("batch", "view", "length", "mlp"))
        return nn.Dense(
            width,
            dtype=self.dtype,
            kernel_init=_logical(_dense_init(), ("mlp", "embed")),
            bias_init=_logical(nn.initializers.zeros, ("embed",)),
            name="fc2",
        )(x)


def layer_norm(dtype, name: str) -> nn.LayerNorm:
    return nn.LayerNorm(
        epsilon=1e-6,
        dtype=dtype,
        scale_init=_logical(nn.initializers.ones, ("norm",)),
        bias_init=_logical(nn.initializers.zeros, ("norm",)),
        name=name,
    )


class LayerScale(nn.Module):
    init_value: float = 1e-5

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        scale = self.param(
            "scale", _logical(nn.initializers.constant(self.init_value), ("norm",)), (x.shape[-1],)
        )
        return x * scale.astype(x.dtype)


class Block(nn.Module):
    """Pre-norm transformer block with LayerScale; `is_global` picks the attention scope."""

    num_heads: int
    mlp_dim: int
    is_global: bool
    attention: str = "xla"
    block_size: int = 256
    layerscale_init: float = 1e-5
    dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        b, v, n, d = x.shape
        y = layer_norm(self.dtype, "norm1")(x)
        y = y.reshape(b, v * n, d) if self.is_global else y.reshape(b * v, n, d)
        y = Attention(self.num_heads, self.attention, self.block_size, self.dtype, name="attn")(y)
        x = x + LayerScale(self.layerscale_init, name="ls1")(y.reshape(b, v, n, d))
        y = Mlp(self.mlp_dim, self.dtype, name="mlp")(layer_norm(self.dtype, "norm2")(x))
        x = x + LayerScale(self.layerscale_init, name="ls2")(y)
        return nn.with_logical_constraint(x, ("batch", "view", "length", "embed"))


class Encoder(nn.Module):
    """DINOv2-with-registers ViT over V views. Returns the final-normed tokens of
    the requested layers, each (B, V, N, D) with N = 1 + registers + h*w."""

    width: int
    depth: int
    num_heads: int
    mlp_dim: int
    patch_size: int = 14
    num_registers: int = 4
    pos_grid: int = 148
    global_layers: tuple[int, ...] = ()
    view_embedding: bool = True
    attention: str = "xla"
    block_size: int = 256
    layerscale_init: float = 1e-5
    remat: bool = False
    dtype: jnp.dtype = jnp.float32

    def _check_size(self, height: int, width: int) -> tuple[int, int]:
        p = self.patch_size
        if height % p or width % p:
            raise InputError(
                f"image size {height}x{width} is not a multiple of the patch size {p}; resize or "
                f"pad it (nbs_jax.data.sizing does both and undoes it on the output)"
            )
        if height < p or width < p:
            raise InputError(f"image size {height}x{width} is smaller than one {p}x{p} patch")
        return height // p, width // p

    @nn.compact
    def __call__(self, images: jax.Array, layers: Sequence[int]) -> list[jax.Array]:
        """images: (B, V, H, W, 3) in [0, 1]."""
        b, v, height, width, _ = images.shape
        h, w = self._check_size(height, width)
        p, d = self.patch_size, self.width

        mean = jnp.asarray(IMAGENET_MEAN, jnp.float32)
        std = jnp.asarray(IMAGENET_STD, jnp.float32)
        x = ((images.astype(jnp.float32) - mean) / std).astype(self.dtype)

        x = PatchEmbed(p, d, self.dtype, name="patch_embed")(x.reshape(b * v, height, width, 3))
        x = x.reshape(b, v, h * w, d)

        pos = self.param(
            "pos_embed",
            _logical(nn.initializers.normal(0.02), (None, None, "embed")),
            (self.pos_grid, self.pos_grid, d),
        )
        x = x + resample_grid(pos, (h, w)).reshape(1, 1, h * w, d).astype(self.dtype)

        cls = self.param("cls_token", _logical(nn.initializers.normal(1e-6), ("embed",)), (d,))
        prefix = cls[None]
        if self.num_registers:  # no zero-size parameter: orbax cannot save one
            reg = self.param(
                "register_tokens",
                _logical(nn.initializers.normal(1e-6), (None, "embed")),
                (self.num_registers, d),
            )
            prefix = jnp.concatenate([prefix, reg], axis=0)
        prefix = prefix.astype(self.dtype)
        x = jnp.concatenate([jnp.broadcast_to(prefix, (b, v, *prefix.shape)), x], axis=2)

        if self.view_embedding and v > 1:
            view = self.param(
                "view_embed", _logical(nn.initializers.normal(0.02), (None, "embed")), (2, d)
            )
            if v != 2:
                raise InputError(f"the encoder reads 1 or 2 views, got {v}")
            x = x + view[None, :, None, :].astype(self.dtype)

        block_cls = nn.remat(Block) if self.remat else Block
        norm = layer_norm(self.dtype, "norm")
        wanted = set(layers)
        outputs = {}
        for i in range(self.depth):
            x = block_cls(
                self.num_heads,
                self.mlp_dim,
                is_global=i in self.global_layers,
                attention=self.attention,
                block_size=self.block_size,
                layerscale_init=self.layerscale_init,
                dtype=self.dtype,
                name=f"block_{i:02d}",
            )(x)
            if i in wanted:
                outputs[i] = norm(x)
        return [outputs[i] for i in layers]


class PatchEmbed(nn.Module):
    """A stride-p convolution, computed as one matmul over flattened patches."""

    patch_size: int
    width: int
    dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        n, height, width, c = x.shape
        p = self.patch_size
        kernel = self.param(
            "kernel",
            _logical(nn.initializers.lecun_normal(in_axis=(0, 1, 2)), (None, None, None, "embed")),
            (p, p, c, self.width),
        )
        bias = self.param("bias", _logical(nn.initializers.zeros, ("embed",)), (self.width,))
        patches = x.reshape(n, height // p, p, width // p, p, c)
        y = jnp.einsum("nhpwqc,pqcd->nhwd", patches, kernel.astype(self.dtype))
        return (y + bias.astype(self.dtype)).reshape(n, -1, self.width)
