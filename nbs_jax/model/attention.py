"""Multi-head attention over both views, in the scope a layer asks for.

Activations are (B, V, N, D). A local layer attends within each view, a
global one over the tokens of both views jointly (`ops.attention.fold_views`
folds the views into the batch or the sequence). Under sequence parallelism
the same q, k and v go through `sequence_parallel.attention` instead. The
scope may be a traced boolean (a scanned layer whose scope varies over the
scan); both scopes are then compiled under one `lax.cond`.
"""

from __future__ import annotations

import functools
from collections.abc import Callable

import flax.linen as nn
import jax
import jax.numpy as jnp

from nbs_jax.model import from_scratch, sequence_parallel
from nbs_jax.model.config import ModelConfig
from nbs_jax.model.layers import dense_init, layer_norm, logical
from nbs_jax.ops.attention import PER_DEVICE, AttentionFn, attend_views, get_attention


class HeadProjection(nn.Module):
    """x (..., D) -> (..., H, hd), kernel (D, H, hd).

    Explicit params instead of nn.DenseGeneral, which initialises its kernel
    flattened to 2-D, so a 3-axis logical sharding cannot be applied at init.
    """

    num_heads: int
    head_dim: int
    dtype: jnp.dtype = jnp.float32
    kernel_init: nn.initializers.Initializer = dense_init()

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        kernel = self.param(
            "kernel",
            logical(self.kernel_init, ("embed", "heads", "head_dim")),
            (x.shape[-1], self.num_heads, self.head_dim),
        )
        bias = self.param(
            "bias",
            logical(nn.initializers.zeros, ("heads", "head_dim")),
            (self.num_heads, self.head_dim),
        )
        y = jnp.einsum("...d,dhk->...hk", x.astype(self.dtype), kernel.astype(self.dtype))
        return y + bias.astype(self.dtype)


class HeadOutput(nn.Module):
    """(..., H, hd) -> (..., D), kernel (H, hd, D)."""

    width: int
    dtype: jnp.dtype = jnp.float32
    kernel_init: nn.initializers.Initializer = dense_init()

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        kernel = self.param(
            "kernel",
            logical(self.kernel_init, ("heads", "head_dim", "embed")),
            (*x.shape[-2:], self.width),
        )
        bias = self.param("bias", logical(nn.initializers.zeros, ("embed",)), (self.width,))
        y = jnp.einsum("...hk,hkd->...d", x.astype(self.dtype), kernel.astype(self.dtype))
        return y + bias.astype(self.dtype)


def scope_switch(
    scoped: Callable[..., jax.Array], joint: bool | jax.Array
) -> Callable[[jax.Array, jax.Array, jax.Array], jax.Array]:
    """`scoped(q, k, v, joint=...)` for a static `joint`; for a traced one, a
    `lax.cond` between the global and the local scope (only the taken branch
    runs; both are compiled once, in the one body of a scan)."""
    if not isinstance(joint, jax.Array):
        return functools.partial(scoped, joint=bool(joint))
    return lambda q, k, v: jax.lax.cond(
        joint,
        functools.partial(scoped, joint=True),
        functools.partial(scoped, joint=False),
        q,
        k,
        v,
    )


class Attention(nn.Module):
    config: ModelConfig
    capture: bool = False  # sow q and k (global blocks with config.capture_qk)

    def _inits(self, width: int) -> dict[str, nn.initializers.Initializer]:
        c = self.config
        if self.is_initializing() and (c.mimetic_qk or c.mimetic_vo):
            key = self.make_rng("params")
            return from_scratch.mimetic_inits(key, width, c.num_heads, c.mimetic_qk, c.mimetic_vo)
        return dict.fromkeys(("query", "key", "value", "out"), dense_init())

    def _attend(self, joint: bool | jax.Array, tokens: int | None) -> AttentionFn:
        c = self.config
        attend = get_attention(c.attention, c.attention_block_size, c.attention_remat_queries)
        if tokens is None and c.attention in PER_DEVICE and sequence_parallel.mesh_devices() > 1:
            scoped = functools.partial(sequence_parallel.per_device, attend)
        elif tokens is None:
            scoped = functools.partial(attend_views, attend)
        else:
            scoped = functools.partial(sequence_parallel.attention, attend, tokens=tokens)
        attend = scope_switch(scoped, joint)
        # A lax.cond keeps the residuals of both scopes, (2B, H, N, N) and
        # (B, H, 2N, 2N) scores in every layer (a scanned ViT-L step at 966x546
        # without remat: 85.7 GiB of temporaries, 48.5 unrolled), so with a
        # traced scope only q, k and v are kept and the taken scope is
        # recomputed (20.9 GiB), unless the block's own remat recomputes it.
        block_recomputes = c.remat and c.remat_policy != "dots_saveable"
        if isinstance(joint, jax.Array) and not block_recomputes:
            attend = jax.checkpoint(attend, prevent_cse=False)
        return attend

    @nn.compact
    def __call__(
        self,
        x: jax.Array,
        rope: tuple[jax.Array, jax.Array] | None = None,
        joint: bool | jax.Array = False,
        tokens: int | None = None,
    ) -> jax.Array:
        """x: (B, V, N, D); `joint` chooses the scope (global or local). With
        `tokens` (sequence parallelism), N is the padded, sharded tokens of a
        view and `tokens` its real ones."""
        c = self.config
        width = x.shape[-1]
        inits = self._inits(width)
        q, k, v = (
            HeadProjection(c.num_heads, c.head_dim, c.dtype, inits[n], name=n)(x)
            for n in ("query", "key", "value")
        )
        if c.qk_norm:
            q = layer_norm(c.dtype, "query_norm", use_bias=False)(q)
            k = layer_norm(c.dtype, "key_norm", use_bias=False)(k)
        if rope is not None:
            q, k = from_scratch.apply_rope(q, *rope), from_scratch.apply_rope(k, *rope)
        if self.capture:  # the unsharded global layout's (B, V N, H, hd)
            b, views, n, h, hd = q.shape
            real = n if tokens is None else tokens
            self.sow("intermediates", "qk", tuple(
                t[:, :, :real].reshape(b, views * real, h, hd) for t in (q, k)
            ))  # fmt: skip
        attend = self._attend(joint, tokens)
        if rope is not None and c.rope_values:
            out = from_scratch.relative_value_attention(attend, q, k, v, *rope)
        else:
            out = attend(q, k, v)
        out = nn.with_logical_constraint(out, sequence_parallel.QKV_AXES)
        return HeadOutput(width, c.dtype, inits["out"], name="out")(out)
