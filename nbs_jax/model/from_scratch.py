"""Options for models trained from scratch: mimetic initialisation, 2D RoPE
(on queries and keys, and optionally on values), and the positional grid's
initialisation.

All are off by default (`ModelConfig`), so the paper's configs stay
DINOv2-faithful: with DINOv2 weights none of them is needed, and each changes
the network. Use them when no pretrained encoder is loaded (`nbs demo`,
ablations); `benchmarks/matching_ladder.py` measures each.

- `mimetic_qk` (alpha > 0, `model.init.mimetic_qk`): W_q = W_k = sqrt(alpha) O
  (+ the usual 0.02 noise, drawn independently), with O one random orthogonal
  (D, D) matrix split over the heads, so sum_h W_q^h W_k^h^T = alpha I:
  attention starts as a softmax over token similarity (Trockman & Kolter 2023).
- `mimetic_vo` (beta != 0): W_v = sqrt(|beta|) O', W_o = -sign(beta)
  sqrt(|beta|) O'^T, so sum_h W_v^h W_o^h = -beta I (pretrained ViTs show
  beta > 0).
- `qk_norm`: LayerNorm with a learnable gain over head_dim on q and k (ViT-22B,
  Depth Anything 3), which bounds |logit| by sqrt(head_dim) * gain^2.
- `rope`: 2D axial rotary embedding on the q and k of patch tokens, cls and
  registers unrotated (DINOv3 / CroCo style): coordinates normalised to
  [-1, 1] per axis, periods rope_base^(4i / head_dim). Both views use the same
  coordinates, so a joint layer sees a left-right pair's offset.
- `rope_values`: with rope, also rotate each value by its key's position and
  each attention output back by its query's, so output_i = sum_j p_ij
  R(x_j - x_i) v_j: what a token reads carries the offset it read from,
  linearly in the attention weights. A stereo model trained from scratch
  otherwise has to learn disparity as the difference of two learnt absolute
  position codes. No pretrained ViT has it.
- `absolute_pos=False`: no learned positional grid at all; positions come from
  RoPE alone (`rope` required). RoPE's coordinates are normalised per axis and
  the disparity is predicted in units of the width, so nothing in the model
  is tied to the token grid it was trained on, and a stereo model has no use
  for absolute position: matching needs offsets, which RoPE (and
  `rope_values`) carry. In the demo it also learns faster (docs/
  from_scratch.md). Use it whenever no pretrained encoder is loaded; a DINOv2
  encoder needs its grid.
- `pos_init` "sincos" (`model.init.pos_embed`): a 2D sine-cosine grid (MAE)
  with RMS `pos_init_std`, whose low frequencies are nearly linear in
  position, so that an attention-weighted mean of positions reads out as an
  offset. `pos_init_std` and `view_init_std` (DINOv2: 0.02): from scratch,
  0.02 is ~1.5 % of the patch embedding's output RMS (~1.3), so attention can
  see neither a token's position nor its view; ~1 makes both visible.
"""

from __future__ import annotations

from collections.abc import Callable

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from nbs_jax.errors import ConfigError
from nbs_jax.model.layers import dense_init

Initializer = nn.initializers.Initializer


def _orthogonal_heads(key: jax.Array, width: int, num_heads: int, scale: float) -> jax.Array:
    """sqrt(scale) * a random orthogonal (D, D) matrix as (D, H, hd)."""
    o = jax.nn.initializers.orthogonal()(key, (width, width), jnp.float32)
    return jnp.sqrt(scale) * o.reshape(width, num_heads, width // num_heads)


def _plus_dense_init(base: jax.Array) -> Initializer:
    """An initializer returning `base` plus the default 0.02 truncated normal."""

    def init(key, shape, dtype=jnp.float32):
        return (base.reshape(shape) + dense_init()(key, shape, dtype)).astype(dtype)

    return init


def mimetic_inits(
    key: jax.Array, width: int, num_heads: int, alpha: float, beta: float
) -> dict[str, Initializer]:
    """The q/k/v/out kernel initializers; the mimetic ones share one orthogonal
    draw between q and k (and v and out), which per-parameter keys cannot give."""
    inits = dict.fromkeys(("query", "key", "value", "out"), dense_init())
    key_qk, key_vo = jax.random.split(key)
    if alpha:
        base = _orthogonal_heads(key_qk, width, num_heads, alpha)
        inits["query"] = inits["key"] = _plus_dense_init(base)
    if beta:
        base = _orthogonal_heads(key_vo, width, num_heads, abs(beta))
        inits["value"] = _plus_dense_init(base)
        inits["out"] = _plus_dense_init(-jnp.sign(beta) * base.transpose(1, 2, 0))
    return inits


def rope_tables(
    grid: tuple[int, int], prefix: int, head_dim: int, base: float
) -> tuple[jax.Array, jax.Array]:
    """cos and sin, each (prefix + h*w, head_dim), for `apply_rope`; prefix rows
    are the identity rotation. Half of head_dim rotates with y, half with x."""
    if head_dim % 4:
        raise ConfigError(f"model.rope needs head_dim divisible by 4, got {head_dim}")
    h, w = grid
    n_freq = head_dim // 4
    periods = base ** (jnp.arange(n_freq, dtype=jnp.float32) / n_freq)
    ys = (jnp.arange(h, dtype=jnp.float32) + 0.5) / h * 2 - 1
    xs = (jnp.arange(w, dtype=jnp.float32) + 0.5) / w * 2 - 1
    yy, xx = jnp.meshgrid(ys, xs, indexing="ij")
    coords = jnp.stack([yy.reshape(-1), xx.reshape(-1)], -1)  # (h*w, 2)
    angles = 2 * jnp.pi * coords[:, :, None] / periods  # (h*w, 2, n_freq)
    angles = jnp.tile(angles.reshape(h * w, 2 * n_freq), (1, 2))  # rotate-half layout
    angles = jnp.concatenate([jnp.zeros((prefix, head_dim)), angles], 0)
    return jnp.cos(angles), jnp.sin(angles)


def apply_rope(x: jax.Array, cos: jax.Array, sin: jax.Array) -> jax.Array:
    """x (..., L, H, hd) with L a multiple of the per-view length n = cos.shape[0]
    (views are contiguous in every layout)."""
    n, hd = cos.shape
    shape = x.shape
    x = x.reshape(-1, n, shape[-2], hd)
    x1, x2 = jnp.split(x, 2, axis=-1)
    rotated = jnp.concatenate([-x2, x1], axis=-1)
    cos, sin = (t[:, None, :].astype(x.dtype) for t in (cos, sin))
    return (x * cos + rotated * sin).reshape(shape)


def relative_value_attention(
    attend: Callable[[jax.Array, jax.Array, jax.Array], jax.Array],
    q: jax.Array,
    k: jax.Array,
    v: jax.Array,
    cos: jax.Array,
    sin: jax.Array,
) -> jax.Array:
    """`attend` with values rotated by their key's position and outputs rotated
    back by their query's: out_i = sum_j p_ij R(pos_j - pos_i) v_j, so a token
    that reads from an offset d gets R(d) applied to what it reads."""
    return apply_rope(attend(q, k, apply_rope(v, cos, sin)), cos, -sin)


def sincos_grid(size: int, width: int) -> np.ndarray:
    """(size, size, width) 2D sine-cosine embedding (MAE), unit RMS: half the
    channels encode y, half x, each as sin/cos at geometric frequencies."""
    if width % 4:
        raise ConfigError(f"a sincos positional grid needs width divisible by 4, got {width}")
    n = width // 4
    freqs = 1.0 / 10000 ** (np.arange(n) / n)
    pos = np.arange(size, dtype=np.float64)
    angles = pos[:, None] * freqs[None]  # (size, n)
    axis = np.concatenate([np.sin(angles), np.cos(angles)], 1)  # (size, width/2)
    grid = np.concatenate(
        [np.broadcast_to(axis[:, None], (size, size, width // 2)),
         np.broadcast_to(axis[None, :], (size, size, width // 2))], -1)  # fmt: skip
    return (grid / np.sqrt((grid**2).mean())).astype(np.float32)


def pos_grid_init(kind: str, std: float) -> Initializer:
    """The positional grid's initializer: "normal" (DINOv2) or "sincos"."""
    if kind == "normal":
        return nn.initializers.normal(std)
    if kind == "sincos":

        def init(key, shape, dtype=jnp.float32):
            del key
            return jnp.asarray(std * sincos_grid(shape[0], shape[-1]), dtype)

        return init
    raise ConfigError(f"model.init.pos_embed must be 'normal' or 'sincos', got {kind!r}")
