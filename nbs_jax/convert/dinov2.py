"""DINOv2 torch checkpoints -> NBS encoder parameters.

The paper initialises the encoder from DINOv2 ViT-L/14 with registers. Its
weights circulate in three key layouts, all read here, with or without
registers, for sizes S/B/L (ViT-g needs a SwiGLU MLP, which our encoder does
not have, so its files are refused with a message saying so):

    ours (encoder/...)      official, timm             Hugging Face
    patch_embed/kernel      patch_embed.proj           embeddings.patch_embeddings.projection
      (p,p,3,D)               (D,3,p,p)
    cls_token (D,)          cls_token + pos_embed[0]*  embeddings.cls_token + position_embeddings[0]
    register_tokens (R,D)   register_tokens (1,R,D),   embeddings.register_tokens
                              timm: reg_token
    pos_embed (G,G,D)       pos_embed[1:]*, resampled  embeddings.position_embeddings[1:], resampled
    block_NN/               blocks.N.                  encoder.layer.N.
      norm1, norm2            norm1, norm2               norm1, norm2
      attn/{query,key,value}  attn.qkv (3D,D): rows      attention.attention.{query,key,value},
        kernel (D,H,hd)         q|k|v, head-major          v5: attention.{q,k,v}_proj
      attn/out (H,hd,D)       attn.proj                  attention.output.dense, v5: .o_proj
      ls1/scale, ls2/scale    ls1.gamma, ls2.gamma       layer_scale1.lambda1, layer_scale2.lambda1
      mlp/fc1, mlp/fc2        mlp.fc1, mlp.fc2           mlp.fc1, mlp.fc2
    norm                    norm                       layernorm
    (dropped)               mask_token (official)      embeddings.mask_token
    view_embed (2,D)        -                          -

(*) timm's register models keep no cls row in `pos_embed` because they have
already folded the cls position into `cls_token`; its models without
registers keep the row. Whether a table has a cls row is read from its row
count (S² or 1+S²; both cannot be squares).

Token order and positions. DINOv2 adds positions to [cls, patches] and then
inserts the registers after cls; our encoder builds [cls, registers, patches]
and adds its grid to the patch tokens only, so the cls position row is folded
into `cls_token` (as timm does) and the registers carry none: the same tokens.

The S x S source grid (37 x 37 for DINOv2's 518 px pretraining) is resampled
once to the config's `model.pos_grid` (148 in the paper) with antialiased
bicubic interpolation (`nbs_jax.model.pos_embed.upsample_grid`); the encoder then
resamples that grid to the token grid in every forward pass, as DINOv2 does.

`mask_token` is DINOv2's iBOT masked-image-modelling token: it replaces masked
patches during pretraining only and NBS never masks its input, so it is read
and dropped. `view_embed` (which image a token comes from) is NBS's own and has
no DINOv2 counterpart: it is written with the encoder's own initializer (seed
`config.seed`), and stage-1 training learns it.

Every source tensor must be used and every encoder parameter filled; otherwise
`convert_dinov2` raises a `CheckpointError` naming the missing keys, the unused
keys and the shape mismatches (e.g. a ViT-B file for a ViT-L config).

Python API:

    state = load_torch_state("dinov2_vitl14_reg4_pretrain.pth")  # or .safetensors
    params = convert_dinov2(state, config)                       # encoder params
    tokens = run_dinov2(params, config, images, layers=(4, 11, 17, 23))
    save_encoder_checkpoint("out/", params, config, source=..., fmt=...)
    config, params = load_encoder_checkpoint("out/")

`nbs_jax.convert.reference` rebuilds the torch model from the same state dict
to compare against (`nbs convert dinov2 --verify`).
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp

from nbs_jax.checkpoint import (
    check_tree_matches,
    find_checkpoint,
    load_config_from_checkpoint,
    manager,
    save_checkpoint,
)
from nbs_jax.config import ConfigDict
from nbs_jax.errors import CheckpointError
from nbs_jax.model import build_encoder
from nbs_jax.model.pos_embed import upsample_grid
from nbs_jax.model.scan import layout_of, relayout, stack_layers, unstack_layers

FORMATS = ("official", "timm", "hf", "hf_v5")

FORMAT_NAMES = {
    "official": "official facebookresearch/dinov2",
    "timm": "timm",
    "hf": "Hugging Face transformers (<5 names)",
    "hf_v5": "Hugging Face transformers (v5 names)",
}

TORCH_SUFFIXES = (".pth", ".pt", ".bin", ".ckpt")

# Keys of the SwiGLU MLP of ViT-g in the official, older-HF and v5-HF layouts.
_SWIGLU_MARKERS = (
    ".mlp.w12.",
    ".mlp.w3.",
    ".mlp.weights_in.",
    ".mlp.weights_out.",
    ".mlp.gate_proj.",
)
VIT_G_WIDTH = 1536

# Wrappers that training scripts put around a state dict, and prefixes of
# models that hold the backbone as a submodule (DDP, HF task heads).
_WRAPPER_KEYS = ("state_dict", "model")
_PREFIXES = ("module.", "backbone.", "dinov2_with_registers.", "dinov2.")

_EMBED_NAMES = {
    "official": dict(
        patch="patch_embed.proj",
        cls="cls_token",
        reg="register_tokens",
        pos="pos_embed",
        mask="mask_token",
        norm="norm",
        block="blocks.{}.",
    ),
    "hf": dict(
        patch="embeddings.patch_embeddings.projection",
        cls="embeddings.cls_token",
        reg="embeddings.register_tokens",
        pos="embeddings.position_embeddings",
        mask="embeddings.mask_token",
        norm="layernorm",
        block="encoder.layer.{}.",
    ),
}
_EMBED_NAMES["timm"] = {**_EMBED_NAMES["official"], "reg": "reg_token"}
_EMBED_NAMES["hf_v5"] = _EMBED_NAMES["hf"]

_BLOCK_NAMES = {
    "official": dict(
        norm1="norm1",
        qkv="attn.qkv",
        out="attn.proj",
        ls1="ls1.gamma",
        norm2="norm2",
        fc1="mlp.fc1",
        fc2="mlp.fc2",
        ls2="ls2.gamma",
    ),
    "hf": dict(
        norm1="norm1",
        query="attention.attention.query",
        key="attention.attention.key",
        value="attention.attention.value",
        out="attention.output.dense",
        ls1="layer_scale1.lambda1",
        norm2="norm2",
        fc1="mlp.fc1",
        fc2="mlp.fc2",
        ls2="layer_scale2.lambda1",
    ),
}
_BLOCK_NAMES["timm"] = _BLOCK_NAMES["official"]
_BLOCK_NAMES["hf_v5"] = {
    **_BLOCK_NAMES["hf"],
    "query": "attention.q_proj",
    "key": "attention.k_proj",
    "value": "attention.v_proj",
    "out": "attention.o_proj",
}

# transformers v5 renamed these when it split out q/k/v projections.
HF_V5_RENAMES = (
    ("attention.attention.query.", "attention.q_proj."),
    ("attention.attention.key.", "attention.k_proj."),
    ("attention.attention.value.", "attention.v_proj."),
    ("attention.output.dense.", "attention.o_proj."),
)


@dataclass(frozen=True)
class Dinov2Source:
    """What a state dict holds, read from its key names and tensor shapes.

    Attention heads are not recorded in a state dict; they come from the config."""

    format: str
    width: int
    depth: int
    mlp_dim: int
    patch_size: int
    num_registers: int
    grid: int  # side of the square positional grid (37 for 518 px pretraining)
    pos_has_cls: bool  # whether the positional table has a row for cls

    def describe(self) -> str:
        size = {384: "ViT-S", 768: "ViT-B", 1024: "ViT-L", VIT_G_WIDTH: "ViT-g"}.get(self.width)
        return (
            f"DINOv2 {FORMAT_NAMES[self.format]} layout: width {self.width}, depth {self.depth}, "
            f"MLP {self.mlp_dim}, patch {self.patch_size}, {self.num_registers} registers, "
            f"{self.grid}x{self.grid} positional grid" + (f" (a {size})" if size else "")
        )


# --------------------------------------------------------------------------- reading


def load_torch_state(path: str | Path) -> dict[str, np.ndarray]:
    """Reads a DINOv2 state dict as numpy arrays (floating tensors as float32).

    `.pth`/`.pt`/`.bin`/`.ckpt` go through `torch.load(weights_only=True)`, which
    unpickles tensors and plain containers only, never code; `.safetensors` is
    read without torch (bfloat16 included). Wrappers (`{"model": ...}`,
    `{"state_dict": ...}`) and submodule prefixes (`module.`, `backbone.`,
    `dinov2.`) are removed.
    """
    p = Path(path).expanduser()
    if not p.is_file():
        raise CheckpointError(f"checkpoint file does not exist: {p}")
    suffix = p.suffix.lower()
    if suffix == ".safetensors":
        state = _read_safetensors(p)
    elif suffix in TORCH_SUFFIXES:
        state = _read_torch(p)
    else:
        raise CheckpointError(
            f"{p}: unknown checkpoint type {suffix!r}; expected .safetensors or one of "
            f"{', '.join(TORCH_SUFFIXES)}"
        )
    if not state:
        raise CheckpointError(f"{p} holds no tensors")
    return normalise_keys(state)


def _read_safetensors(path: Path) -> dict[str, np.ndarray]:
    from safetensors import safe_open

    try:
        # The flax framework reads bfloat16, which numpy cannot represent.
        with safe_open(str(path), framework="flax") as f:
            return {k: _to_float32(np.asarray(f.get_tensor(k))) for k in f.keys()}
    except Exception as e:  # safetensors raises its own error types for corrupt headers
        raise CheckpointError(f"cannot read safetensors file {path}: {e}") from e


def _read_torch(path: Path) -> dict[str, np.ndarray]:
    try:
        import torch
    except ModuleNotFoundError as e:
        raise CheckpointError(
            f"reading {path} needs torch (pip install 'nbs_jax[torch]'), or save the weights "
            f"as .safetensors, which is read without torch"
        ) from e
    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # pickle/zip errors of truncated or foreign files
        raise CheckpointError(f"cannot read torch checkpoint {path}: {e}") from e
    if not isinstance(obj, Mapping):
        raise CheckpointError(f"{path} holds a {type(obj).__name__}, not a state dict")
    for key in _WRAPPER_KEYS:
        if isinstance(obj.get(key), Mapping):
            obj = obj[key]
            break
    state = {}
    for key, value in obj.items():
        if not isinstance(value, torch.Tensor):
            raise CheckpointError(
                f"{path}: entry {key!r} is a {type(value).__name__}, not a tensor"
            )
        value = value.detach().cpu()
        state[key] = value.float().numpy() if value.is_floating_point() else value.numpy()
    return state


def _to_float32(x: np.ndarray) -> np.ndarray:
    return x.astype(np.float32) if np.issubdtype(x.dtype, np.floating) or x.dtype.kind == "V" else x


def normalise_keys(state: Mapping[str, Any]) -> dict[str, Any]:
    """Removes a prefix shared by every key (`module.`, `backbone.`, `dinov2.`) and
    flattens the official repo's chunked blocks (`blocks.<chunk>.<i>.` -> `blocks.<i>.`;
    the chunks keep global block indices)."""
    state = dict(state)
    stripped = True
    while stripped:
        stripped = False
        for prefix in _PREFIXES:
            if state and all(k.startswith(prefix) for k in state):
                state = {k[len(prefix) :]: v for k, v in state.items()}
                stripped = True
    chunked = re.compile(r"^blocks\.\d+\.(\d+\.)")
    if any(chunked.match(k) for k in state):
        state = {chunked.sub(r"blocks.\1", k): v for k, v in state.items()}
    return state


# --------------------------------------------------------------------------- inspecting


def detect_format(state: Mapping[str, Any]) -> str:
    """One of FORMATS. Without registers and without `mask_token` the official and
    timm layouts coincide; such a file is reported as timm."""
    keys = set(state)
    if any(k.startswith("embeddings.") for k in keys):
        return "hf_v5" if any(".attention.q_proj." in k for k in keys) else "hf"
    if "reg_token" in keys:
        return "timm"
    if "register_tokens" in keys or "mask_token" in keys:
        return "official"
    if "cls_token" in keys or "patch_embed.proj.weight" in keys:
        return "timm"
    sample = ", ".join(sorted(keys)[:6])
    raise CheckpointError(
        f"not a DINOv2 state dict: found neither the official/timm keys (cls_token, "
        f"patch_embed.proj.weight) nor the Hugging Face ones (embeddings.*); its keys start "
        f"with {sample}"
    )


def inspect_dinov2(state: Mapping[str, Any], fmt: str | None = None) -> Dinov2Source:
    """Reads the architecture of a DINOv2 state dict from its keys and shapes."""
    state = normalise_keys(state)
    fmt = fmt or detect_format(state)
    if fmt not in FORMATS:
        raise CheckpointError(f"unknown DINOv2 layout {fmt!r}; expected one of {FORMATS}")
    names, blocks = _EMBED_NAMES[fmt], _BLOCK_NAMES[fmt]

    def shape(key: str) -> tuple[int, ...]:
        return tuple(np.shape(state[key])) if key in state else ()

    patch = shape(names["patch"] + ".weight")
    width = patch[0] if patch else (shape(names["cls"]) or (0,))[-1]
    block_re = re.compile("^" + re.escape(names["block"]).replace(r"\{\}", r"(\d+)"))
    block_ids = {int(m.group(1)) for k in state if (m := block_re.match(k))}
    fc1 = shape(names["block"].format(0) + blocks["fc1"] + ".weight")
    reg = shape(names["reg"])
    pos = shape(names["pos"])
    rows = pos[1] if len(pos) == 3 else 0
    grid, has_cls = _grid_side(rows)
    return Dinov2Source(
        format=fmt,
        width=int(width),
        depth=max(block_ids) + 1 if block_ids else 0,
        mlp_dim=int(fc1[0]) if fc1 else 0,
        patch_size=int(patch[-1]) if patch else 0,
        num_registers=int(math.prod(reg[:-1])) if reg else 0,
        grid=grid,
        pos_has_cls=has_cls,
    )


def _grid_side(rows: int) -> tuple[int, bool]:
    """Row count of a positional table -> (grid side, has a cls row); (0, False) if neither."""
    side = math.isqrt(rows)
    if rows and side * side == rows:
        return side, False
    side = math.isqrt(max(rows - 1, 0))
    if rows > 1 and side * side == rows - 1:
        return side, True
    return 0, False


def _check_supported(state: Mapping[str, Any], source: Dinov2Source, name: str) -> None:
    swiglu = sorted(k for k in state if any(m in k for m in _SWIGLU_MARKERS))
    if swiglu or source.width == VIT_G_WIDTH:
        example = f" (keys like {swiglu[0]})" if swiglu else ""
        raise CheckpointError(
            f"{name} is a DINOv2 ViT-g checkpoint{example}: ViT-g uses a SwiGLU MLP, and the "
            f"NBS encoder implements the GELU MLP of the S/B/L sizes only"
        )


# --------------------------------------------------------------------------- converting


class _Reader:
    """Takes tensors out of a state dict, recording what is missing, mis-shaped
    and, at the end, left over."""

    def __init__(self, state: Mapping[str, np.ndarray]):
        self.state = state
        self.used: set[str] = set()
        self.missing: list[str] = []
        self.mismatched: list[str] = []

    def take(self, key: str, shape: Sequence[int]) -> np.ndarray | None:
        if key not in self.state:
            self.missing.append(key)
            return None
        self.used.add(key)
        value = np.asarray(self.state[key])
        if tuple(value.shape) != tuple(shape):
            self.mismatched.append(f"{key}: file {tuple(value.shape)}, config {tuple(shape)}")
            return None
        return value.astype(np.float32)

    def drop(self, key: str) -> None:
        if key in self.state:
            self.used.add(key)

    def unused(self) -> list[str]:
        return sorted(set(self.state) - self.used, key=_natural_key)


def _natural_key(key: str) -> list:
    return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", key)]


def encoder_param_shapes(config: ConfigDict, **overrides: Any) -> dict:
    """The encoder parameter tree of a config as ShapeDtypeStructs (nothing
    allocated), in its layer layout unless `overrides` (Encoder fields) say
    otherwise."""
    encoder = build_encoder(config.model, dtype=jnp.float32, **overrides)
    views = 2 if config.model.view_embedding else 1
    p = config.model.patch_size
    images = jnp.zeros((1, views, p, p, 3), jnp.float32)
    boxed = jax.eval_shape(
        lambda r: encoder.init(r, images, (encoder.config.depth - 1,)), jax.random.key(0)
    )
    return nn.unbox(boxed["params"])


def _fresh_view_embed(config: ConfigDict) -> np.ndarray:
    """The encoder's own initial `view_embed`. Under jit XLA drops every other
    parameter's initialisation, since only this one is returned."""
    encoder = build_encoder(config.model, dtype=jnp.float32)
    p = config.model.patch_size
    images = jnp.zeros((1, 2, p, p, 3), jnp.float32)
    init = jax.jit(
        lambda r: nn.unbox(encoder.init(r, images, (encoder.config.depth - 1,)))["params"][
            "view_embed"
        ]
    )
    return np.asarray(init(jax.random.key(config.seed)), np.float32)


def convert_dinov2(
    state: Mapping[str, np.ndarray],
    config: ConfigDict,
    *,
    fmt: str | None = None,
    name: str = "the DINOv2 state dict",
) -> dict:
    """Maps a DINOv2 state dict (from `load_torch_state`) onto the encoder of
    `config`: returns the `encoder` parameter subtree as float32 numpy arrays.

    `fmt` overrides the detected layout (one of FORMATS). Raises a
    CheckpointError naming missing keys, unused keys and shape mismatches.
    The tensors are mapped layer by layer; for a scanned encoder
    (`model.scan_layers`) the layers are then stacked into its segments.
    """
    state = normalise_keys(state)
    source = inspect_dinov2(state, fmt)
    _check_supported(state, source, name)
    expected = encoder_param_shapes(config, scan_layers=False)
    reader = _Reader(state)
    params = _map_tensors(reader, source, expected)

    unused = reader.unused()
    if reader.missing or reader.mismatched or unused:
        raise CheckpointError(_mismatch_report(name, source, config, expected, reader, unused))
    if "view_embed" in expected:
        params["view_embed"] = _fresh_view_embed(config)
    check_tree_matches(expected, params, f"the conversion of {name}")
    if config.model.scan_layers:
        params = stack_layers(params, build_encoder(config.model).segments())
    return params


def _map_tensors(reader: _Reader, source: Dinov2Source, expected: dict) -> dict:
    names = _EMBED_NAMES[source.format]
    width = expected["cls_token"].shape[0]
    patch = expected["patch_embed"]["kernel"].shape[0]
    num_registers = expected["register_tokens"].shape[0] if "register_tokens" in expected else 0
    pos_grid = expected["pos_embed"].shape[0]
    depth = sum(1 for k in expected if k.startswith("block_"))
    params: dict[str, Any] = {}

    kernel = reader.take(names["patch"] + ".weight", (width, 3, patch, patch))
    params["patch_embed"] = {
        # torch's conv weight is (out, in, kh, kw); ours is a matmul over (kh, kw, c) patches.
        "kernel": None if kernel is None else kernel.transpose(2, 3, 1, 0),
        "bias": reader.take(names["patch"] + ".bias", (width,)),
    }

    cls = reader.take(names["cls"], (1, 1, width))
    pos = _take_pos(reader, names["pos"], source, width)
    if pos is not None and cls is not None:
        cls_row, grid = pos
        params["cls_token"] = cls.reshape(width) + cls_row
        params["pos_embed"] = upsample_grid(grid, pos_grid)
    else:
        params["cls_token"] = params["pos_embed"] = None

    if num_registers:
        reg = reader.take(names["reg"], (1, num_registers, width))
        params["register_tokens"] = None if reg is None else reg.reshape(num_registers, width)
    else:
        if names["reg"] in reader.state:
            reader.drop(names["reg"])
            reader.mismatched.append(
                f"{names['reg']}: the file has {source.num_registers} registers, the config "
                f"none (model.num_registers=0)"
            )
    reader.drop(names["mask"])  # pretraining-only iBOT mask token, see the module doc

    for i in range(depth):
        target = expected[f"block_{i:02d}"]
        params[f"block_{i:02d}"] = _map_block(
            reader, names["block"].format(i), _BLOCK_NAMES[source.format], target
        )
    params["norm"] = _layer_norm(reader, names["norm"], width)
    return params


def _take_pos(
    reader: _Reader, key: str, source: Dinov2Source, width: int
) -> tuple[np.ndarray, np.ndarray] | None:
    """-> (cls position row, or zeros if already folded; (S, S, D) patch grid)."""
    if key not in reader.state:
        reader.missing.append(key)
        return None
    reader.used.add(key)
    shape = tuple(np.shape(reader.state[key]))
    ok = len(shape) == 3 and shape[0] == 1 and shape[2] == width and source.grid > 0
    if ok and source.format in ("official", "hf", "hf_v5") and not source.pos_has_cls:
        ok = False  # these layouts always keep the cls row
    if not ok:
        rows = "1 + S*S rows" if source.format != "timm" else "S*S or 1 + S*S rows"
        reader.mismatched.append(f"{key}: file {shape}, config (1, {rows}, {width})")
        return None
    table = np.asarray(reader.state[key], np.float32)[0]
    start = int(source.pos_has_cls)
    cls_row = table[0] if source.pos_has_cls else np.zeros(width, np.float32)
    return cls_row, table[start:].reshape(source.grid, source.grid, width)


def _layer_norm(reader: _Reader, key: str, width: int) -> dict:
    return {
        "scale": reader.take(key + ".weight", (width,)),
        "bias": reader.take(key + ".bias", (width,)),
    }


def _dense(reader: _Reader, key: str, d_in: int, d_out: int) -> dict:
    kernel = reader.take(key + ".weight", (d_out, d_in))  # torch Linear: (out, in)
    return {
        "kernel": None if kernel is None else kernel.T,
        "bias": reader.take(key + ".bias", (d_out,)),
    }


def _map_block(reader: _Reader, prefix: str, names: dict, target: dict) -> dict:
    width, heads, head_dim = target["attn"]["query"]["kernel"].shape
    mlp_dim = target["mlp"]["fc1"]["kernel"].shape[1]
    inner = heads * head_dim

    def heads_kernel(w):  # torch (H*hd, D) -> ours (D, H, hd)
        return None if w is None else w.T.reshape(width, heads, head_dim)

    def heads_bias(b):
        return None if b is None else b.reshape(heads, head_dim)

    attn = {}
    if "qkv" in names:  # one fused projection, rows [q | k | v], head-major within each
        w = reader.take(prefix + names["qkv"] + ".weight", (3 * inner, width))
        b = reader.take(prefix + names["qkv"] + ".bias", (3 * inner,))
        for j, part in enumerate(("query", "key", "value")):
            rows = slice(j * inner, (j + 1) * inner)
            attn[part] = {
                "kernel": heads_kernel(None if w is None else w[rows]),
                "bias": heads_bias(None if b is None else b[rows]),
            }
    else:
        for part in ("query", "key", "value"):
            attn[part] = {
                "kernel": heads_kernel(
                    reader.take(prefix + names[part] + ".weight", (inner, width))
                ),
                "bias": heads_bias(reader.take(prefix + names[part] + ".bias", (inner,))),
            }
    out = reader.take(prefix + names["out"] + ".weight", (width, inner))
    attn["out"] = {
        "kernel": None if out is None else out.T.reshape(heads, head_dim, width),
        "bias": reader.take(prefix + names["out"] + ".bias", (width,)),
    }
    return {
        "norm1": _layer_norm(reader, prefix + names["norm1"], width),
        "attn": attn,
        "ls1": {"scale": reader.take(prefix + names["ls1"], (width,))},
        "norm2": _layer_norm(reader, prefix + names["norm2"], width),
        "mlp": {
            "fc1": _dense(reader, prefix + names["fc1"], width, mlp_dim),
            "fc2": _dense(reader, prefix + names["fc2"], mlp_dim, width),
        },
        "ls2": {"scale": reader.take(prefix + names["ls2"], (width,))},
    }


def _compact_blocks(keys: Sequence[str]) -> list[str]:
    """Lists whole missing/unused blocks as one line each, runs of them as one:
    `blocks.12-23.* (14 keys each)`, so that a depth mismatch reads at a glance."""
    pattern = re.compile(r"^(.*?(?:blocks|layer)\.)(\d+)\.")
    groups: dict[tuple[str, int], list[str]] = {}
    for key in keys:
        if m := pattern.match(key):
            groups.setdefault((m.group(1), int(m.group(2))), []).append(key)
    collapsed = {g: len(v) for g, v in groups.items() if len(v) >= 4}
    lines, done = [], set()
    for key in keys:
        m = pattern.match(key)
        group = (m.group(1), int(m.group(2))) if m else None
        if group not in collapsed:
            lines.append(key)
            continue
        if group in done:
            continue
        prefix, start = group
        end = start
        while (prefix, end + 1) in collapsed and collapsed[(prefix, end + 1)] == collapsed[group]:
            end += 1
        done.update((prefix, i) for i in range(start, end + 1))
        span = f"{start}" if end == start else f"{start}-{end}"
        each = " each" if end > start else ""
        lines.append(f"{prefix}{span}.* ({collapsed[group]} keys{each})")
    return lines


def _listing(title: str, items: Sequence[str], compact: bool = False, limit: int = 12) -> list[str]:
    if not items:
        return []
    count = len(items)
    if compact:
        items = _compact_blocks(items)
    lines = [f"  {title} ({count}):"]
    lines += [f"    {item}" for item in items[:limit]]
    if len(items) > limit:
        lines.append(f"    ... and {len(items) - limit} more")
    return lines


def _mismatch_report(
    name: str,
    source: Dinov2Source,
    config: ConfigDict,
    expected: dict,
    reader: _Reader,
    unused: list[str],
) -> str:
    width, heads, _ = expected["block_00"]["attn"]["query"]["kernel"].shape
    depth = sum(1 for k in expected if k.startswith("block_"))
    m = config.model
    lines = [
        f"{name} does not match the encoder of the config:",
        f"  file:   {source.describe()}",
        f"  config: model.size={m.size!r}: width {width}, depth {depth}, {heads} heads, "
        f"MLP {expected['block_00']['mlp']['fc1']['kernel'].shape[1]}, patch {m.patch_size}, "
        f"{m.num_registers} registers (model.num_registers)",
    ]
    lines += _listing("missing keys", sorted(reader.missing, key=_natural_key), compact=True)
    lines += _listing("unused keys", unused, compact=True)
    lines += _listing("shape mismatches", reader.mismatched)
    return "\n".join(lines)


# --------------------------------------------------------------------------- running


def run_dinov2(
    params: Mapping[str, Any],
    config: ConfigDict,
    images: jax.Array | np.ndarray,
    layers: Sequence[int],
    **overrides: Any,
) -> list[jax.Array]:
    """Runs the encoder as a plain single-image DINOv2: one view, no view embedding.

    images: (B, H, W, 3) in [0, 1] (ImageNet normalisation is applied inside);
    H and W multiples of the patch size. Returns, for each of `layers` (0-based),
    the final-LayerNorm-ed tokens (B, 1 + R + h*w, D) in the order [cls,
    registers, patches], in float32 unless `overrides` (Encoder fields, e.g.
    attention="blocked") say otherwise.
    """
    layers = tuple(int(i) for i in layers)
    # Unrolled, whatever the config says: any layer may be asked for, while a
    # scanned encoder returns only its segments' last layers.
    kwargs = {"view_embedding": False, "dtype": jnp.float32, "remat": False, **overrides}
    encoder = build_encoder(config.model, **{"scan_layers": False, **kwargs})
    params = {k: v for k, v in unstack_layers(dict(params)).items() if k != "view_embed"}

    @jax.jit
    def forward(p, x):
        return [t[:, 0] for t in encoder.apply({"params": p}, x[:, None], layers)]

    return forward(params, jnp.asarray(images, jnp.float32))


# --------------------------------------------------------------------------- checkpoints


def save_encoder_checkpoint(
    directory: str | Path, params: Mapping[str, Any], config: ConfigDict, *, source: str, fmt: str
) -> Path:
    """Writes `{"encoder": params}` as step 0 of an orbax checkpoint under
    `<directory>/checkpoints/`, marked `meta.partial = "encoder"`; stage-1
    training reads it through `init_from` (see `load_encoder_checkpoint`)."""
    meta = {"source": str(source), "format": fmt, "partial": "encoder"}
    return save_checkpoint(directory, 0, {"encoder": dict(params)}, config, meta=meta)


def load_encoder_checkpoint(
    path: str | Path, config: ConfigDict | None = None
) -> tuple[ConfigDict, dict]:
    """(config, encoder params) from a converted checkpoint or a full NBS one.

    `path` is a workdir, a checkpoint root or a step directory. The encoder
    subtree is validated against the encoder of `config` (default: the saved
    config), so that a training config that needs other shapes (another size,
    PE grid, number of registers) fails here, naming the parameters.
    """
    root, step = find_checkpoint(path)
    config = config or load_config_from_checkpoint(path)
    with manager(root, read_only=True) as mngr:
        try:
            restored = mngr.restore(
                step, args=ocp.args.Composite(params=ocp.args.StandardRestore())
            )
        except Exception as e:  # orbax raises many types for a missing/corrupt item
            raise CheckpointError(f"cannot restore params from {root / str(step)}: {e}") from e
    params = restored["params"]
    if not isinstance(params, Mapping) or "encoder" not in params:
        raise CheckpointError(f"checkpoint {root / str(step)} has no 'encoder' parameters")
    encoder = jax.tree.map(np.asarray, dict(params["encoder"]))
    expected = encoder_param_shapes(config)
    encoder = relayout(encoder, layout_of(encoder), layout_of(expected))  # scanned or not
    check_tree_matches(expected, encoder, f"encoder of checkpoint {root / str(step)}")
    return config, encoder
