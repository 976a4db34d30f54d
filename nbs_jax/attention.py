"""Scaled dot-product attention, interchangeable implementations.

All take q, k, v shaped (batch, length, heads, head_dim) and return the same
shape. They agree numerically, forward and backward (tests/test_attention.py):

- "xla": the textbook einsum + softmax. Materialises (B, H, Nq, Nk) scores.
  It is the reference, the graph the ONNX export converts, and the one whose
  FLOPs XLA's cost analysis counts (the others loop, and XLA counts a loop
  body once).
- "rows": a loop over (batch * head, query block) tiles, each with its full row
  of keys and the same arithmetic as "xla". Exact, and no (Nq, Nk) buffer is
  ever allocated; meant for CPU (`benchmarks/model_cost.py --breakdown` times
  every implementation on NBS-L's local and global shapes).
- "blocked": online softmax over key blocks inside a loop over query blocks,
  in pure JAX. Peak memory is O(Nq_block * Nk_block) per head instead of
  O(Nq * Nk); the key step is rematerialised so that its backward pass does
  not store every block's scores.
- "auto": "rows" when lowered for CPU, "xla" elsewhere (`lax.platform_dependent`,
  so a multi-platform `jax.export` carries both).
- "cudnn": `jax.nn.dot_product_attention(implementation="cudnn")`, the
  FlashAttention kernel on NVIDIA GPUs (fp16/bf16 only).
"""

from __future__ import annotations

import functools
from collections.abc import Callable

import jax
import jax.numpy as jnp

from nbs_jax.errors import ConfigError

AttentionFn = Callable[[jax.Array, jax.Array, jax.Array], jax.Array]

IMPLEMENTATIONS = ("xla", "rows", "blocked", "auto", "cudnn")


def xla_attention(q: jax.Array, k: jax.Array, v: jax.Array) -> jax.Array:
    # Heads-major layout, a max-shifted exp, and normalisation after the PV
    # product (N*D divisions instead of N*N): about 3x faster on XLA CPU than
    # jax.nn.softmax between two einsums (benchmarks/model_cost.py).
    q, k, v = (x.swapaxes(1, 2) for x in (q, k, v))  # (B, H, N, D)
    scale = q.shape[-1] ** -0.5
    logits = jnp.einsum("bhqd,bhkd->bhqk", q * jnp.asarray(scale, q.dtype), k)
    # fp32 exponentials: bf16/fp16 lose too much at long sequences.
    logits = logits.astype(jnp.float32)
    # The shift cancels in the ratio, so it needs no gradient.
    logits = logits - jax.lax.stop_gradient(logits.max(axis=-1, keepdims=True))
    weights = jnp.exp(logits)
    out = jnp.einsum("bhqk,bhkd->bhqd", weights.astype(v.dtype), v).astype(jnp.float32)
    out = out / weights.sum(axis=-1, keepdims=True)
    return out.astype(v.dtype).swapaxes(1, 2)


def _pad_to_multiple(x: jax.Array, axis: int, multiple: int) -> jax.Array:
    pad = -x.shape[axis] % multiple
    if pad == 0:
        return x
    widths = [(0, 0)] * x.ndim
    widths[axis] = (0, pad)
    return jnp.pad(x, widths)


def blocked_attention(
    q: jax.Array, k: jax.Array, v: jax.Array, *, block_size: int = 256
) -> jax.Array:
    """Memory-efficient attention (Rabe & Staats 2021; FlashAttention's online softmax)."""
    b, nq, h, d = q.shape
    nk = k.shape[1]
    qb = min(block_size, nq)
    kb = min(block_size, nk)
    scale = d**-0.5

    q, k, v = (x.swapaxes(1, 2) for x in (q, k, v))  # (B, H, N, D)
    q = _pad_to_multiple(q * jnp.asarray(scale, q.dtype), 2, qb)
    k = _pad_to_multiple(k, 2, kb)
    v = _pad_to_multiple(v, 2, kb)
    num_qb, num_kb = q.shape[2] // qb, k.shape[2] // kb
    # (num_blocks, B, H, block, D): scan/map over the leading axis.
    qblocks = q.reshape(b, h, num_qb, qb, d).transpose(2, 0, 1, 3, 4)
    kblocks = k.reshape(b, h, num_kb, kb, d).transpose(2, 0, 1, 3, 4)
    vblocks = v.reshape(b, h, num_kb, kb, d).transpose(2, 0, 1, 3, 4)
    key_valid = (jnp.arange(num_kb * kb) < nk).reshape(num_kb, kb)

    def query_block(qblk):
        # Remat the key step: backward recomputes each block's scores instead of
        # storing all of them, which would rebuild the full score matrix.
        @jax.checkpoint
        def key_step(carry, xs):
            acc, row_max, row_sum = carry  # (B,H,qb,D), (B,H,qb,1), (B,H,qb,1), all f32
            kblk, vblk, valid = xs
            s = jnp.einsum("bhqd,bhkd->bhqk", qblk, kblk).astype(jnp.float32)
            s = jnp.where(valid, s, -jnp.inf)
            new_max = jnp.maximum(row_max, s.max(axis=-1, keepdims=True))
            correction = jnp.exp(row_max - new_max)
            p = jnp.exp(s - new_max)
            row_sum = row_sum * correction + p.sum(axis=-1, keepdims=True)
            pv = jnp.einsum("bhqk,bhkd->bhqd", p.astype(vblk.dtype), vblk)
            acc = acc * correction + pv.astype(jnp.float32)
            return (acc, new_max, row_sum), None

        init = (
            jnp.zeros((b, h, qb, d), jnp.float32),
            jnp.full((b, h, qb, 1), -jnp.inf, jnp.float32),
            jnp.zeros((b, h, qb, 1), jnp.float32),
        )
        (acc, _, row_sum), _ = jax.lax.scan(key_step, init, (kblocks, vblocks, key_valid))
        return (acc / row_sum).astype(v.dtype)

    if q.dtype == v.dtype:
        # In place: block i of the result overwrites block i of q. A lax.map
        # would stack the results into a zero-initialised buffer, which
        # XLA:CPU's scheduler allocates at the start of the program, one per
        # layer, all held at once (8 GiB of them for ViT-L at 3840x2160).
        def step(i, blocks):
            return blocks.at[i].set(query_block(blocks[i]))

        out = jax.lax.fori_loop(0, num_qb, step, qblocks)  # (num_qb, B, H, qb, D)
    else:
        out = jax.lax.map(query_block, qblocks)
    out = out.transpose(1, 2, 0, 3, 4).reshape(b, h, num_qb * qb, d)[:, :, :nq]
    return out.swapaxes(1, 2)


def rows_attention(q: jax.Array, k: jax.Array, v: jax.Array, *, block_size: int = 256) -> jax.Array:
    """Exact attention one (batch * head, query block) tile at a time.

    Each step is xla_attention's arithmetic on a (block, Nk) tile, with the
    softmax over the whole row of keys, so nothing is rescaled (unlike
    "blocked") and no (Nq, Nk) buffer exists: the tile stays in cache, and the
    step's temporaries are the same few MB on every iteration instead of
    hundreds of MB allocated and freed per call. The step is rematerialised:
    the backward pass recomputes its tile instead of storing all of them,
    which would rebuild the full score matrix.
    """
    b, nq, h, d = q.shape
    if nq <= block_size:  # one block: the loop would only add overhead
        return xla_attention(q, k, v)
    # `block_size` is the largest block; equal blocks rounded up to 8 rows pad
    # NBS-L's 2696 and 5392 tokens by 1 % instead of 4 % (blocks of 256).
    num_qb = -(-nq // block_size)
    qb = -(-nq // num_qb)
    qb += -qb % 8
    scale = jnp.asarray(d**-0.5, q.dtype)
    q, k, v = (x.swapaxes(1, 2).reshape(b * h, -1, d) for x in (q, k, v))  # (B*H, N, D)
    # Padded query rows attend like any other and are cut off at the end;
    # keys are never padded, so no mask is needed.
    q = _pad_to_multiple(q * scale, 1, qb)
    num_qb = q.shape[1] // qb
    q = q.reshape(b * h, num_qb, qb, d)

    def one_head(args: tuple[jax.Array, jax.Array, jax.Array]) -> jax.Array:
        q_head, k_head, v_head = args  # (num_qb, qb, D), (Nk, D), (Nk, D)

        @jax.checkpoint
        def one_block(q_block: jax.Array) -> jax.Array:  # (qb, D) -> (qb, D)
            s = jnp.einsum("qd,kd->qk", q_block, k_head).astype(jnp.float32)
            # The shift cancels in the ratio, so it needs no gradient.
            s = s - jax.lax.stop_gradient(s.max(axis=-1, keepdims=True))
            p = jnp.exp(s)
            out = jnp.einsum("qk,kd->qd", p.astype(v_head.dtype), v_head).astype(jnp.float32)
            return (out / p.sum(axis=-1, keepdims=True)).astype(v_head.dtype)

        return jax.lax.map(one_block, q_head)

    if q.dtype == v.dtype:  # in place, as in blocked_attention (no hoisted zero stack)

        def step(i, out):
            return out.at[i].set(one_head((out[i], k[i], v[i])))

        out = jax.lax.fori_loop(0, b * h, step, q)  # (B*H, num_qb, qb, D)
    else:
        out = jax.lax.map(one_head, (q, k, v))
    out = out.reshape(b, h, num_qb * qb, d)[:, :, :nq]
    return out.swapaxes(1, 2)


def auto_attention(q: jax.Array, k: jax.Array, v: jax.Array, *, block_size: int = 256) -> jax.Array:
    """ "rows" on CPU, "xla" on every other platform, chosen at lowering."""
    return jax.lax.platform_dependent(
        q,
        k,
        v,
        cpu=functools.partial(rows_attention, block_size=block_size),
        default=xla_attention,
    )


def cudnn_attention(q: jax.Array, k: jax.Array, v: jax.Array) -> jax.Array:
    return jax.nn.dot_product_attention(q, k, v, implementation="cudnn")


def get_attention(name: str, block_size: int = 256) -> AttentionFn:
    if name == "xla":
        return xla_attention
    if name == "rows":
        return functools.partial(rows_attention, block_size=block_size)
    if name == "blocked":
        return functools.partial(blocked_attention, block_size=block_size)
    if name == "auto":
        return functools.partial(auto_attention, block_size=block_size)
    if name == "cudnn":
        return cudnn_attention
    raise ConfigError(f"model.attention must be one of {IMPLEMENTATIONS}, got {name!r}")
