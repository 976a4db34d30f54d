"""`nbs export`: a checkpoint's forward pass as a serialized StableHLO bundle.

    nbs export --checkpoint DIR --resolution 546x966 --batch 4 -o model.jax

The bundle runs without the training code through the one-file loader
`nbs_jax/inference/exported.py` (jax and numpy only):

    ExportedStereo("model.jax")(left, right)  # float (N, H, W, 3) in [0, 1] -> disparity
"""

from __future__ import annotations

import argparse
from pathlib import Path

from nbs_jax.errors import ConfigError

HELP = "serialize a checkpoint's jitted forward pass with jax.export (StableHLO)"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--checkpoint", required=True, help="workdir, checkpoint root or step")
    parser.add_argument("-o", "--output", required=True, help="bundle to write, e.g. model.jax")
    parser.add_argument("--resolution", help="input HxW (default: the checkpoint's native one)")
    parser.add_argument("--batch", type=int, default=1, help="fixed batch size of the export")
    parser.add_argument(
        "--weights",
        default="embedded",
        choices=("embedded", "separate"),
        help="fold the weights into the module, or pass them as arguments from <name>.weights.npz",
    )
    parser.add_argument("--dtype", choices=("fp32", "bf16", "fp16"), help="compute dtype")
    parser.add_argument("--attention", choices=("xla", "blocked", "cudnn"))
    parser.add_argument(
        "--platforms",
        default="cpu,cuda",
        help="comma-separated platforms to lower for (cpu, cuda, rocm, tpu)",
    )


def run(args: argparse.Namespace) -> int:
    from nbs_jax.inference.export import export_checkpoint

    platforms = tuple(p.strip() for p in args.platforms.split(",") if p.strip())
    if not platforms:
        raise ConfigError("--platforms names no platform")
    written = export_checkpoint(
        args.checkpoint,
        Path(args.output),
        batch=args.batch,
        resolution=args.resolution,
        dtype=args.dtype,
        attention=args.attention,
        weights=args.weights,
        platforms=platforms,
    )
    for path in written:
        print(f"wrote {path} ({path.stat().st_size / 2**20:.1f} MiB)")
    return 0
