"""The NBS encoder: a DINOv2 ViT with registers that reads both views.

Tokens of a view are [cls, registers..., patches...]. Both views share all
weights. Views are stacked on axis 1, so activations are (B, V, N, D):

- a **local** layer attends within each view, (B*V, N, D) to attention, at
  half the cost of joint attention;
- a **global** layer attends over all tokens of both images jointly,
  (B, V*N, D) to attention, which is where matching happens.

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

Every setting comes from one `ModelConfig`; the options for models trained
from scratch are in nbs_jax.model.from_scratch.
"""

from __future__ import annotations

from collections.abc import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from nbs_jax.errors import InputError
from nbs_jax.model import from_scratch, sequence_parallel
from nbs_jax.model.attention import Attention
from nbs_jax.model.config import ModelConfig, checkpoint_policy
from nbs_jax.model.layers import LayerScale, Mlp, PatchEmbed, layer_norm, logical
from nbs_jax.model.pos_embed import resample_grid
from nbs_jax.model.scan import LAYERS_AXIS, Segment, block_name, scan_segments, unit_name

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)

Rope = tuple[jax.Array, jax.Array] | None


class Block(nn.Module):
    """Pre-norm transformer block with LayerScale; `is_global` picks the
    attention scope. `is_global=None`: the scope is the call's `joint`, traced
    (one scanned body for local and global layers). The scope is a field, not
    an argument, where it is static: `nn.remat` traces a call's arguments."""

    config: ModelConfig
    is_global: bool | None
    # Real tokens per view when x holds them padded and sharded over the
    # sequence axis (nbs_jax.model.sequence_parallel); None: unsharded.
    seq_tokens: int | None = None

    @nn.compact
    def __call__(self, x: jax.Array, rope: Rope, joint: jax.Array | None = None) -> jax.Array:
        c = self.config
        if self.is_global is not None:
            joint = self.is_global
        elif joint is None:
            raise ValueError("Block(is_global=None) needs the call's `joint`")
        # A traced scope sows every layer; routing.captured_qk keeps the global ones.
        capture = c.capture_qk and self.is_global is not False
        y = layer_norm(c.dtype, "norm1")(x)
        y = Attention(c, capture=capture, name="attn")(y, rope, joint, self.seq_tokens)
        x = x + LayerScale(c.layerscale_init, name="ls1")(y)
        y = Mlp(c.mlp_dim, c.dtype, name="mlp")(layer_norm(c.dtype, "norm2")(x))
        x = x + LayerScale(c.layerscale_init, name="ls2")(y)
        return nn.with_logical_constraint(x, ("batch", "view", "length", "embed"))


def block_class(config: ModelConfig, in_scan: bool) -> type[nn.Module]:
    """`Block`, rematerialised under `config.remat_policy` when `config.remat`."""
    if not config.remat:
        return Block
    # Inside a scan the forward and the recomputing backward are separate
    # loops, so CSE cannot merge them and the barrier would only cost time.
    return nn.remat(Block, policy=checkpoint_policy(config.remat_policy), prevent_cse=not in_scan)


class _Unit(nn.Module):
    """One scan step: a block, global when `is_global`, or, when that is None
    (the scope varies over the scan), when the step's `joint` says so. The
    carry is the tokens and the taps, (K + 1, B, V, N, D): the block's output
    is written to tap `slot`, the last one a scratch slot for layers that no
    one reads, so the scan exposes any layer. With `remat` the block is
    rematerialised as in the unrolled stack, so both layouts save the same
    residuals (the taps are only written: their gradient needs no residual)."""

    config: ModelConfig
    is_global: bool | None
    seq_tokens: int | None = None  # see Block

    @nn.compact
    def __call__(
        self, carry: tuple[jax.Array, jax.Array], rope: Rope, step: tuple[jax.Array, jax.Array]
    ) -> tuple[tuple[jax.Array, jax.Array], None]:
        x, taps = carry
        joint, slot = step
        x = block_class(self.config, in_scan=True)(
            self.config, self.is_global, self.seq_tokens, name=unit_name(0)
        )(x, rope, joint if self.is_global is None else None)
        return (x, jax.lax.dynamic_update_index_in_dim(taps, x, slot, 0)), None


class Encoder(nn.Module):
    """DINOv2-with-registers ViT over V views. Returns the final-normed tokens of
    the requested layers, each (B, V, N, D) with N = 1 + registers + h*w.

    With `config.scan_layers`, the layers run as one `nn.scan` over single
    blocks (`nbs_jax.model.scan.scan_segments`): local and global layers share
    the compiled body, and any layer can be requested.
    """

    config: ModelConfig

    def _check_size(self, height: int, width: int) -> tuple[int, int]:
        p = self.config.patch_size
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
        k = 2 is the early-fusion diagnostic, `NBS` with `early_fusion`)."""
        cfg = self.config
        b, v, height, width, c = images.shape
        h, w = self._check_size(height, width)
        p, d = cfg.patch_size, cfg.width

        mean = jnp.tile(jnp.asarray(IMAGENET_MEAN, jnp.float32), c // 3)
        std = jnp.tile(jnp.asarray(IMAGENET_STD, jnp.float32), c // 3)
        x = ((images.astype(jnp.float32) - mean) / std).astype(cfg.dtype)

        x = PatchEmbed(p, d, cfg.dtype, name="patch_embed")(x.reshape(b * v, height, width, c))
        x = x.reshape(b, v, h * w, d)

        if cfg.absolute_pos:
            pos_init = from_scratch.pos_grid_init(cfg.pos_init, cfg.pos_init_std)
            pos = self.param(
                "pos_embed",
                logical(pos_init, (None, None, "embed")),
                (cfg.pos_grid, cfg.pos_grid, d),
            )
            x = x + resample_grid(pos, (h, w)).reshape(1, 1, h * w, d).astype(cfg.dtype)

        cls = self.param("cls_token", logical(nn.initializers.normal(1e-6), ("embed",)), (d,))
        prefix = cls[None]
        if cfg.num_registers:  # no zero-size parameter: orbax cannot save one
            reg = self.param(
                "register_tokens",
                logical(nn.initializers.normal(1e-6), (None, "embed")),
                (cfg.num_registers, d),
            )
            prefix = jnp.concatenate([prefix, reg], axis=0)
        prefix = prefix.astype(cfg.dtype)
        x = jnp.concatenate([jnp.broadcast_to(prefix, (b, v, *prefix.shape)), x], axis=2)

        if cfg.view_embedding and v > 1:
            view = self.param(
                "view_embed",
                logical(nn.initializers.normal(cfg.view_init_std), (None, "embed")),
                (2, d),
            )
            if v != 2:
                raise InputError(f"the encoder reads 1 or 2 views, got {v}")
            x = x + view[None, :, None, :].astype(cfg.dtype)

        rope = None
        if cfg.rope:
            rope = from_scratch.rope_tables((h, w), cfg.prefix, cfg.head_dim, cfg.rope_base)

        # Sequence parallelism: pad each view's tokens to a multiple of the
        # shards and split them (nbs_jax.model.sequence_parallel); `tokens` is
        # None when the token axis is not sharded, and then nothing changes.
        tokens, shards = None, sequence_parallel.token_shards()
        if shards > 1:
            tokens = x.shape[2]
            sequence_parallel.check(tokens, shards, cfg.attention)
            x = sequence_parallel.pad_tokens(x, shards)
            x = nn.with_logical_constraint(x, ("batch", "view", "length", "embed"))
            if rope is not None:  # padded rows: cos 1, sin 0, the identity
                cos, sin = rope
                pad = ((0, x.shape[2] - tokens), (0, 0))
                rope = jnp.pad(cos, pad, constant_values=1.0), jnp.pad(sin, pad)

        norm = layer_norm(cfg.dtype, "norm")
        if cfg.scan_layers:
            return self._scanned(x, rope, norm, layers, tokens)
        block_cls = block_class(cfg, in_scan=False)
        wanted = set(layers)
        outputs = {}
        for i in range(cfg.depth):
            is_global = i in cfg.global_layers
            x = block_cls(cfg, is_global, tokens, name=block_name(i))(x, rope)
            if i in wanted:
                outputs[i] = _unshard(norm(x), tokens)
        return [outputs[i] for i in layers]

    def segments(self) -> tuple[Segment, ...]:
        """The scanned layout (`nbs_jax.model.scan.scan_segments`)."""
        return scan_segments(self.config.depth)

    def _scanned(
        self,
        x: jax.Array,
        rope: Rope,
        norm: nn.LayerNorm,
        layers: Sequence[int],
        tokens: int | None = None,
    ) -> list[jax.Array]:
        cfg = self.config
        wanted = sorted(set(layers))
        slot_of = {layer: k for k, layer in enumerate(wanted)}
        scratch = len(wanted)
        taps = jnp.zeros((scratch + 1, *x.shape), x.dtype)
        taps = nn.with_logical_constraint(taps, (None, "batch", "view", "length", "embed"))
        (segment,) = self.segments()  # one scan of single blocks
        glob = set(cfg.global_layers)
        joint = np.array([i in glob for i in range(cfg.depth)])
        slot = np.array([slot_of.get(i, scratch) for i in range(cfg.depth)], np.int32)
        stack = nn.scan(
            _Unit,
            variable_axes={"params": 0, "intermediates": 0},
            split_rngs={"params": True},
            in_axes=(nn.broadcast, 0),
            length=segment.length,
            metadata_params={nn.PARTITION_NAME: LAYERS_AXIS},
        )
        (_, taps), _ = stack(
            cfg,
            # A scope that is the same in every layer stays static (no cond).
            is_global=bool(joint[0]) if (joint == joint[0]).all() else None,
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
