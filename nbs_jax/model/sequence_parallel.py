"""Sequence (context) parallelism: the encoder's tokens split over a mesh axis.

It is on when the logical-axis rules in force map the token axis 'length' to
mesh axes of total size S > 1 in the current mesh (`mesh.sequence`;
nbs_jax.train.partitioning adds `("length", "sequence")` to its presets). The
model never names the mesh: it asks the rules (`token_shards`), so with
`mesh.sequence == 1`, or with no mesh at all (inference), S is 1 and the
encoder runs exactly as without this module.

Layout. Each view's N = 1 + registers + h*w tokens are padded at the end to a
multiple of S, and every encoder activation (B, V, N', D) is split along N'
into S contiguous shards, by the logical constraints at block boundaries
(('batch', 'view', 'length', 'embed')). Norms, projections, the MLP and RoPE
act per token and need no communication. The encoder's outputs are
constrained back to unsharded tokens and cut to N before the DPT decoder.

Special tokens and padding (our choice: pad, rather than keep cls/registers
replicated). cls and registers are ordinary tokens at the head of shard 0;
padding keeps one code path for every token count and every shard the same
size, at the cost of at most S - 1 dead tokens per view. Padded tokens are
never keys: inside attention the gathered K/V are cut back to the N real
tokens of each view, so the attention implementation sees exactly the keys
(and in the same order) of the unsharded model and needs no mask. As queries,
padded tokens compute rows that the encoder drops at its output, so they take
no part in the loss or the gradients.

Attention (`attention`) is a `shard_map` over the whole mesh: each device
keeps its query shard and all-gathers the keys and values of its batch and
heads along the sequence axis (the transpose, in the backward pass, is a
reduce-scatter). A local layer attends within each image (its queries against
that image's gathered keys), a global layer all queries of the shard against
the gathered keys of both views, so no device holds the (V N)^2 joint scores:
with "xla" a device's scores are (V N / S) x (V N), with "blocked" or "rows"
a block of them. The per-device computation is the unchanged implementation
of nbs_jax.ops.attention.
"""

from __future__ import annotations

import math

import flax.linen as nn
import jax
import jax.numpy as jnp
from jax.sharding import PartitionSpec

from nbs_jax.errors import ConfigError
from nbs_jax.ops.attention import AttentionFn, attend_views

# The logical name of the token axis of the encoder's activations.
TOKENS = "length"
# The logical axes of q, k, v and the attention output in the sharded layout.
QKV_AXES = ("batch", "view", TOKENS, "heads", "head_dim")
# Implementations that run per device on a query shard against gathered keys.
SUPPORTED = ("xla", "rows", "blocked", "auto", "fused_cpu")


def _names(axes) -> tuple[str, ...]:
    if axes is None:
        return ()
    return tuple(axes) if isinstance(axes, tuple) else (axes,)


def _mesh_shape() -> dict[str, int]:
    return dict(jax.sharding.get_abstract_mesh().shape)


def token_shards(mesh: jax.sharding.Mesh | None = None, rules=None) -> int:
    """S, the number of shards of the token axis: under `mesh` and `rules` when
    given, else under the logical rules and mesh in force (`jax.set_mesh`);
    1 outside a mesh or without a rule for 'length'."""
    shape = dict(mesh.shape) if mesh is not None else _mesh_shape()
    if not shape:
        return 1
    axes = nn.logical_to_mesh_axes((TOKENS,), rules)[0]
    size = 1
    for name in _names(axes):
        size *= shape.get(name, 1)
    return size


def check(tokens: int, shards: int, attention: str) -> None:
    """Raises ConfigError if `tokens` per view cannot be split `shards` ways
    with the attention implementation `attention`."""
    if shards > tokens:
        raise ConfigError(
            f"the sequence axis has {shards} shards (mesh.sequence) but a view has only "
            f"{tokens} tokens (cls + registers + patches): use mesh.sequence <= {tokens}, "
            "or a larger resolution"
        )
    if attention not in SUPPORTED:
        raise ConfigError(
            f"model.attention={attention!r} cannot be used with mesh.sequence > 1: sequence "
            f"parallelism runs one of {SUPPORTED} on each device's query shard "
            "('cudnn' is not validated on shards; use 'xla' on GPU)"
        )


def padded(tokens: int, shards: int) -> int:
    """`tokens` rounded up to a multiple of `shards`."""
    return -(-tokens // shards) * shards


def pad_tokens(x: jax.Array, shards: int, axis: int = 2) -> jax.Array:
    """Pads axis `axis` with zeros at the end to a multiple of `shards`."""
    widths = [(0, 0)] * x.ndim
    widths[axis] = (0, padded(x.shape[axis], shards) - x.shape[axis])
    return jnp.pad(x, widths)


def _spec(names: tuple[str | None, ...], shape: tuple[int, ...]) -> PartitionSpec:
    """The mesh spec of logical `names` under the current rules, with any axis
    that the mesh does not divide evenly left whole (shard_map needs even
    shards; e.g. 3 heads on tensor=2 stay replicated)."""
    mesh = _mesh_shape()
    spec = []
    for axes, dim in zip(nn.logical_to_mesh_axes(names), shape, strict=True):
        size = 1
        for name in _names(axes):
            size *= mesh[name]
        spec.append(axes if dim % size == 0 else None)
    return PartitionSpec(*spec)


def mesh_devices() -> int:
    """Devices of the mesh in force (1 outside a mesh)."""
    return math.prod(_mesh_shape().values()) if _mesh_shape() else 1


def per_device(
    fn: AttentionFn, q: jax.Array, k: jax.Array, v: jax.Array, *, joint: bool
) -> jax.Array:
    """`attend_views` inside a `shard_map` over the mesh in force, on unsharded
    tokens (B, V, N, H, hd): each device runs `fn` on its own batch (and head)
    shard. For kernels XLA cannot partition, such as the Mosaic and Triton
    custom calls of the Pallas kernels."""
    spec = _spec(QKV_AXES, q.shape)
    spec = PartitionSpec(*spec[:2], None, *spec[3:])  # whole tokens per device
    return jax.shard_map(
        lambda q, k, v: attend_views(fn, q, k, v, joint=joint),
        in_specs=(spec, spec, spec),
        out_specs=spec,
        check_vma=False,
    )(q, k, v)


def attention(
    fn: AttentionFn, q: jax.Array, k: jax.Array, v: jax.Array, *, tokens: int, joint: bool
) -> jax.Array:
    """Attention on token-sharded q, k, v of shape (B, V, N', H, hd), N' the
    padded length of a view and `tokens` its real length; returns the same
    shape and layout. `joint`: a global layer (all tokens of both views attend
    to each other), else a local one (each view to itself). `fn` is one of
    nbs_jax.ops.attention's implementations, run per device."""
    spec = _spec(QKV_AXES, q.shape)
    seq_axes = spec[2]
    if seq_axes is None:  # a padded length always divides; this would be a bug
        raise ValueError(f"token axis of {q.shape} is not sharded under {spec}")

    def per_device(q, k, v):
        k, v = (jax.lax.all_gather(t, seq_axes, axis=2, tiled=True)[:, :, :tokens] for t in (k, v))
        # A global layer: every query of the shard against both views' keys; a
        # local one: each image's queries against that image's keys.
        return attend_views(fn, q, k, v, joint=joint)

    # check_vma=False: the implementations' scans start from constant carries
    # that the type check would want marked device-varying; nothing here is
    # replicated that it could get wrong (in and out specs are the same).
    return jax.shard_map(per_device, in_specs=(spec, spec, spec), out_specs=spec, check_vma=False)(
        q, k, v
    )
