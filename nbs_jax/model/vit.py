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

`scan_layers` runs the layers as one `nn.scan` over single blocks
(nbs_jax.model.scan, which also converts parameters between the layouts):
XLA compiles one block instead of 24, and on backends that drop remat's
barriers in unrolled code (XLA:CPU) the scan keeps them. A scanned block's
scope is a per-step flag (a `lax.cond` between the local and the global
attention, which share every parameter), and the decoder's layers are
written into a carried buffer. The network and its outputs are the same.

Under mesh rules that shard the token axis ('length', `mesh.sequence > 1`),
the tokens of each view are padded to a multiple of the shard count and split
over devices in every layer, and attention runs on query shards against
gathered keys (nbs_jax.model.sequence_parallel). Otherwise nothing changes.

Options for models trained from scratch (all off by default, so the paper's
configs stay DINOv2-faithful; see `AttentionOptions`): mimetic q/k/v/out
initialisation, QK-norm, 2D axial RoPE, and the init scale of the positional
grid and the view embedding. With DINOv2 weights none of them is needed.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from nbs_jax.errors import ConfigError, InputError
from nbs_jax.model import sequence_parallel
from nbs_jax.model.pos_embed import resample_grid
from nbs_jax.model.scan import LAYERS_AXIS, Segment, block_name, scan_segments, unit_name
from nbs_jax.ops.attention import get_attention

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


def _logical(init, axes):
    return nn.with_logical_partitioning(init, axes)


def _dense_init():
    return nn.initializers.truncated_normal(0.02)


@dataclass(frozen=True)
class AttentionOptions:
    """Attention options for models trained from scratch. All off by default:
    with DINOv2 weights (the paper's configs) none is needed, and each changes
    the network. Use them when no pretrained encoder is loaded (`nbs demo`,
    ablations); `benchmarks/matching_ladder.py` measures each.

    Attributes:
      mimetic_qk: alpha > 0 initialises W_q = W_k = sqrt(alpha) O (+ the usual
        0.02 noise, drawn independently), with O one random orthogonal (D, D)
        matrix split over the heads, so sum_h W_q^h W_k^h^T = alpha I: attention
        starts as a softmax over token similarity (Trockman & Kolter 2023).
      mimetic_vo: beta != 0 initialises W_v = sqrt(|beta|) O', W_o = -sign(beta)
        sqrt(|beta|) O'^T, so sum_h W_v^h W_o^h = -beta I (pretrained ViTs show
        beta > 0, the paper's figure).
      qk_norm: LayerNorm with a learnable gain over head_dim on q and k (ViT-22B,
        Depth Anything 3), which bounds |logit| by sqrt(head_dim) * gain^2.
      rope: 2D axial rotary embedding on the q and k of patch tokens, cls and
        registers unrotated (DINOv3 / CroCo style): coordinates normalised to
        [-1, 1] per axis, periods rope_base^(4i / head_dim). Both views use the
        same coordinates, so a joint layer sees a left-right pair's offset.
      rope_values: with rope, also rotate each value by its key's position and
        each attention output back by its query's position (RoPE on values and
        outputs), so output_i = sum_j p_ij R(x_j - x_i) v_j: what a token reads
        carries the offset it read from, linearly in the attention weights. A
        stereo model trained from scratch otherwise has to learn disparity as
        the difference of two learnt absolute position codes. Use it with
        rope for models without pretraining; no pretrained ViT has it.
      capture_qk: sow the (post-RoPE, post-norm) q and k of global blocks into
        the "intermediates" collection, for the attention auxiliary loss and
        the routing diagnostic. Adds no parameter.
      remat_queries: not a network option (outputs and gradients are the
        same): `model.attention_remat_queries`, "blocked" attention's
        backward-pass memory (nbs_jax.ops.attention.blocked_attention).
    """

    mimetic_qk: float = 0.0
    mimetic_vo: float = 0.0
    qk_norm: bool = False
    rope: bool = False
    rope_base: float = 100.0
    rope_values: bool = False
    capture_qk: bool = False
    remat_queries: bool = False


def _orthogonal_heads(key: jax.Array, width: int, num_heads: int, scale: float) -> jax.Array:
    """sqrt(scale) * a random orthogonal (D, D) matrix as (D, H, hd)."""
    o = jax.nn.initializers.orthogonal()(key, (width, width), jnp.float32)
    return jnp.sqrt(scale) * o.reshape(width, num_heads, width // num_heads)


def _plus_dense_init(base: jax.Array):
    """An initializer returning `base` plus the default 0.02 truncated normal."""

    def init(key, shape, dtype=jnp.float32):
        return (base.reshape(shape) + _dense_init()(key, shape, dtype)).astype(dtype)

    return init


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
    (views are contiguous in both the local and the global layout)."""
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


def pos_grid_init(kind: str, std: float) -> nn.initializers.Initializer:
    if kind == "normal":
        return nn.initializers.normal(std)
    if kind == "sincos":

        def init(key, shape, dtype=jnp.float32):
            del key
            return jnp.asarray(std * sincos_grid(shape[0], shape[-1]), dtype)

        return init
    raise ConfigError(f"model.init.pos_embed must be 'normal' or 'sincos', got {kind!r}")


class HeadProjection(nn.Module):
    """x (..., D) -> (..., H, hd), kernel (D, H, hd).

    Explicit params instead of nn.DenseGeneral, which initialises its kernel
    flattened to 2-D, so a 3-axis logical sharding cannot be applied at init.
    """

    num_heads: int
    head_dim: int
    dtype: jnp.dtype = jnp.float32
    kernel_init: nn.initializers.Initializer = _dense_init()

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        kernel = self.param(
            "kernel",
            _logical(self.kernel_init, ("embed", "heads", "head_dim")),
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
    kernel_init: nn.initializers.Initializer = _dense_init()

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        kernel = self.param(
            "kernel",
            _logical(self.kernel_init, ("heads", "head_dim", "embed")),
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
    options: AttentionOptions = AttentionOptions()
    capture: bool = False  # sow q and k (global blocks with options.capture_qk)
    # With a traced scope, rematerialise the attention core: a lax.cond keeps
    # the residuals of both scopes, (2B, H, N, N) and (B, H, 2N, 2N) scores in
    # every layer (a scanned ViT-L step at 966x546 without remat: 85.7 GiB of
    # temporaries, 48.5 unrolled), so only q, k and v are kept and the taken
    # scope is recomputed (20.9 GiB). Block sets it unless its own remat
    # already recomputes the attention.
    remat_scope: bool = False

    def _inits(self, width: int) -> dict[str, nn.initializers.Initializer]:
        """Kernel initializers; the mimetic ones share one orthogonal draw between
        q and k (and v and out), which per-parameter keys cannot give."""
        inits = dict.fromkeys(("query", "key", "value", "out"), _dense_init())
        opts = self.options
        if not self.is_initializing() or not (opts.mimetic_qk or opts.mimetic_vo):
            return inits
        h = self.num_heads
        key_qk, key_vo = jax.random.split(self.make_rng("params"))
        if opts.mimetic_qk:
            base = _orthogonal_heads(key_qk, width, h, opts.mimetic_qk)
            inits["query"] = inits["key"] = _plus_dense_init(base)
        if opts.mimetic_vo:
            beta = opts.mimetic_vo
            base = _orthogonal_heads(key_vo, width, h, abs(beta))
            inits["value"] = _plus_dense_init(base)
            inits["out"] = _plus_dense_init(-jnp.sign(beta) * base.transpose(1, 2, 0))
        return inits

    @nn.compact
    def __call__(
        self,
        x: jax.Array,
        rope: tuple[jax.Array, jax.Array] | None = None,
        tokens: int | None = None,
        joint: bool | jax.Array = False,
        views: bool = False,
    ) -> jax.Array:
        """x: (B, L, D), the layout choosing the scope (a local layer folds
        views into B, a global one into L). With `views`, x is (B, V, N, D)
        and `joint` chooses the scope; it may then be a traced boolean (a
        scanned layer whose scope varies over the scan), and both scopes are
        compiled under a `lax.cond`. With `tokens` (sequence parallelism), x
        is (B, V, N', D) with N' the padded, sharded tokens of a view and
        `tokens` its real ones."""
        width = x.shape[-1]
        head_dim = width // self.num_heads
        inits = self._inits(width)
        q, k, v = (
            HeadProjection(self.num_heads, head_dim, self.dtype, inits[n], name=n)(x)
            for n in ("query", "key", "value")
        )
        if self.options.qk_norm:
            q = layer_norm(self.dtype, "query_norm", use_bias=False)(q)
            k = layer_norm(self.dtype, "key_norm", use_bias=False)(k)
        if rope is not None:
            q, k = apply_rope(q, *rope), apply_rope(k, *rope)
        attend = get_attention(self.attention, self.block_size, self.options.remat_queries)
        if tokens is None and not views:
            if self.capture:
                self.sow("intermediates", "qk", (q, k))
            axes = ("batch", "length", "heads", "head_dim")
        else:
            if self.capture:  # the unsharded global layout's (B, V N, H, hd)
                b, nviews, n, h, hd = q.shape
                real = n if tokens is None else tokens
                self.sow("intermediates", "qk", tuple(
                    t[:, :, :real].reshape(b, nviews * real, h, hd) for t in (q, k)
                ))  # fmt: skip
            if tokens is None:
                scoped = functools.partial(fold_views, attend)
            else:
                scoped = functools.partial(sequence_parallel.attention, attend, tokens=tokens)
            attend = scope_switch(scoped, joint)
            if self.remat_scope and isinstance(joint, jax.Array):
                attend = jax.checkpoint(attend, prevent_cse=False)
            axes = sequence_parallel.QKV_AXES
        if rope is not None and self.options.rope_values:
            out = relative_value_attention(attend, q, k, v, *rope)
        else:
            out = attend(q, k, v)
        out = nn.with_logical_constraint(out, axes)
        return HeadOutput(width, self.dtype, inits["out"], name="out")(out)


def fold_views(
    attend: Callable[..., jax.Array], q: jax.Array, k: jax.Array, v: jax.Array, *, joint: bool
) -> jax.Array:
    """`attend` on (B, V, N, H, hd) q, k, v: views folded into the sequence
    (`joint`, a global layer) or into the batch (a local one)."""
    b, views, n, h, hd = q.shape
    shape = (b, views * n, h, hd) if joint else (b * views, n, h, hd)
    return attend(*(t.reshape(shape) for t in (q, k, v))).reshape(q.shape)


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


def layer_norm(dtype, name: str, use_bias: bool = True) -> nn.LayerNorm:
    return nn.LayerNorm(
        epsilon=1e-6,
        dtype=dtype,
        use_bias=use_bias,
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
    """Pre-norm transformer block with LayerScale; `is_global` picks the attention
    scope. `is_global=None`: the scope is the call's `joint`, which may be traced
    (one scanned body for local and global layers)."""

    num_heads: int
    mlp_dim: int
    is_global: bool | None
    attention: str = "xla"
    block_size: int = 256
    layerscale_init: float = 1e-5
    dtype: jnp.dtype = jnp.float32
    options: AttentionOptions = AttentionOptions()
    # Real tokens per view when x holds them padded and sharded over the
    # sequence axis (nbs_jax.model.sequence_parallel); None: unsharded.
    seq_tokens: int | None = None
    # The policy that `block_class` rematerialises this block under (None: not
    # rematerialised), so a traced scope is recomputed only where it would be
    # saved otherwise (Attention.remat_scope).
    remat_policy: str | None = None

    @nn.compact
    def __call__(
        self,
        x: jax.Array,
        rope: tuple[jax.Array, jax.Array] | None = None,
        joint: jax.Array | None = None,
    ) -> jax.Array:
        b, v, n, d = x.shape
        y = layer_norm(self.dtype, "norm1")(x)
        attn = Attention(
            self.num_heads,
            self.attention,
            self.block_size,
            self.dtype,
            self.options,
            # A dynamic scope sows every layer; routing.captured_qk keeps the global ones.
            capture=self.options.capture_qk and self.is_global is not False,
            remat_scope=self.remat_policy in (None, "dots_saveable"),
            name="attn",
        )
        if self.is_global is not None:
            joint = self.is_global
        elif joint is None:
            raise ValueError("Block(is_global=None) needs the call's `joint`")
        if self.seq_tokens is None and self.is_global is not None:
            y = y.reshape(b, v * n, d) if self.is_global else y.reshape(b * v, n, d)
            y = attn(y, rope).reshape(b, v, n, d)
        else:
            y = attn(y, rope, tokens=self.seq_tokens, joint=joint, views=True)
        x = x + LayerScale(self.layerscale_init, name="ls1")(y)
        y = Mlp(self.mlp_dim, self.dtype, name="mlp")(layer_norm(self.dtype, "norm2")(x))
        x = x + LayerScale(self.layerscale_init, name="ls2")(y)
        return nn.with_logical_constraint(x, ("batch", "view", "length", "embed"))


def block_class(remat: bool, policy: str, in_scan: bool) -> type[nn.Module]:
    """`Block`, rematerialised under `policy` when `remat`."""
    if not remat:
        return Block
    # Inside a scan the forward and the recomputing backward are separate
    # loops, so CSE cannot merge them and the barrier would only cost time.
    return nn.remat(Block, policy=checkpoint_policy(policy), prevent_cse=not in_scan)


class _Unit(nn.Module):
    """One scan step: a block, global when `is_global`, or, when that is None
    (the scope varies over the scan), when the step's `joint` says so. The
    carry is the tokens and the taps, (K + 1, B, V, N, D): the block's output
    is written to tap `slot`, the last one a scratch slot for layers that no
    one reads, so the scan exposes any layer. With `remat` the block is
    rematerialised as in the unrolled stack, so both layouts save the same
    residuals (the taps are only written: their gradient needs no residual)."""

    is_global: bool | None
    num_heads: int
    mlp_dim: int
    attention: str = "xla"
    block_size: int = 256
    layerscale_init: float = 1e-5
    remat: bool = False
    remat_policy: str = "nothing_saveable"
    dtype: jnp.dtype = jnp.float32
    options: AttentionOptions = AttentionOptions()
    seq_tokens: int | None = None  # see Block

    @nn.compact
    def __call__(
        self,
        carry: tuple[jax.Array, jax.Array],
        rope: tuple[jax.Array, jax.Array] | None,
        step: tuple[jax.Array, jax.Array],
    ) -> tuple[tuple[jax.Array, jax.Array], None]:
        x, taps = carry
        joint, slot = step
        x = block_class(self.remat, self.remat_policy, in_scan=True)(
            self.num_heads,
            self.mlp_dim,
            is_global=self.is_global,
            attention=self.attention,
            block_size=self.block_size,
            layerscale_init=self.layerscale_init,
            dtype=self.dtype,
            options=self.options,
            seq_tokens=self.seq_tokens,
            remat_policy=self.remat_policy if self.remat else None,
            name=unit_name(0),
        )(x, rope, None if self.is_global is not None else joint)
        return (x, jax.lax.dynamic_update_index_in_dim(taps, x, slot, 0)), None


class Encoder(nn.Module):
    """DINOv2-with-registers ViT over V views. Returns the final-normed tokens of
    the requested layers, each (B, V, N, D) with N = 1 + registers + h*w.

    With `scan_layers`, the layers run as one `nn.scan` over single blocks
    (`nbs_jax.model.scan.scan_segments`): local and global layers share the
    compiled body, and any layer can be requested.
    """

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
    remat_policy: str = "nothing_saveable"  # a key of REMAT_POLICIES
    scan_layers: bool = False
    dtype: jnp.dtype = jnp.float32
    options: AttentionOptions = AttentionOptions()
    # Init std of the positional grid and the view embedding (DINOv2: 0.02).
    # From scratch, 0.02 is ~1.5 % of the patch embedding's output RMS (~1.3),
    # so attention can see neither a token's position nor its view; ~1 makes
    # both visible. Only the initialisation changes, not the network.
    pos_init_std: float = 0.02
    view_init_std: float = 0.02
    # "normal" (DINOv2) or "sincos": a 2D sine-cosine grid (MAE) with RMS
    # pos_init_std, whose low frequencies are nearly linear in position, so that
    # an attention-weighted mean of positions reads out as an offset.
    pos_init: str = "normal"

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
        """images: (B, V, H, W, 3k) in [0, 1] (k RGB images stacked on channels:
        k = 2 is the early-fusion diagnostic, `NBS.early_fusion`)."""
        b, v, height, width, c = images.shape
        h, w = self._check_size(height, width)
        p, d = self.patch_size, self.width

        mean = jnp.tile(jnp.asarray(IMAGENET_MEAN, jnp.float32), c // 3)
        std = jnp.tile(jnp.asarray(IMAGENET_STD, jnp.float32), c // 3)
        x = ((images.astype(jnp.float32) - mean) / std).astype(self.dtype)

        x = PatchEmbed(p, d, self.dtype, name="patch_embed")(x.reshape(b * v, height, width, c))
        x = x.reshape(b, v, h * w, d)

        pos = self.param(
            "pos_embed",
            _logical(pos_grid_init(self.pos_init, self.pos_init_std), (None, None, "embed")),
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
                "view_embed",
                _logical(nn.initializers.normal(self.view_init_std), (None, "embed")),
                (2, d),
            )
            if v != 2:
                raise InputError(f"the encoder reads 1 or 2 views, got {v}")
            x = x + view[None, :, None, :].astype(self.dtype)

        rope = None
        if self.options.rope:
            head_dim = d // self.num_heads
            rope = rope_tables((h, w), prefix.shape[0], head_dim, self.options.rope_base)

        # Sequence parallelism: pad each view's tokens to a multiple of the
        # shards and split them (nbs_jax.model.sequence_parallel); `tokens` is None
        # when the token axis is not sharded, and then nothing changes.
        tokens, shards = None, sequence_parallel.token_shards()
        if shards > 1:
            tokens = x.shape[2]
            sequence_parallel.check(tokens, shards, self.attention)
            x = sequence_parallel.pad_tokens(x, shards)
            x = nn.with_logical_constraint(x, ("batch", "view", "length", "embed"))
            if rope is not None:  # padded rows: cos 1, sin 0, the identity
                cos, sin = rope
                pad = ((0, x.shape[2] - tokens), (0, 0))
                rope = jnp.pad(cos, pad, constant_values=1.0), jnp.pad(sin, pad)

        norm = layer_norm(self.dtype, "norm")
        if self.scan_layers:
            return self._scanned(x, rope, norm, layers, tokens)
        block_cls = block_class(self.remat, self.remat_policy, in_scan=False)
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
                options=self.options,
                seq_tokens=tokens,
                name=block_name(i),
            )(x, rope)
            if i in wanted:
                outputs[i] = _unshard(norm(x), tokens)
        return [outputs[i] for i in layers]

    def segments(self) -> tuple[Segment, ...]:
        """The scanned layout (`nbs_jax.model.scan.scan_segments`)."""
        return scan_segments(self.depth)

    def _scanned(
        self,
        x: jax.Array,
        rope: tuple[jax.Array, jax.Array] | None,
        norm: nn.LayerNorm,
        layers: Sequence[int],
        tokens: int | None = None,
    ) -> list[jax.Array]:
        wanted = sorted(set(layers))
        slot_of = {layer: k for k, layer in enumerate(wanted)}
        scratch = len(wanted)
        taps = jnp.zeros((scratch + 1, *x.shape), x.dtype)
        taps = nn.with_logical_constraint(taps, (None, "batch", "view", "length", "embed"))
        (segment,) = self.segments()  # one scan of single blocks (layer_stack)
        glob = set(self.global_layers)
        joint = np.array([i in glob for i in range(self.depth)])
        slot = np.array([slot_of.get(i, scratch) for i in range(self.depth)], np.int32)
        stack = nn.scan(
            _Unit,
            variable_axes={"params": 0, "intermediates": 0},
            split_rngs={"params": True},
            in_axes=(nn.broadcast, 0),
            length=segment.repeats,
            metadata_params={nn.PARTITION_NAME: LAYERS_AXIS},
        )
        (_, taps), _ = stack(
            # A scope that is the same in every layer stays static (no cond).
            is_global=bool(joint[0]) if (joint == joint[0]).all() else None,
            num_heads=self.num_heads,
            mlp_dim=self.mlp_dim,
            attention=self.attention,
            block_size=self.block_size,
            layerscale_init=self.layerscale_init,
            remat=self.remat,
            remat_policy=self.remat_policy,
            dtype=self.dtype,
            options=self.options,
            seq_tokens=tokens,
            name=segment.name,
        )((x, taps), rope, (jnp.asarray(joint), jnp.asarray(slot)))
        normed = norm(taps[:scratch])  # one LayerNorm over all the taps
        return [_unshard(normed[slot_of[i]], tokens) for i in layers]


def _unshard(x: jax.Array, tokens: int | None) -> jax.Array:
    """Sequence-parallel tokens (B, V, N', D) -> whole tokens (B, V, N, D), the
    layout the decoder reads; unsharded tokens (`tokens` None) pass."""
    if tokens is None:
        return x
    x = nn.with_logical_constraint(x, ("batch", "view", None, "embed"))
    return x[:, :, :tokens]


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
