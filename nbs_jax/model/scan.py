"""Scanned layer stacks: which layers each `nn.scan` runs, and moving any
parameter-shaped tree between the unrolled and the scanned layout.

Unrolled (the default), every encoder layer is its own subtree,
`encoder/block_NN/...`. Scanned (`model.scan_layers`), a *segment* of
consecutive layers is one `nn.scan` over single blocks, whose parameters
carry a leading `layers` axis of the segment's length:

    encoder/blocks_00_23/unit_0/attn/query/kernel   (24, D, H, hd)

is the query kernel of all 24 layers of ViT-L.

Where segments go (`scan_segments`): one segment of single blocks over the
whole depth, so XLA compiles one block, forward and backward, whatever the
depth, the schedule or the decoder's layers. The two things that used to
force cuts are values in the scan instead: whether a layer is global is a
per-step flag (a `lax.cond` between the two attention scopes, which share
all parameters), and the layers the decoder reads are written into a carried
buffer of taps (nbs_jax.model.vit._Unit). Cutting the ViT-L stack wherever the
schedule changed or a tap was read took five segments with three distinct
bodies, and its train step compiled in 18.1 s against this layout's 9.2 s
(benchmarks/compile_time.py). A tree cut into several segments of single
blocks still converts; units of several blocks are refused (`LayoutError`).

Layout conversion (`stack_layers`, `unstack_layers`, `relayout`) works on any
pytree that mirrors the params, wherever its encoder dict sits: the params,
Adam's mu and nu, Muon's momentum (with `optax.MaskedNode` holes), numpy
trees from a checkpoint, the ShapeDtypeStructs of a restore target and trees
of NamedShardings (both gain or lose a replicated leading axis). An encoder
dict is recognised by its `block_NN` (unrolled) or `blocks_SS_EE` (scanned)
keys; a scanned tree's names alone determine its layout (`layout_of`), so
checkpoints need no extra metadata to be converted.
"""

from __future__ import annotations

import dataclasses
import re
from collections.abc import Mapping, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import NamedSharding, PartitionSpec

from nbs_jax.errors import CheckpointError, ConfigError

LAYERS_AXIS = "layers"  # the logical axis of stacked parameters (replicated by default)


class LayoutError(CheckpointError, ValueError):
    """A tree cannot be moved to the requested layer layout (e.g. another depth)."""


_BLOCK = re.compile(r"block_(\d+)")
_STACK = re.compile(r"blocks_(\d+)_(\d+)")


@dataclasses.dataclass(frozen=True)
class Segment:
    """Layers [start, start + length), one `nn.scan` step per layer."""

    start: int
    length: int

    @property
    def stop(self) -> int:
        return self.start + self.length

    @property
    def name(self) -> str:
        return f"blocks_{self.start:02d}_{self.stop - 1:02d}"


Layout = tuple[Segment, ...] | None  # None: unrolled


def block_name(layer: int) -> str:
    """The unrolled encoder's name of `layer`."""
    return f"block_{layer:02d}"


def unit_name(position: int) -> str:
    """The scanned block's name inside its segment (always `unit_0`)."""
    return f"unit_{position}"


def scan_segments(depth: int) -> tuple[Segment, ...]:
    """The segments of a scanned encoder of `depth` layers: one, of single
    blocks (see the module doc). Trees in any other layout (for example a
    checkpoint from an older cut) still convert, since names spell layouts."""
    if depth < 1:
        raise ConfigError(f"a scanned encoder needs at least one layer, got depth {depth}")
    return (Segment(0, depth),)


# --------------------------------------------------------------------------- layouts


def _is_unrolled(node: Any) -> bool:
    return isinstance(node, Mapping) and any(_BLOCK.fullmatch(str(k)) for k in node)


def _is_scanned(node: Any) -> bool:
    return isinstance(node, Mapping) and any(_STACK.fullmatch(str(k)) for k in node)


def segment_span(name: str) -> tuple[int, int] | None:
    """(first, last) layer of a `blocks_SS_EE` segment name; None for other names."""
    m = _STACK.fullmatch(str(name))
    return (int(m.group(1)), int(m.group(2))) if m else None


def _segments_of(encoder: Mapping[str, Any]) -> tuple[Segment, ...]:
    """The layout a scanned encoder dict's names spell out."""
    segments = []
    for key, units in encoder.items():
        if (span := segment_span(key)) is None:
            continue
        if sorted(units) != [unit_name(0)]:
            raise LayoutError(
                f"{key}: units {sorted(units)}; only scans of single blocks ({unit_name(0)}) "
                "are a known layout"
            )
        segments.append(Segment(span[0], span[1] - span[0] + 1))
    return tuple(sorted(segments, key=lambda s: s.start))


def layout_of(tree: Any) -> Layout:
    """The scanned layout of the first scanned encoder dict in `tree`, or None
    (unrolled, or no encoder blocks at all)."""
    scanned = (n for n in jax.tree.leaves(tree, is_leaf=_is_scanned) if _is_scanned(n))
    first = next(scanned, None)
    return None if first is None else _segments_of(first)


def _stacked_sharding(sharding: Any, stacked: bool) -> Any:
    """A NamedSharding with the leading axis added (replicated) or removed."""
    if not isinstance(sharding, NamedSharding):
        return sharding  # single-device and unset shardings fit any shape
    spec = tuple(sharding.spec)
    spec = (None, *spec) if stacked else spec[1:]
    return NamedSharding(sharding.mesh, PartitionSpec(*spec))


def _stack(leaves: Sequence[Any]) -> Any:
    first = leaves[0]
    if isinstance(first, jax.sharding.Sharding):  # trees of shardings
        return _stacked_sharding(first, stacked=True)
    if isinstance(first, jax.ShapeDtypeStruct):
        sharding = _stacked_sharding(first.sharding, stacked=True)
        return jax.ShapeDtypeStruct((len(leaves), *first.shape), first.dtype, sharding=sharding)
    if all(isinstance(x, np.ndarray) for x in leaves):
        return np.stack(leaves)  # host trees (checkpoints) stay on the host
    return jnp.stack(leaves)


def _take(leaf: Any, step: int, length: int, where: str) -> Any:
    """Scan step `step` of a stacked leaf."""
    if isinstance(leaf, jax.sharding.Sharding):
        return _stacked_sharding(leaf, stacked=False)
    if len(leaf.shape) == 0 or leaf.shape[0] != length:
        raise LayoutError(f"{where}: expected a leading layers axis of {length}, got {leaf.shape}")
    if isinstance(leaf, jax.ShapeDtypeStruct):
        sharding = _stacked_sharding(leaf.sharding, stacked=False)
        return jax.ShapeDtypeStruct(leaf.shape[1:], leaf.dtype, sharding=sharding)
    return leaf[step]


def stack_layers(tree: Any, segments: Sequence[Segment]) -> Any:
    """Unrolled -> scanned: every encoder dict's `block_NN` subtrees become the
    `blocks_SS_EE/unit_0` stacks of `segments`; everything else is untouched."""
    depth = segments[-1].stop if segments else 0

    def convert(node: Any) -> Any:
        if not _is_unrolled(node):
            return node
        layers = sorted(int(m.group(1)) for k in node if (m := _BLOCK.fullmatch(str(k))))
        if layers != list(range(depth)):
            raise LayoutError(
                f"stack_layers: the tree has blocks {layers}, the layout needs 0-{depth - 1}"
            )
        out = {k: v for k, v in node.items() if not _BLOCK.fullmatch(str(k))}
        for seg in segments:
            blocks = (node[block_name(i)] for i in range(seg.start, seg.stop))
            out[seg.name] = {unit_name(0): jax.tree.map(lambda *xs: _stack(xs), *blocks)}
        return out

    return jax.tree.map(convert, tree, is_leaf=_is_unrolled)


def unstack_layers(tree: Any, segments: Sequence[Segment] | None = None) -> Any:
    """Scanned -> unrolled: every encoder dict's stacks become `block_NN`
    subtrees. The layout is read from the names; `segments`, if given, must
    be that layout."""

    def convert(node: Any) -> Any:
        if not _is_scanned(node):
            return node
        found = _segments_of(node)
        if segments is not None and tuple(segments) != found:
            raise LayoutError(f"unstack_layers: the tree is laid out as {found}, not {segments}")
        out = {k: v for k, v in node.items() if not _STACK.fullmatch(str(k))}
        for seg in found:
            unit, where = node[seg.name][unit_name(0)], f"{seg.name}/{unit_name(0)}"
            for step in range(seg.length):
                out[block_name(seg.start + step)] = jax.tree.map(
                    lambda x, s=step, n=seg.length, w=where: _take(x, s, n, w), unit
                )
        return out

    return jax.tree.map(convert, tree, is_leaf=_is_scanned)


def relayout(tree: Any, src: Layout, dst: Layout) -> Any:
    """`tree` moved from layout `src` to `dst` (None: unrolled); the identity
    when they agree. Jit it with the target's out_shardings to convert sharded
    device trees without gathering them."""
    if src == dst:
        return tree
    if src is not None:
        tree = unstack_layers(tree)  # its names say its layout, even for a subtree
    return stack_layers(tree, dst) if dst is not None else tree
