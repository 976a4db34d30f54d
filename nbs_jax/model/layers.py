"""The encoder's small building blocks: initialisers, norms, the MLP, LayerScale
and the patch embedding, each with its parameters' logical axes."""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp


def logical(init: nn.initializers.Initializer, axes: tuple[str | None, ...]):
    """`init` whose parameter carries logical axis names (nbs_jax.train.partitioning)."""
    return nn.with_logical_partitioning(init, axes)


def dense_init() -> nn.initializers.Initializer:
    """DINOv2's (timm's) init of every linear layer."""
    return nn.initializers.truncated_normal(0.02)


def layer_norm(dtype, name: str, use_bias: bool = True) -> nn.LayerNorm:
    return nn.LayerNorm(
        epsilon=1e-6,
        dtype=dtype,
        use_bias=use_bias,
        scale_init=logical(nn.initializers.ones, ("norm",)),
        bias_init=logical(nn.initializers.zeros, ("norm",)),
        name=name,
    )


class Mlp(nn.Module):
    mlp_dim: int
    dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        width = x.shape[-1]
        x = nn.Dense(
            self.mlp_dim,
            dtype=self.dtype,
            kernel_init=logical(dense_init(), ("embed", "mlp")),
            bias_init=logical(nn.initializers.zeros, ("mlp",)),
            name="fc1",
        )(x)
        x = nn.gelu(x, approximate=False)  # DINOv2 uses exact GELU
        x = nn.with_logical_constraint(x, ("batch", "view", "length", "mlp"))
        return nn.Dense(
            width,
            dtype=self.dtype,
            kernel_init=logical(dense_init(), ("mlp", "embed")),
            bias_init=logical(nn.initializers.zeros, ("embed",)),
            name="fc2",
        )(x)


class LayerScale(nn.Module):
    init_value: float = 1e-5

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        scale = self.param(
            "scale", logical(nn.initializers.constant(self.init_value), ("norm",)), (x.shape[-1],)
        )
        return x * scale.astype(x.dtype)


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
            logical(nn.initializers.lecun_normal(in_axis=(0, 1, 2)), (None, None, None, "embed")),
            (p, p, c, self.width),
        )
        bias = self.param("bias", logical(nn.initializers.zeros, ("embed",)), (self.width,))
        patches = x.reshape(n, height // p, p, width // p, p, c)
        y = jnp.einsum("nhpwqc,pqcd->nhwd", patches, kernel.astype(self.dtype))
        return (y + bias.astype(self.dtype)).reshape(n, -1, self.width)
