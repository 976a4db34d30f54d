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
  not store every block's scores. Its backward still stores each key step's
  running (acc, max, sum) for every query block, num_qb * num_kb * qb * D
  floats per head: O(Nq * Nk / block), 10.4 GiB for one global layer of
  ViT-L at 1932x1330. `remat_queries=True` (`model.attention_remat_queries`)
  rematerialises each query block too, so those carries exist for one query
  block at a time (O(Nk * D) per head), for one more attention forward in
  the backward pass; outputs and gradients are unchanged.
- "fused_cpu": the compiled CPU kernel of nbs_jax/kernels (exact, fp32, one
  fused loop over (batch, head, query block) tiles with the whole row of
  keys, AVX-512, AVX2 or NEON by what the CPU has, called through the XLA
  FFI), compiled on first use into a per-user cache. Its backward pass is a
  fused kernel too (FlashAttention-2's: the forward keeps each row's
  logsumexp, from which the backward recomputes the probabilities tile by
  tile). bf16/fp16 inputs are cast to fp32 for the kernel and its result back
  to v's dtype; fp64 inputs run "rows". Without the library (no compiler,
  NBS_KERNELS=off, or not loadable) it runs "rows", with one logged warning.
  CPU only.
- "auto": on CPU the fastest of "fused_cpu" (where the kernel is available),
  "rows" and "xla" (only where its scores are small, so that "auto" stays
  linear in memory), as measured once per CPU and kernel build
  (nbs_jax.kernels.calibration, cached); "xla" on every other platform
  (`lax.platform_dependent`, so a multi-platform `jax.export` carries both;
  the CPU choice is made when tracing).
- "cudnn": `jax.nn.dot_product_attention(implementation="cudnn")`, the
  FlashAttention kernel on NVIDIA GPUs (fp16/bf16 only).
- "pallas_tpu": the Pallas TPU splash-attention kernel
  (`jax.experimental.pallas.ops.tpu.splash_attention`) with its fused
  backward, TPU only.
- "pallas_gpu": the Pallas Triton FlashAttention kernel
  (`jax.experimental.pallas.ops.gpu.attention.mha`), GPU only.

The two Pallas kernels also run on CPU in Pallas interpret mode
(`interpret=True`), which is how the tests check them against "xla"; that
proves the wrappers' layout, padding, masking and scale and the kernels'
arithmetic, not their compilation or speed on the hardware (nothing here was
run on a TPU or GPU).

Serialization and the kernel. A program traced with "fused_cpu" (or "auto"
on CPU where it chose the kernel) holds XLA custom calls to the FFI targets
of `nbs_jax.kernels.TARGET`: it runs only in a process that has registered that
target (import nbs_jax.kernels and call `load()`), and `jax.export` refuses to
serialize it (a custom call without compatibility guarantees). `nbs export`
therefore traces under `nbs_jax.kernels.disabled()`: its "auto" exports "rows"
on CPU, pure JAX, whatever is built; it refuses "fused_cpu". The ONNX export
always uses "xla" and is unaffected.
"""

from __future__ import annotations

import contextlib
import contextvars
import functools
import logging
from collections.abc import Callable, Iterator, Sequence

import jax
import jax.numpy as jnp

from nbs_jax import kernels
from nbs_jax.errors import ConfigError

log = logging.getLogger(__name__)

AttentionFn = Callable[[jax.Array, jax.Array, jax.Array], jax.Array]

IMPLEMENTATIONS = (
    "xla",
    "rows",
    "blocked",
    "auto",
    "fused_cpu",
    "cudnn",
    "pallas_tpu",
    "pallas_gpu",
)

# Kernels XLA cannot partition (Mosaic and Triton custom calls): on a mesh of
# several devices they run per device, inside a shard_map.
PER_DEVICE = ("pallas_tpu", "pallas_gpu")

# The platform each hardware-only implementation needs ("gpu" covers cuda and rocm).
REQUIRED_BACKEND = {"cudnn": "gpu", "pallas_tpu": "tpu", "pallas_gpu": "gpu", "fused_cpu": "cpu"}

# Platforms a program is being lowered for, where the caller says so (export).
_LOWERING: contextvars.ContextVar[tuple[str, ...] | None] = contextvars.ContextVar(
    "nbs_lowering_platforms", default=None
)


def _platform(name: str) -> str:
    name = name.lower()
    return "gpu" if name in ("cuda", "rocm", "gpu") else name


@contextlib.contextmanager
def lowering_for(platforms: Sequence[str]) -> Iterator[None]:
    """Inside, programs are traced for `platforms` (e.g. a `jax.export` for
    ("cpu", "cuda")): the hardware-only implementations check these."""
    token = _LOWERING.set(tuple(_platform(p) for p in platforms))
    try:
        yield
    finally:
        _LOWERING.reset(token)


def target_platforms() -> tuple[str, ...]:
    """The platforms the program being traced will run on: those of
    `lowering_for`, else the platform of the mesh in force (`jax.set_mesh`,
    whose devices may be a TPU topology compiled for from a CPU host), else
    jax's default backend. Never the host's backend alone, when the mesh says
    otherwise."""
    explicit = _LOWERING.get()
    if explicit:
        return explicit
    mesh = jax.sharding.get_abstract_mesh()
    device = None if mesh.empty else mesh.abstract_device
    if device is not None and device.platform:
        return (_platform(device.platform),)
    return (_platform(jax.default_backend()),)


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


def _pad_axis(x: jax.Array, axis: int, size: int) -> jax.Array:
    """x zero-padded at the end of `axis` to `size`."""
    if x.shape[axis] == size:
        return x
    widths = [(0, 0)] * x.ndim
    widths[axis] = (0, size - x.shape[axis])
    return jnp.pad(x, widths)


def _pad_to_multiple(x: jax.Array, axis: int, multiple: int) -> jax.Array:
    return _pad_axis(x, axis, -(-x.shape[axis] // multiple) * multiple)


def blocked_attention(
    q: jax.Array,
    k: jax.Array,
    v: jax.Array,
    *,
    block_size: int = 256,
    remat_queries: bool = False,
) -> jax.Array:
    """Memory-efficient attention (Rabe & Staats 2021; FlashAttention's online softmax).

    `remat_queries`: rematerialise each query block in the backward pass (see
    the module docstring)."""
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

    if remat_queries:
        # The outer loop then saves only each query block; its key loop's
        # carries are rebuilt (and freed) one query block at a time.
        query_block = jax.checkpoint(query_block)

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


_warned_fallback = False


def _fused_or_rows(q: jax.Array, k: jax.Array, v: jax.Array, block_size: int) -> jax.Array:
    """The kernel where it can run, else "rows" (warned once per process)."""
    global _warned_fallback
    if not kernels.available():
        if not _warned_fallback:
            _warned_fallback = True
            log.warning(
                "attention 'fused_cpu': the kernel is not available (%s); running 'rows'",
                kernels.unavailable_reason(),
            )
        return rows_attention(q, k, v, block_size=block_size)
    if jnp.float64 in (q.dtype, k.dtype, v.dtype):  # the kernel would lose precision
        return rows_attention(q, k, v, block_size=block_size)
    dtype = v.dtype
    q, k, v = (x.astype(jnp.float32) for x in (q, k, v))
    return kernels.fused_attention(q, k, v).astype(dtype)


def fused_cpu_attention(
    q: jax.Array, k: jax.Array, v: jax.Array, *, block_size: int = 256
) -> jax.Array:
    """The compiled CPU kernel (nbs_jax.kernels), forward and backward, or
    "rows" without it (see the module docstring). `block_size` is that of
    "rows", for the fallback; the kernel's own blocks are its defaults. CPU
    only (checked at trace time)."""
    _require_backend("fused_cpu")
    return _fused_or_rows(q, k, v, block_size)


def auto_attention(q: jax.Array, k: jax.Array, v: jax.Array, *, block_size: int = 256) -> jax.Array:
    """On CPU the fastest of "fused_cpu", "rows" and "xla" as measured on this
    CPU (nbs_jax.kernels.calibration; "xla" only for small scores), "rows"
    inside `kernels.disabled()`; "xla" on every other platform. Chosen at
    lowering."""
    from nbs_jax.kernels import calibration

    cpu = functools.partial(rows_attention, block_size=block_size)
    # The CPU branch is traced for every platform: measure only where it runs.
    if "cpu" in target_platforms() and not kernels.is_disabled():
        choice = calibration.choose(q.shape, k.shape)
        if choice == "fused_cpu":
            cpu = functools.partial(_fused_or_rows, block_size=block_size)
        elif choice == "xla":
            cpu = xla_attention
    return jax.lax.platform_dependent(q, k, v, cpu=cpu, default=xla_attention)


def cudnn_attention(q: jax.Array, k: jax.Array, v: jax.Array) -> jax.Array:
    return jax.nn.dot_product_attention(q, k, v, implementation="cudnn")


def _require_backend(name: str) -> None:
    """Raises ConfigError unless every platform the program is lowered for
    (`target_platforms`) is the one `name` needs."""
    platforms = target_platforms()
    if any(p != REQUIRED_BACKEND[name] for p in platforms):
        hint = "" if name == "fused_cpu" else (
            f" (pass interpret=True to {name}_attention to emulate it on CPU)"
        )  # fmt: skip
        raise ConfigError(
            f"model.attention={name!r} needs a {REQUIRED_BACKEND[name].upper()}; the program "
            f"is lowered for {', '.join(platforms)}{hint}"
        )


# The TPU kernel's key blocks must be multiples of its 128 lanes, and so must
# the padded sequence (blocks divide it).
TPU_LANES = 128


def _tpu_block(n: int, block_size: int) -> int:
    """The largest multiple of 128 up to `block_size` whose padding of `n`
    tokens adds at most 1/32 of the tokens to the 128-aligned length: big
    blocks run the kernel faster, padding costs FLOPs that grow with its
    square (NBS-L at 966x546: a view's 2696 tokens take 256-blocks (2816), a
    pair's 5392 take 512-blocks (5632, not 5504: 43 x 128))."""
    aligned = -(-n // TPU_LANES) * TPU_LANES
    for block in range(min(block_size, aligned), 0, -TPU_LANES):
        if 32 * (-(-n // block) * block - aligned) <= aligned:
            return block
    raise AssertionError("the 128 block always fits")


def pallas_tpu_attention(
    q: jax.Array,
    k: jax.Array,
    v: jax.Array,
    *,
    block_size: int = 512,
    interpret: bool = False,
) -> jax.Array:
    """The Pallas TPU splash-attention kernel on (B, N, H, D) inputs, with
    its fused backward (one kernel for dQ, dK and dV).

    Splash rather than `pallas.ops.tpu.flash_attention`: flash's backward is
    two kernels (dK/dV, then dQ) that each recompute the scores, 14 FLOPs per
    (B, H, Lq, Lk, D) against the fused kernel's 10, which is 4/18 of the
    attention's training FLOPs (forward 4 + remat's forward 4 + backward).

    The kernel wants (H, N, D) per example (vmapped over B), blocks that are
    multiples of 128 and divide the sequence, and queries scaled beforehand.
    So queries and keys are padded with zeros to a multiple of the block (at
    most `block_size`, a multiple of 128; NBS's 2 * (1 + R + h * w) tokens are
    never one), padded keys are masked out through segment ids (real keys
    segment 0, padded ones 1, every query 0) and padded query rows are cut
    off; a head_dim above 128 that is not a multiple of it is zero-padded
    (zeros change no logit and add output columns that are cut off). The scale
    is head_dim**-0.5 of the real head_dim.

    `interpret=True` runs the kernel in Pallas TPU interpret mode, which
    works on CPU; without it, a program lowered for anything but a TPU raises
    a ConfigError (checked at trace time against `target_platforms()`: a mesh
    of TPU topology devices on a CPU host compiles the real kernel through
    Mosaic).
    """
    from jax.experimental.pallas.ops.tpu.splash_attention import (
        splash_attention_kernel as splash,
    )
    from jax.experimental.pallas.ops.tpu.splash_attention import (
        splash_attention_mask as splash_mask,
    )

    if block_size % TPU_LANES:
        raise ConfigError(f"pallas_tpu block_size must be a multiple of 128, got {block_size}")
    if not interpret:
        _require_backend("pallas_tpu")
    b, nq, h, d = q.shape
    nk = k.shape[1]
    block_q, block_k = _tpu_block(nq, block_size), _tpu_block(nk, block_size)
    lq, lk = -(-nq // block_q) * block_q, -(-nk // block_k) * block_k
    dp = d if d <= TPU_LANES else -(-d // TPU_LANES) * TPU_LANES
    blocks = splash.BlockSizes(
        block_q=block_q,
        block_kv=block_k,
        block_kv_compute=block_k,
        block_q_dkv=block_q,
        block_kv_dkv=block_k,
        block_kv_dkv_compute=block_k,
        use_fused_bwd_kernel=True,
    )
    kernel = splash.make_splash_mha(
        splash_mask.MultiHeadMask([splash_mask.FullMask((lq, lk))] * h),
        block_sizes=blocks,
        head_shards=1,
        q_seq_shards=1,
        interpret=interpret,
    )
    segment_ids = None
    if lk != nk:
        segment_ids = splash.SegmentIds(
            q=jnp.zeros((lq,), jnp.int32), kv=(jnp.arange(lk) >= nk).astype(jnp.int32)
        )

    q = q * jnp.asarray(d**-0.5, q.dtype)
    q, k, v = (x.swapaxes(1, 2) for x in (q, k, v))  # (B, H, N, D)
    q = _pad_axis(_pad_axis(q, 2, lq), 3, dp)
    k = _pad_axis(_pad_axis(k, 2, lk), 3, dp)
    v = _pad_axis(_pad_axis(v, 2, lk), 3, dp)
    out = jax.vmap(lambda q, k, v: kernel(q, k, v, segment_ids=segment_ids))(q, k, v)
    return out[:, :, :nq, :d].swapaxes(1, 2)


def pallas_gpu_attention(
    q: jax.Array,
    k: jax.Array,
    v: jax.Array,
    *,
    block_size: int = 128,
    backward_block_size: int = 32,
    interpret: bool = False,
) -> jax.Array:
    """The Pallas Triton FlashAttention kernel (`pallas.ops.gpu.attention.mha`).

    It takes (B, N, H, D) as it is; the head_dim is padded to a power of two
    inside the kernel. Sequences must be multiples of the blocks, so queries
    and keys are both padded with zeros to one length, a multiple of the
    forward block (`block_size`, a power of two, capped at the length rounded
    up to a power of two and at least 16, Triton's smallest dot). Padded keys
    are masked out with the kernel's segment ids (real tokens 0, padding 1);
    its segment ids are shared by queries and keys, so query padding rows get
    1 too and attend only to the zero padding, and are cut off. That sharing
    is also why the key length must not be shorter than the query length
    (self-attention, as in the model, always qualifies). The scale is
    head_dim**-0.5, the kernel's `sm_scale`; gradients are the library's
    Triton backward kernel (blocks of `backward_block_size`).

    `interpret=True` runs it in Pallas interpret mode, which works on CPU;
    without it, a program lowered for anything but a GPU raises a ConfigError
    (checked at trace time against `target_platforms()`). On a GPU, fp32 inputs go through
    the kernel's default-precision dots, which Triton may run as TF32.
    """
    from jax.experimental.pallas.ops.gpu import attention as gpu_flash

    if block_size < 16 or block_size & (block_size - 1):
        raise ConfigError(f"pallas_gpu block_size must be a power of two >= 16, got {block_size}")
    if not interpret:
        _require_backend("pallas_gpu")
    b, nq, h, d = q.shape
    nk = k.shape[1]
    if nk < nq:
        raise ValueError(f"pallas_gpu needs at least as many keys as queries, got {nk} < {nq}")
    block = min(block_size, max(16, 1 << (nk - 1).bit_length()))
    length = -(-nk // block) * block
    back = min(backward_block_size, block)
    q, k, v = (_pad_axis(x, 1, length) for x in (q, k, v))
    segment_ids = None
    if length != nk:
        segment_ids = jnp.broadcast_to((jnp.arange(length) >= nk).astype(jnp.int32), (b, length))
    out = gpu_flash.mha(
        q,
        k,
        v,
        segment_ids,
        sm_scale=d**-0.5,
        block_sizes=gpu_flash.BlockSizes(
            block_q=block,
            block_k=block,
            block_q_dkv=back,
            block_kv_dkv=back,
            block_q_dq=back,
            block_kv_dq=back,
        ),
        interpret=interpret,
    )
    return out[:, :nq]


# name -> (function, the config settings it takes). The Pallas kernels keep
# their libraries' tiles (128; `block_size` is tuned for the pure-JAX loops on
# CPU), and only "blocked" stores per-block carries for `remat_queries` to drop
# ("rows" rematerialises every tile).
_TABLE: dict[str, tuple[Callable[..., jax.Array], tuple[str, ...]]] = {
    "xla": (xla_attention, ()),
    "rows": (rows_attention, ("block_size",)),
    "blocked": (blocked_attention, ("block_size", "remat_queries")),
    "auto": (auto_attention, ("block_size",)),
    "fused_cpu": (fused_cpu_attention, ("block_size",)),
    "cudnn": (cudnn_attention, ()),
    "pallas_tpu": (pallas_tpu_attention, ()),
    "pallas_gpu": (pallas_gpu_attention, ()),
}
assert tuple(_TABLE) == IMPLEMENTATIONS


def get_attention(name: str, block_size: int = 256, remat_queries: bool = False) -> AttentionFn:
    """The implementation `name`, with the settings it takes."""
    if name not in _TABLE:
        raise ConfigError(f"model.attention must be one of {IMPLEMENTATIONS}, got {name!r}")
    fn, takes = _TABLE[name]
    settings = {"block_size": block_size, "remat_queries": remat_queries}
    return functools.partial(fn, **{k: settings[k] for k in takes}) if takes else fn


def fold_views(x: jax.Array, joint: bool) -> jax.Array:
    """(B, V, N, ...) -> the layout of a scope: views folded into the sequence,
    (B, V N, ...), for a global (`joint`) layer, or into the batch, (B V, N, ...),
    for a local one."""
    b, views, n, *rest = x.shape
    return x.reshape((b, views * n, *rest) if joint else (b * views, n, *rest))


def attend_views(
    attend: AttentionFn, q: jax.Array, k: jax.Array, v: jax.Array, *, joint: bool
) -> jax.Array:
    """`attend` on (B, V, N, H, hd) q and (B, V, M, H, hd) k, v in the scope
    `joint` chooses; returns q's shape."""
    return attend(*(fold_views(t, joint) for t in (q, k, v))).reshape(q.shape)
