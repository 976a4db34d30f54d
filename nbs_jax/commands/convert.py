"""`nbs convert dinov2`: a DINOv2 torch checkpoint -> an NBS encoder checkpoint.

    nbs convert dinov2 --src dinov2_vitl14_reg4_pretrain.pth --config nbs_vitl_966x546 \\
        --out work/dinov2_vitl14_reg4 [--verify]

The output is an orbax checkpoint holding only `params/encoder` (meta
`partial: encoder`), which stage-1 training loads through `init_from`.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from nbs_jax.commands import add_overrides
from nbs_jax.config import load_config, parse_resolution
from nbs_jax.errors import InputError

HELP = "convert a DINOv2 torch checkpoint (official, timm or Hugging Face) to NBS encoder params"

# --verify fails when a layer's patch tokens differ by more than this, relative
# to their largest magnitude: fp32 agreement measured ~5e-6 on random-weight
# models (tests/test_convert.py), while a swapped q/k or an unfolded cls
# position shows 0.2 to 2.
VERIFY_RTOL = 1e-3


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="kind", required=True, metavar="KIND")
    p = sub.add_parser("dinov2", help="DINOv2 ViT-S/B/L, with or without registers")
    p.add_argument("--src", required=True, help=".pth/.pt/.bin (via torch) or .safetensors file")
    p.add_argument("--config", required=True, help="config file or name in configs/")
    add_overrides(p)
    p.add_argument("--out", required=True, help="output directory (a workdir)")
    p.add_argument(
        "--format",
        choices=("official", "timm", "hf", "hf_v5"),
        default=None,
        help="key layout of --src (default: detected)",
    )
    p.add_argument(
        "--verify",
        action="store_true",
        help="rebuild the torch model (needs torch + timm/transformers), run both on "
        "one random image and print the max abs difference of the patch tokens",
    )
    p.add_argument(
        "--verify-resolution",
        default=None,
        metavar="HxW",
        help="image size for --verify (default: the config's resolution)",
    )
    p.add_argument(
        "--verify-layers",
        default=None,
        metavar="I,J,...",
        help="0-based layers for --verify (default: the decoder's layers)",
    )


def run(args: argparse.Namespace) -> int:
    from nbs_jax.convert.dinov2 import (
        convert_dinov2,
        inspect_dinov2,
        load_torch_state,
        save_encoder_checkpoint,
    )

    config = load_config(args.config, args.overrides)
    out_step = Path(args.out).expanduser() / "checkpoints" / "0"
    if out_step.exists():
        raise InputError(f"{out_step} already exists; choose another --out or remove it")

    state = load_torch_state(args.src)
    source = inspect_dinov2(state, args.format)
    print(f"{args.src}: {source.describe()}")
    params = convert_dinov2(state, config, fmt=args.format, name=str(args.src))
    if source.grid != config.model.pos_grid:
        print(
            f"positional grid resampled {source.grid}x{source.grid} -> "
            f"{config.model.pos_grid}x{config.model.pos_grid} (antialiased bicubic)"
        )
    path = save_encoder_checkpoint(args.out, params, config, source=args.src, fmt=source.format)
    count = sum(int(np.size(v)) for v in _leaves(params))
    print(f"wrote {count:,} encoder parameters to {path}")
    print("view_embed is not in DINOv2: it holds the encoder's fresh initialisation")
    return _verify(args, state, params, config, source) if args.verify else 0


def _leaves(tree):
    if isinstance(tree, dict):
        for value in tree.values():
            yield from _leaves(value)
    else:
        yield tree


def _verify(args, state, params, config, source) -> int:
    from nbs_jax.convert.reference import compare_with_reference, grid_roundtrip_error
    from nbs_jax.model import build_model

    h, w = parse_resolution(args.verify_resolution or config.resolution)
    if args.verify_layers:
        try:
            layers = tuple(int(i) for i in args.verify_layers.split(","))
        except ValueError as e:
            raise InputError(f"--verify-layers {args.verify_layers!r} is not a list of ints") from e
    else:
        layers = build_model(config).config.decoder_layers
    if any(not 0 <= i < source.depth for i in layers):
        raise InputError(f"--verify-layers {layers} must lie in [0, {source.depth})")
    images = np.random.default_rng(0).uniform(size=(1, h, w, 3)).astype(np.float32)
    print(f"verify: one random {h}x{w} image, source {source.grid}x{source.grid} grid, fp32")
    diffs = compare_with_reference(state, config, images, layers, fmt=args.format)
    ok = True
    for d in diffs:
        good = d.max_abs_diff <= VERIFY_RTOL * max(d.max_abs, 1.0)
        ok &= good
        print(
            f"  layer {d.layer:2d}: max abs diff of final-norm patch tokens {d.max_abs_diff:.2e} "
            f"(tokens up to {d.max_abs:.2f}) {'ok' if good else 'MISMATCH'}"
        )
    if source.grid != config.model.pos_grid:
        err, scale = grid_roundtrip_error(state, params, args.format)
        print(
            f"  positional grid {config.model.pos_grid}x{config.model.pos_grid} resampled back to "
            f"{source.grid}x{source.grid}: max abs diff {err:.2e} from the source (values up to "
            f"{scale:.2f}); resampling is a low-pass filter, not the identity"
        )
    return 0 if ok else 1
