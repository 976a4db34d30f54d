"""Which optimizer, matrix view and weight decay each parameter gets, by path.

Paths are the '/'-joined flax names, e.g. `encoder/block_03/attn/query/kernel`
(or, scanned, `encoder/blocks_00_23/unit_0/attn/query/kernel`).
Muon takes the transformer blocks' weight matrices, the layers it was designed
for (Jordan 2024; Liu et al. 2025). Everything else goes to AdamW: the patch
embedding and the positional grid (input layers, whose gradients are not
matrix-like), cls/register/view tokens, norms, biases, LayerScale, and the DPT
decoder. `muon_on_convs=True` also sends the decoder's conv kernels to Muon,
viewed as (kh*kw*c_in, c_out) matrices; the last prediction convs, c_in -> 1
output layers (`head_conv3`, and the confidence head's `scale_conv3`), stay
on AdamW like every output layer in the Muon papers.

Rules match whole paths, so a renamed parameter falls to AdamW; the labels
test lists every parameter of the ViT-L model so such a move cannot go unseen.
"""

from __future__ import annotations

import re
from typing import Any

import jax

from nbs_jax.optim.muon import MatrixSpec

MUON = "muon"
ADAMW = "adamw"

# `block_NN` for an unrolled layer, `blocks_SS_EE/unit_J` for position J of
# an nn.scan segment (nbs_jax.model.scan), whose leaves carry a leading
# `layers` axis: a batch axis that Newton-Schulz maps over, so every layer is
# orthogonalised on its own.
_BLOCK = r"encoder/(?:block_\d+|blocks_\d+_\d+/unit_\d+)"
_STACKED = re.compile(r"encoder/blocks_\d+_\d+/unit_\d+/")
BLOCK_MATRICES: tuple[tuple[str, MatrixSpec], ...] = (
    # DenseGeneral (D, H, hd): input D, output H*hd.
    (rf"{_BLOCK}/attn/(?:query|key|value)/kernel", MatrixSpec(fan_in=(0,), fan_out=(1, 2))),
    # DenseGeneral over (H, hd) -> D.
    (rf"{_BLOCK}/attn/out/kernel", MatrixSpec(fan_in=(0, 1), fan_out=(2,))),
    (rf"{_BLOCK}/mlp/fc[12]/kernel", MatrixSpec(fan_in=(0,), fan_out=(1,))),
)
# flax Conv and ConvTranspose kernels are (kh, kw, c_in, c_out).
DECODER_CONVS: tuple[tuple[str, MatrixSpec], ...] = (
    (r"decoder/(?!(?:head|scale)_conv3/).+/kernel", MatrixSpec(fan_in=(0, 1, 2), fan_out=(3,))),
)


def path_str(path: tuple[Any, ...]) -> str:
    """'/'-joined names of a flax key path."""
    parts = []
    for key in path:
        for attr in ("key", "name", "idx"):
            if hasattr(key, attr):
                parts.append(str(getattr(key, attr)))
                break
        else:
            parts.append(str(key))
    return "/".join(parts)


def map_with_path_str(fn, tree: Any) -> Any:
    """`fn(path_str, leaf)` over every leaf of a parameter tree."""
    return jax.tree_util.tree_map_with_path(lambda p, x: fn(path_str(p), x), tree)


def matrix_spec(
    path: str, shape: tuple[int, ...], muon_on_convs: bool = False
) -> MatrixSpec | None:
    """The Muon matrix view of one parameter, or None if it belongs to AdamW."""
    rules = BLOCK_MATRICES + (DECODER_CONVS if muon_on_convs else ())
    for pattern, spec in rules:
        if re.fullmatch(pattern, path):
            stacked = _STACKED.match(path) is not None
            if stacked:
                spec = spec.shifted(1)  # the scan's leading layers axis
            rank = len(spec.fan_in) + len(spec.fan_out) + len(spec.batch)
            if len(shape) != rank:
                axis_note = " (with its leading layers axis)" if stacked else ""
                fewer = "fewer" if len(shape) < rank else "more"
                raise ValueError(
                    f"{path}: shape {shape} has {fewer} axes than the {rank} its rule "
                    f"needs{axis_note}"
                )
            spec.check(shape)
            return spec
    return None


def matrix_specs(params: Any, muon_on_convs: bool = False) -> Any:
    """A tree like `params` with a MatrixSpec per Muon parameter and None elsewhere."""
    return map_with_path_str(lambda p, x: matrix_spec(p, tuple(x.shape), muon_on_convs), params)


def param_labels(params: Any, muon_on_convs: bool = False) -> Any:
    """'muon' or 'adamw' per parameter (the labels of `optax.partition`)."""
    return map_with_path_str(
        lambda p, x: ADAMW if matrix_spec(p, tuple(x.shape), muon_on_convs) is None else MUON,
        params,
    )


def decays(path: str) -> bool:
    """Weight decay only on kernels: never on norms, biases, LayerScale, tokens
    or the positional grid, which decay would pull towards zero for no gain."""
    return path.rsplit("/", 1)[-1] == "kernel"


def decay_mask(params: Any) -> Any:
    return map_with_path_str(lambda p, _: decays(p), params)


def has_prefix(path: str, prefix: str) -> bool:
    """Prefix by whole path components: 'encoder' matches 'encoder/...', not 'encoders'."""
    prefix = prefix.strip("/")
    return path == prefix or path.startswith(prefix + "/")
