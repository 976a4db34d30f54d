"""Where joint attention routes left tokens, measured and (optionally) taught.

A left patch token at grid (r, c) sees the surface whose match in the right
view lies d pixels to the left, i.e. at the continuous right-token column
c - d / p of the same row (token centres: pixel p c + p/2 - 1/2 maps to
p c + p/2 - 1/2 - d). `routing_targets` spreads that position over its two
neighbouring right tokens with linear weights, from the mean ground truth of
the token's pixels.

- `routing_mass`: the attention mass each head of a global block puts on
  those targets, a diagnostic of whether the model matches (chance is
  1 / number of keys).
- `attention_aux_loss`: cross-entropy of one head's attention against the
  targets, STTR-style supervision of the attention map. **A training aid for
  models without pretraining** (`loss.attention_aux`): it shortens the
  plateau in which attention is uniform and no matching signal reaches the
  routing. The paper's configs never use it; it is decayed to zero early so
  the finished model is trained by the paper's loss alone.

q and k are what `Attention` sows with `ModelConfig.capture_qk`: the
joint sequence of a global block, (B, 2 N, H, hd), views contiguous, N =
prefix + h * w tokens per view.
"""

from __future__ import annotations

from collections.abc import Collection, Mapping
from typing import Any

import jax
import jax.numpy as jnp

from nbs_jax.losses import valid_mask
from nbs_jax.model import scan


def token_disparity(
    disparity: jax.Array, valid: jax.Array | None, patch: int, min_valid: float = 0.5
) -> tuple[jax.Array, jax.Array]:
    """Mean valid disparity per patch, (B, h, w), and whether at least
    `min_valid` of the patch's pixels are valid."""
    b, height, width = disparity.shape
    h, w = height // patch, width // patch
    mask = valid_mask(disparity, valid)[:, : h * patch, : w * patch]
    d = jnp.where(mask, disparity[:, : h * patch, : w * patch], 0.0)
    blocks = (b, h, patch, w, patch)
    count = mask.reshape(blocks).sum((2, 4))
    mean = d.reshape(blocks).sum((2, 4)) / jnp.maximum(count, 1)
    return mean, count >= min_valid * patch * patch


def routing_targets(
    disparity: jax.Array, valid: jax.Array | None, patch: int, prefix: int
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Key indices (B, h*w, 2) into the joint sequence, their weights (B, h*w, 2)
    and a mask (B, h*w) of left patch tokens whose match lies inside the right view."""
    tok, ok = token_disparity(disparity, valid, patch)
    b, h, w = tok.shape
    col = jnp.arange(w, dtype=jnp.float32) - tok / patch  # right-token column, (B, h, w)
    lo = jnp.floor(col)
    frac = col - lo
    ok &= (col >= 0) & (col <= w - 1)
    lo = jnp.clip(lo.astype(jnp.int32), 0, w - 1)
    hi = jnp.clip(lo + 1, 0, w - 1)
    rows = jnp.arange(h, dtype=jnp.int32)[None, :, None] * w
    n = prefix + h * w  # the right view starts at index n of the joint sequence
    index = jnp.stack([n + prefix + rows + lo, n + prefix + rows + hi], -1)
    weight = jnp.stack([1 - frac, frac], -1)
    return index.reshape(b, h * w, 2), weight.reshape(b, h * w, 2), ok.reshape(b, h * w)


def _left_log_attention(q: jax.Array, k: jax.Array, prefix: int, heads: Any) -> jax.Array:
    """log softmax attention of the left patch queries, (B, heads, h*w, 2N), fp32."""
    n = q.shape[1] // 2
    q = q[:, prefix:n, heads].astype(jnp.float32)
    k = k[:, :, heads].astype(jnp.float32)
    logits = jnp.einsum("bqhd,bkhd->bhqk", q, k) * q.shape[-1] ** -0.5
    return jax.nn.log_softmax(logits, axis=-1)


def _target_log_probs(logp: jax.Array, index: jax.Array) -> jax.Array:
    """log p of each query's two target keys, (B, heads, h*w, 2)."""
    idx = jnp.broadcast_to(index[:, None], (*logp.shape[:3], 2))
    return jnp.take_along_axis(logp, idx, axis=-1)


def attention_aux_loss(
    qk: tuple[jax.Array, jax.Array],
    disparity: jax.Array,
    valid: jax.Array | None,
    patch: int,
    prefix: int,
    head: int = 0,
) -> jax.Array:
    """Cross-entropy of head `head`'s attention from left patch tokens against
    the ground-truth right tokens, averaged over tokens with a target."""
    q, k = qk
    index, weight, ok = routing_targets(disparity, valid, patch, prefix)
    logp = _left_log_attention(q, k, prefix, slice(head, head + 1))
    ce = -(_target_log_probs(logp, index) * weight[:, None]).sum(-1)[:, 0]
    return jnp.sum(jnp.where(ok, ce, 0.0)) / jnp.maximum(ok.sum(), 1)


def routing_mass(
    qk: tuple[jax.Array, jax.Array],
    disparity: jax.Array,
    valid: jax.Array | None,
    patch: int,
    prefix: int,
) -> tuple[jax.Array, jax.Array]:
    """Per head, the mean attention mass that left patch tokens put on their
    ground-truth right tokens, (H,); and chance, 1 / number of keys."""
    q, k = qk
    index, weight, ok = routing_targets(disparity, valid, patch, prefix)
    logp = _left_log_attention(q, k, prefix, slice(None))
    mass = (jnp.exp(_target_log_probs(logp, index)) * weight[:, None]).sum(-1)
    okf = ok[:, None].astype(jnp.float32)
    per_head = (mass * okf).sum((0, 2)) / jnp.maximum(okf.sum((0, 2)), 1)
    return per_head, jnp.asarray(1.0 / k.shape[1])


def capturing(model: Any) -> Any:
    """`model` (an NBS) with its global blocks sowing q and k; same parameters."""
    return model.clone(config=model.config.replace(capture_qk=True))


def captured_qk(
    intermediates: Mapping[str, Any], global_layers: Collection[int]
) -> dict[str, tuple[jax.Array, jax.Array]]:
    """The (q, k) of each of `global_layers` (the encoder's), by block name
    (`block_NN`), in layer order. A scanned encoder sows with a leading scan
    axis, in every layer when its scope varies over the scan: those are split
    into their layers and the local ones dropped."""
    keep = {scan.block_name(i) for i in global_layers}
    found = {}
    for name, node in intermediates["encoder"].items():
        span = scan.segment_span(name)
        sown = node[scan.unit_name(0)] if span else node
        if "attn" not in sown or "qk" not in sown["attn"]:
            continue
        q, k = sown["attn"]["qk"][0]
        if span is None:
            found[name] = (q, k)
        else:
            for step in range(q.shape[0]):
                found[scan.block_name(span[0] + step)] = (q[step], k[step])
    return {name: qk for name, qk in sorted(found.items()) if name in keep}


def aux_weight(config_aux: Any, step: jax.Array) -> jax.Array:
    """`weight`, decayed linearly to `final_weight` over `decay_steps` (0: constant)."""
    weight = jnp.asarray(float(config_aux.weight), jnp.float32)
    if int(config_aux.decay_steps) <= 0:
        return weight
    final = float(config_aux.final_weight)
    frac = jnp.clip(1 - step.astype(jnp.float32) / float(config_aux.decay_steps), 0.0, 1.0)
    return final + (weight - final) * frac
