"""The torch models a DINOv2 state dict came from, to check a conversion against.

`build_reference_model` rebuilds the source model from the state dict itself:
a timm `VisionTransformer` for the timm layout, the same model through timm's
own `checkpoint_filter_fn` for the official layout (an independent
implementation of the official -> timm mapping), and a transformers
`Dinov2WithRegistersModel` / `Dinov2Model` for the Hugging Face layouts.
`reference_tokens` returns its final-normed tokens at chosen layers, in the
format of `nbs_jax.convert.dinov2.run_dinov2`.

Positional interpolation. Our encoder resamples its grid to the token grid
with antialiased bicubic interpolation to the exact size, i.e.
`F.interpolate(mode="bicubic", antialias=True, align_corners=False)`. timm's
`resample_abs_pos_embed` (used with `dynamic_img_size=True`) does the same,
so timm models are compared as they are (read in timm 1.0.31). transformers
does not always: in 5.27 `Dinov2WithRegistersModel` does, `Dinov2Model`
interpolates without antialiasing, and older releases used a `scale_factor`
(the oldest with a +0.1 offset). `use_antialiased_pos_interpolation` therefore
sets every HF reference model's `interpolate_pos_encoding` to ours; at the
source size (518x518 for DINOv2) nothing is resampled and no patch matters.

Needs torch and timm or transformers (the `torch` extra).
"""

from __future__ import annotations

import copy
import sys
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from nbs_jax.config import ConfigDict, set_value
from nbs_jax.convert.dinov2 import (
    HF_V5_RENAMES,
    Dinov2Source,
    convert_dinov2,
    inspect_dinov2,
    normalise_keys,
    run_dinov2,
)
from nbs_jax.errors import InputError
from nbs_jax.model.config import vit_size
from nbs_jax.model.pos_embed import upsample_grid
from nbs_jax.model.vit import IMAGENET_MEAN, IMAGENET_STD

_TORCHVISION_SHIM = None


def _import_torchvision() -> None:
    """Imports torchvision, which timm and transformers import unconditionally.

    PyPI's Linux torchvision wheels are CUDA builds; beside a CPU-only torch
    their C extension cannot load, and torchvision's import then fails while
    registering fake kernels for its `nms`/`qnms` ops. Declaring those two op
    schemas first lets the Python package import; its C ops stay unavailable,
    and neither DINOv2 model uses them.
    """
    global _TORCHVISION_SHIM
    import torch

    try:
        import torchvision  # noqa: F401

        return
    except RuntimeError:
        pass
    for name in [m for m in sys.modules if m == "torchvision" or m.startswith("torchvision.")]:
        del sys.modules[name]
    _TORCHVISION_SHIM = torch.library.Library("torchvision", "FRAGMENT")  # kept alive
    for op in ("nms", "qnms"):
        if not hasattr(torch.ops.torchvision, op):
            _TORCHVISION_SHIM.define(
                f"{op}(Tensor dets, Tensor scores, float iou_threshold) -> Tensor"
            )
    import torchvision  # noqa: F401, F811


def import_timm():
    _require("timm")
    _import_torchvision()
    import timm

    return timm


def import_transformers():
    _require("transformers")
    _import_torchvision()
    import transformers

    return transformers


def _require(package: str) -> None:
    import importlib.util

    for name in ("torch", package):
        if importlib.util.find_spec(name) is None:
            raise InputError(
                f"checking a conversion against torch needs torch and {package}: "
                f"pip install 'nbs_jax[torch]'"
            )


@dataclass
class ReferenceModel:
    module: Any  # torch.nn.Module in eval mode
    kind: str  # "timm" | "hf"


def build_reference_model(
    state: Mapping[str, np.ndarray], config: ConfigDict, fmt: str | None = None
) -> ReferenceModel:
    """The torch model of the state dict's own layout, loaded with `strict=True`.
    Attention heads are taken from the config (state dicts do not record them)."""
    state = normalise_keys(state)
    source = inspect_dinov2(state, fmt)
    heads = vit_size(config.model).num_heads
    if source.format in ("hf", "hf_v5"):
        return ReferenceModel(_build_hf(state, source, heads), "hf")
    return ReferenceModel(_build_timm(state, source, heads), "timm")


def _tensors(state: Mapping[str, np.ndarray]) -> dict:
    import torch

    return {k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in state.items()}


def _build_timm(state, source: Dinov2Source, heads: int):
    import torch

    import_timm()
    from timm.models.vision_transformer import VisionTransformer, checkpoint_filter_fn

    official = source.format == "official"
    # timm's DINOv2 register models keep no cls position row (it is folded into
    # cls_token); its models without registers keep it.
    no_embed_class = source.num_registers > 0 if official else not source.pos_has_cls
    model = VisionTransformer(
        img_size=source.grid * source.patch_size,
        patch_size=source.patch_size,
        embed_dim=source.width,
        depth=source.depth,
        num_heads=heads,
        mlp_ratio=source.mlp_dim / source.width,
        init_values=1.0,
        reg_tokens=source.num_registers,
        no_embed_class=no_embed_class,
        num_classes=0,
        dynamic_img_size=True,
    )
    tensors = _tensors(state)
    if official:
        # timm recognises the official layout by its mask_token.
        tensors.setdefault("mask_token", torch.zeros(1, source.width))
        tensors = checkpoint_filter_fn(tensors, model)
    model.load_state_dict(tensors, strict=True)
    return model.eval()


def _build_hf(state, source: Dinov2Source, heads: int):
    import torch

    transformers = import_transformers()
    kwargs = dict(
        hidden_size=source.width,
        num_hidden_layers=source.depth,
        num_attention_heads=heads,
        # transformers v5 validates an int (DINOv2's S/B/L ratio is 4).
        mlp_ratio=_int_if_whole(source.mlp_dim / source.width),
        patch_size=source.patch_size,
        image_size=source.grid * source.patch_size,
        layer_norm_eps=1e-6,
        qkv_bias=True,
    )
    if source.num_registers:
        config = transformers.Dinov2WithRegistersConfig(
            num_register_tokens=source.num_registers, **kwargs
        )
        model = transformers.Dinov2WithRegistersModel(config)
    else:
        config = transformers.Dinov2Config(
            use_mask_token="embeddings.mask_token" in state, **kwargs
        )
        model = transformers.Dinov2Model(config)
    tensors = _tensors(state)
    own = set(model.state_dict())
    # Rename to the installed transformers' scheme (from_pretrained would do this).
    to_v5 = any(".attention.q_proj." in k for k in own)
    renames = HF_V5_RENAMES if to_v5 else tuple((new, old) for old, new in HF_V5_RENAMES)
    for old, new in renames:
        tensors = {k.replace(old, new): v for k, v in tensors.items()}
    if "embeddings.mask_token" in own and "embeddings.mask_token" not in tensors:
        tensors["embeddings.mask_token"] = torch.zeros(1, source.width)
    model.load_state_dict(tensors, strict=True)
    use_antialiased_pos_interpolation(model)
    return model.eval()


def use_antialiased_pos_interpolation(model) -> None:
    """Makes a transformers DINOv2 resample its positional grid as our encoder
    does (antialiased bicubic to the exact token grid; see the module doc)."""
    import torch
    import torch.nn.functional as F

    embeddings = model.embeddings

    def interpolate_pos_encoding(tokens, height: int, width: int):
        table = embeddings.position_embeddings  # (1, 1 + S*S, D): cls row, then the grid
        side = round((table.shape[1] - 1) ** 0.5)
        patch = embeddings.patch_embeddings.patch_size
        h, w = height // patch[0], width // patch[1]
        if (h, w) == (side, side):
            return table
        grid = table[:, 1:].reshape(1, side, side, -1).permute(0, 3, 1, 2).float()
        grid = F.interpolate(grid, size=(h, w), mode="bicubic", antialias=True, align_corners=False)
        grid = grid.permute(0, 2, 3, 1).reshape(1, h * w, -1).to(table.dtype)
        return torch.cat([table[:, :1], grid], dim=1)

    embeddings.interpolate_pos_encoding = interpolate_pos_encoding


def _int_if_whole(x: float) -> int | float:
    return int(x) if float(x).is_integer() else x


def reference_tokens(
    model: ReferenceModel, images: np.ndarray, layers: Sequence[int]
) -> list[np.ndarray]:
    """Final-normed tokens (B, 1 + R + h*w, D) [cls, registers, patches] of the
    torch model at `layers`, for images (B, H, W, 3) in [0, 1]."""
    import torch

    module = model.module
    blocks, norm = (
        (module.blocks, module.norm)
        if model.kind == "timm"
        else (module.encoder.layer, module.layernorm)
    )
    captured = {}

    def hook(index):
        def store(_module, _inputs, output):
            captured[index] = output[0] if isinstance(output, tuple) else output

        return store

    handles = [blocks[i].register_forward_hook(hook(i)) for i in layers]
    mean, std = np.asarray(IMAGENET_MEAN, np.float32), np.asarray(IMAGENET_STD, np.float32)
    x = torch.from_numpy(((np.asarray(images, np.float32) - mean) / std).transpose(0, 3, 1, 2))
    try:
        with torch.no_grad():
            if model.kind == "timm":
                module.forward_features(x)
            else:
                module(pixel_values=x)
            return [norm(captured[i]).numpy() for i in layers]
    finally:
        for handle in handles:
            handle.remove()


@dataclass(frozen=True)
class LayerDiff:
    layer: int
    max_abs_diff: float  # over the patch tokens
    max_abs: float  # of the torch patch tokens, for scale


def compare_with_reference(
    state: Mapping[str, np.ndarray],
    config: ConfigDict,
    images: np.ndarray,
    layers: Sequence[int],
    fmt: str | None = None,
) -> list[LayerDiff]:
    """Converts `state` for `config` but keeps its source positional grid, runs our
    encoder and the rebuilt torch model on `images`, and returns the max abs
    difference of the final-normed patch tokens at each layer.

    Keeping the source grid makes both models interpolate one grid once, so the
    difference measures the mapping alone; `grid_roundtrip_error` reports what
    resampling to the config's grid changes.
    """
    state = normalise_keys(state)
    source = inspect_dinov2(state, fmt)
    same_grid = copy.deepcopy(config)
    set_value(same_grid, "model.pos_grid", source.grid)
    params = convert_dinov2(state, same_grid, fmt=fmt)
    ours = run_dinov2(params, same_grid, images, layers)
    theirs = reference_tokens(build_reference_model(state, config, fmt), images, layers)
    prefix = 1 + source.num_registers
    diffs = []
    for layer, a, b in zip(layers, ours, theirs, strict=True):
        a, b = np.asarray(a)[:, prefix:], b[:, prefix:]
        diffs.append(LayerDiff(int(layer), float(np.abs(a - b).max()), float(np.abs(b).max())))
    return diffs


def grid_roundtrip_error(
    state: Mapping[str, np.ndarray], params: Mapping[str, Any], fmt: str | None = None
) -> tuple[float, float]:
    """(max abs difference, max abs value) between the source patch grid and the
    converted `pos_embed` resampled back to the source grid."""
    state = normalise_keys(state)
    source = inspect_dinov2(state, fmt)
    key = "embeddings.position_embeddings" if source.format.startswith("hf") else "pos_embed"
    table = np.asarray(state[key], np.float32)[0, int(source.pos_has_cls) :]
    grid = table.reshape(source.grid, source.grid, -1)
    back = upsample_grid(params["pos_embed"], source.grid)
    return float(np.abs(back - grid).max()), float(np.abs(grid).max())
