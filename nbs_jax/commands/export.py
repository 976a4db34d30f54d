"""`nbs export`: a checkpoint's forward pass as a StableHLO bundle or an ONNX graph.

    nbs export --checkpoint DIR --resolution 546x966 --batch 4 -o model.jax
    nbs export --checkpoint DIR --format onnx [--dtype fp16] [--verify] -o model.onnx

The StableHLO bundle runs without the training code through the one-file
loader `nbs_jax/inference/bundle_runner.py` (jax and numpy only):

    ExportedStereo("model.jax")(left, right)  # float (N, H, W, 3) in [0, 1] -> disparity

The ONNX file runs in onnxruntime (or TensorRT): inputs `left`, `right` float32
(batch, H, W, 3) in [0, 1], output `disparity` (batch, H, W); the batch is
dynamic unless --batch fixes it (see `nbs_jax.inference.onnx_export`).
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import TYPE_CHECKING, Any

from nbs_jax.config import parse_resolution
from nbs_jax.errors import ConfigError

if TYPE_CHECKING:
    from nbs_jax.config import ConfigDict

HELP = "export a checkpoint's forward pass: jax.export (StableHLO) bundle or ONNX graph"

FORMATS = ("stablehlo", "onnx")
DEFAULT_PLATFORMS = "cpu,cuda"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--checkpoint", required=True, help="workdir, checkpoint root or step")
    parser.add_argument(
        "-o", "--output", required=True, help="file to write, e.g. model.jax or model.onnx"
    )
    parser.add_argument(
        "--format",
        choices=FORMATS,
        default="stablehlo",
        help="stablehlo: jax.export bundle (default); onnx: ONNX graph via jax2onnx",
    )
    parser.add_argument("--resolution", help="input HxW (default: the checkpoint's native one)")
    parser.add_argument(
        "--batch",
        type=int,
        help="fixed batch size (default: 1 for stablehlo, dynamic for onnx)",
    )
    parser.add_argument(
        "--dtype",
        choices=("fp32", "bf16", "fp16"),
        help="compute dtype (stablehlo: default the config's; onnx: fp32, the default, or fp16)",
    )
    parser.add_argument(
        "--verify",
        action="store_true",
        help="run the written file on random pairs and print its max abs difference (px) "
        "from the JAX forward pass",
    )
    stablehlo = parser.add_argument_group("stablehlo only")
    stablehlo.add_argument(
        "--weights",
        choices=("embedded", "separate"),
        help="fold the weights into the module (default), or pass them as arguments from "
        "<name>.weights.npz",
    )
    stablehlo.add_argument("--attention", choices=("xla", "blocked", "cudnn"))
    stablehlo.add_argument(
        "--platforms",
        help=f"comma-separated platforms to lower for: cpu, cuda, rocm, tpu "
        f"(default {DEFAULT_PLATFORMS})",
    )
    onnx = parser.add_argument_group("onnx only")
    onnx.add_argument("--opset", type=int, help="ONNX opset (default 17)")


def _check_options(args: argparse.Namespace) -> None:
    """Refuses options of the other format and plain mistakes before anything loads."""
    if args.format == "onnx":
        given = [f"--{n}" for n in ("weights", "attention", "platforms") if getattr(args, n)]
        if given:
            raise ConfigError(
                f"{', '.join(given)} apply to --format stablehlo; an ONNX graph holds its "
                "weights and uses the einsum attention, which ONNX runtimes fuse themselves"
            )
        if args.dtype == "bf16":
            raise ConfigError("ONNX export supports --dtype fp32 or fp16, got 'bf16'")
    elif args.opset is not None:
        raise ConfigError("--opset applies to --format onnx")
    if args.batch is not None and args.batch < 1:
        raise ConfigError(f"--batch must be at least 1, got {args.batch}")
    if args.resolution is not None:
        parse_resolution(args.resolution)


def _run_onnx(
    args: argparse.Namespace, config: ConfigDict, params: Any
) -> tuple[list[Path], str | None]:
    from nbs_jax.inference import onnx_export

    written = onnx_export.export_onnx(
        config,
        params,
        Path(args.output),
        resolution=args.resolution,
        dtype=args.dtype,
        batch=args.batch,
        opset=args.opset or onnx_export.DEFAULT_OPSET,
        checkpoint=args.checkpoint,
    )
    if not args.verify:
        return written, None
    diffs = onnx_export.verify(written[0], config, params)
    scale = diffs.pop("max_disparity")
    meta = onnx_export.onnx_metadata(written[0])
    against = ", ".join(f"{v:.3g} px vs {k}" for k, v in diffs.items())
    return written, (
        f"verify ({meta['dtype']}; onnxruntime CPU vs JAX on random pairs at "
        f"{meta['height']}x{meta['width']}): max abs diff {against} "
        f"(disparities up to {scale:.3g} px)"
    )


def _run_stablehlo(
    args: argparse.Namespace, config: ConfigDict, params: Any
) -> tuple[list[Path], str | None]:
    from nbs_jax.inference.stablehlo_export import verify_bundle, write_export

    platforms = tuple(p.strip() for p in (args.platforms or DEFAULT_PLATFORMS).split(","))
    platforms = tuple(p for p in platforms if p)
    if not platforms:
        raise ConfigError("--platforms names no platform")
    written = write_export(
        config,
        params,
        Path(args.output),
        batch=1 if args.batch is None else args.batch,
        resolution=args.resolution,
        dtype=args.dtype,
        attention=args.attention,
        weights=args.weights or "embedded",
        platforms=platforms,
        checkpoint=args.checkpoint,
    )
    if not args.verify:
        return written, None
    try:
        diff = verify_bundle(written[0], config, params)
    except ValueError as e:  # exported for a platform this machine lacks
        raise ConfigError(f"--verify: {e}") from e
    return written, f"verify (bundle vs live JAX on random pairs): max abs diff {diff:.3g} px"


def run(args: argparse.Namespace) -> int:
    from nbs_jax.checkpoint import load_checkpoint

    _check_options(args)
    config, params = load_checkpoint(args.checkpoint)
    export = _run_onnx if args.format == "onnx" else _run_stablehlo
    written, verified = export(args, config, params)
    for path in written:
        print(f"wrote {path} ({path.stat().st_size / 2**20:.1f} MiB)")
    if verified:
        print(verified)
    return 0
