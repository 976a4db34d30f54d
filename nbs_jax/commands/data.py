"""`nbs data`: inspect a data source, or pack it into ArrayRecord shards.

    nbs data info --data kitti2015:/data/kitti2015
    nbs data pack --data fsd:/data/FSD --out /data/packed/fsd --shards 64 --skip-bad
    nbs data pack --data eth3d:/data/eth3d --out /data/packed/eth3d --tfds

The packed set opens as `packed:/data/packed/fsd`; with `--tfds` it is also a
TFDS dataset (`tfds.data_source("nbs_stereo", data_dir=OUT/tfds)`).
"""

from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path

import numpy as np

from nbs_jax.data import open_source
from nbs_jax.errors import ConfigError

HELP = "inspect a data source (info) or pack it into ArrayRecord shards (pack)"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="action", required=True, metavar="ACTION")
    info = sub.add_parser("info", help="print a source's length and one sample's contents")
    info.add_argument("--data", required=True, help="KIND:PATH[@key=value,...]")
    info.add_argument("--index", type=int, default=0, help="sample to show (default 0)")

    pack = sub.add_parser("pack", help="write a source as ArrayRecord shards")
    pack.add_argument("--data", required=True, help="KIND:PATH[@key=value,...]")
    pack.add_argument("--out", required=True, help="output directory")
    pack.add_argument("--shards", type=int, default=1, help="number of shard files (default 1)")
    pack.add_argument(
        "--skip-bad", action="store_true", help="leave out samples that fail to decode"
    )
    pack.add_argument(
        "--image-format",
        choices=("auto", "png", "jpeg"),
        default="auto",
        help="auto: keep the source PNG/JPEG bytes when exact, else PNG (default)",
    )
    pack.add_argument("--jpeg-quality", type=int, default=95)
    pack.add_argument(
        "--disparity-codec",
        choices=("zlib", "raw"),
        default="zlib",
        help="zlib (default; small for sparse GT) or raw float32 (fastest to read)",
    )
    pack.add_argument(
        "--workers", type=int, default=0, help="encoding processes (default 0: inline)"
    )
    pack.add_argument("--tfds", action="store_true", help="also write a TFDS dataset in OUT/tfds")
    pack.add_argument("--overwrite", action="store_true", help="replace an existing packed set")
    pack.add_argument("--no-progress", action="store_true", help="no progress bar")


def _describe(name: str, value) -> str:
    if isinstance(value, np.ndarray):
        text = f"{value.shape} {value.dtype}"
        if value.dtype == bool:
            text += f"  {value.mean() * 100:.1f}% true"
        elif value.size and np.issubdtype(value.dtype, np.floating):
            finite = value[np.isfinite(value)]
            if finite.size:
                text += f"  finite range [{finite.min():.3f}, {finite.max():.3f}]"
        return f"  {name:<10} {text}"
    return f"  {name:<10} {json.dumps(value)}"


def _info(args) -> int:
    source = open_source(args.data)
    n = len(source)
    print(f"{args.data}: {n} samples ({type(source).__name__})")
    if not 0 <= args.index < n:
        raise ConfigError(f"--index {args.index} is out of range [0, {n})")
    sample = source[args.index]
    print(f"sample {args.index}:")
    for key, value in sample.items():
        print(_describe(key, value))
    return 0


def _pack(args) -> int:
    from nbs_jax.data.packed import pack

    source = open_source(args.data)
    index = pack(
        source,
        args.out,
        shards=args.shards,
        spec=args.data,
        image_format=args.image_format,
        jpeg_quality=args.jpeg_quality,
        disparity_codec=args.disparity_codec,
        skip_bad=args.skip_bad,
        workers=args.workers,
        overwrite=args.overwrite,
        progress=not args.no_progress,
    )
    print(
        f"packed {index['num_records']} of {len(source)} samples into "
        f"{len(index['shards'])} shard(s) in {args.out} ({len(index['skipped'])} skipped)"
    )
    if args.tfds:
        from nbs_jax.data.tfds_packed import NAME, write_tfds

        data_dir = Path(args.out) / "tfds"
        if args.overwrite and (data_dir / NAME).exists():
            shutil.rmtree(data_dir / NAME)
        written = write_tfds(args.out, data_dir)
        print(f"TFDS dataset '{NAME}' in {written}; read it with")
        print(f"  tfds.data_source('{NAME}', split='train', data_dir='{data_dir}')")
    return 0


def run(args) -> int:
    return _info(args) if args.action == "info" else _pack(args)
