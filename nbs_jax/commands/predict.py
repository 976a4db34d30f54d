"""`nbs predict`: disparity, colour view, depth and point clouds for stereo pairs.

    nbs predict --checkpoint DIR LEFT RIGHT -o OUT      one pair, two folders or two globs
    nbs predict --checkpoint DIR FOLDER_OR_GLOB -o OUT  pairs found inside by their names

Pairs are matched by name with the side marker taken out: `im0`/`im1`
(Middlebury, ETH3D), `left`/`right`, `_L`/`_R` (and `-l`, `.r`, ...), KITTI's
`image_2`/`image_3` and `colored_0`/`colored_1` folders, or simply the same
file name in two folders. Each pair writes, under OUT,

    <name>.pfm            float32 disparity (pixels, left view)
    <name>_disp16.png     uint16 disparity * 256, 0 = invalid (KITTI's format)
    <name>_color.png      turbo colour view
    <name>_depth.npy      depth in metres (inf = invalid)         with calibration
    <name>.ply            coloured point cloud (metres)           with calibration
"""

from __future__ import annotations

import argparse
import glob
import re
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path, PurePath

import numpy as np
from tqdm import tqdm

from nbs_jax.config import parse_resolution
from nbs_jax.errors import InputError

CalibLike = str | Path | dict | None

HELP = "predict disparity (and depth / point clouds) for stereo pairs with a checkpoint"

IMAGE_SUFFIXES = {".png", ".jpg", ".jpeg", ".bmp", ".ppm", ".pgm", ".tif", ".tiff", ".webp"}
DISP16_SCALE = 256.0
CALIB_NAMES = ("calib.txt", "calib.json")

# Markers of the view inside a file or folder name. Each pattern's group 1 is the
# marker, mapped to "left" / "right"; what remains of the path is the pair key.
_SIDE_MARKERS: tuple[tuple[re.Pattern, dict[str, str]], ...] = (
    (re.compile(r"(?<![a-z0-9])(im[01])(?![a-z0-9])", re.I), {"im0": "left", "im1": "right"}),
    (re.compile(r"(?<![a-z])(left|right)(?![a-z])", re.I), {"left": "left", "right": "right"}),
    (re.compile(r"(?:^|(?<=[_\-. ]))([lr])(?=$|[_\-. ])", re.I), {"l": "left", "r": "right"}),
    (
        re.compile(r"^(image_[23]|colored_[01])$", re.I),
        {"image_2": "left", "image_3": "right", "colored_0": "left", "colored_1": "right"},
    ),
)
_MARK = "{}"


@dataclass(frozen=True)
class PairFiles:
    name: str
    left: Path
    right: Path


def split_side(path: PurePath) -> tuple[str | None, str]:
    """A relative path -> (its view or None, its key with the marker replaced).

    The last marker found wins (`left/scene_R.png` is ambiguous and counts as
    right); a path with markers of both sides is not a view of a pair.
    """
    parts = [*path.parent.parts, path.stem]
    sides: list[str] = []
    for i, part in enumerate(parts):
        for pattern, meaning in _SIDE_MARKERS:
            found = [meaning[m.group(1).lower()] for m in pattern.finditer(part)]
            if found:
                sides += found
                parts[i] = pattern.sub(_MARK, part)
                break
    if len(set(sides)) != 1:
        return None, "/".join(parts)
    return sides[0], "/".join(parts)


def pair_name(key: str, fallback: str = "pair") -> str:
    """'scene1/{}' -> 'scene1', '{}/0001' -> '0001', '0007_{}' -> '0007'."""
    pieces = []
    for part in key.split("/"):
        part = part.replace(_MARK, "").strip("_-. ")
        part = re.sub(r"[_\-. ]{2,}", "_", part)
        if part:
            pieces.append(part)
    return "_".join(pieces) or fallback


def _has_magic(text: str) -> bool:
    return any(c in text for c in "*?[")


def _glob_root(pattern: str) -> Path:
    parts = Path(pattern).parts
    fixed = parts[: next(i for i, p in enumerate(parts) if _has_magic(p))]
    return Path(*fixed) if fixed else Path(".")


def list_images(spec: str) -> tuple[Path, list[Path]]:
    """A folder (searched recursively) or a glob -> (its root, the images in it, sorted)."""
    if _has_magic(spec):
        root = _glob_root(spec)
        files = [Path(p) for p in glob.glob(spec, recursive=True)]
    else:
        root = Path(spec)
        if not root.is_dir():
            raise InputError(f"not a folder, file or glob: {spec}")
        files = list(root.rglob("*"))
    images = sorted(p for p in files if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES)
    if not images:
        raise InputError(f"no images ({', '.join(sorted(IMAGE_SUFFIXES))}) found in {spec}")
    return root, images


def _keyed(root: Path, files: list[Path]) -> dict[str, Path]:
    out: dict[str, Path] = {}
    for f in files:
        _, key = split_side(f.relative_to(root))
        if key in out:
            raise InputError(f"{out[key]} and {f} map to the same pair name")
        out[key] = f
    return out


def _check_exists(*specs: str) -> None:
    for spec in specs:
        if not _has_magic(spec) and not Path(spec).exists():
            raise InputError(f"no such file or folder: {spec}")


def find_pairs(left: str, right: str | None = None) -> list[PairFiles]:
    """Pairs from two files, two folders/globs, or one folder/glob holding both views."""
    _check_exists(*(s for s in (left, right) if s is not None))
    if right is not None and Path(left).is_file() and Path(right).is_file():
        path = Path(left)
        return _named({split_side(PurePath(path.name))[1]: (path, Path(right))}, path.parent)
    if right is not None:
        if Path(left).is_file() or Path(right).is_file():
            raise InputError(f"give two files or two folders/globs, not a mix: {left}, {right}")
        root, images = list_images(left)
        lefts, rights = _keyed(root, images), _keyed(*list_images(right))
        keys = sorted(set(lefts) & set(rights))
        if not keys:
            raise InputError(f"no image in {left} has a partner of the same name in {right}")
        _warn_unmatched(set(lefts) - set(keys), lefts, right)
        _warn_unmatched(set(rights) - set(keys), rights, left)
        return _named({k: (lefts[k], rights[k]) for k in keys}, root)
    root, images = list_images(left)
    sides: dict[str, dict[str, Path]] = {"left": {}, "right": {}}
    for f in images:
        side, key = split_side(f.relative_to(root))
        if side is not None:
            sides[side][key] = f
    keys = sorted(set(sides["left"]) & set(sides["right"]))
    if not keys:
        raise InputError(
            f"found no left/right pairs in {left} (names need a side marker such as "
            "im0/im1, left/right or _L/_R; or pass LEFT and RIGHT folders)"
        )
    return _named({k: (sides["left"][k], sides["right"][k]) for k in keys}, root)


def find_singles(spec: str) -> list[PairFiles]:
    """Monocular inputs: one image, or every image of a folder/glob (right = left)."""
    _check_exists(spec)
    if Path(spec).is_file():
        return find_pairs(spec, spec)
    root, images = list_images(spec)
    return _named({split_side(f.relative_to(root))[1]: (f, f) for f in images}, root)


def _named(pairs: dict[str, tuple[Path, Path]], root: Path) -> list[PairFiles]:
    """Pair names from keys; a pair whose key is only a side marker takes the
    name of its folder (Middlebury's `Adirondack/im0.png`)."""
    fallback = pair_name(split_side(PurePath(root.resolve().name))[1], fallback="pair")
    out = [PairFiles(pair_name(key, fallback), *files) for key, files in sorted(pairs.items())]
    names = [p.name for p in out]
    if len(set(names)) != len(names):  # distinct keys can clean up to one name
        out = [PairFiles(f"{p.name}_{i:04d}", p.left, p.right) for i, p in enumerate(out)]
    return out


def _warn_unmatched(keys: set[str], files: dict[str, Path], other: str) -> None:
    if keys:
        example = files[sorted(keys)[0]]
        print(
            f"nbs predict: {len(keys)} images without a partner in {other}, e.g. {example}",
            file=sys.stderr,
        )


def find_calib(left: Path) -> Path | None:
    """calib.txt / calib.json next to the left image or one folder up."""
    for folder in (left.parent, left.parent.parent):
        for name in CALIB_NAMES:
            if (folder / name).is_file():
                return folder / name
    return None


# --------------------------------------------------------------------------- command


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("left", help="left image, folder or glob (or one folder/glob with both)")
    parser.add_argument("right", nargs="?", help="right image, folder or glob")
    parser.add_argument("--checkpoint", required=True, help="workdir, checkpoint root or step")
    parser.add_argument("-o", "--output", required=True, help="output folder")
    parser.add_argument("--config", help="check the checkpoint against this config file")
    parser.add_argument("--resolution", help="native HxW (default: the checkpoint's)")
    parser.add_argument("--resize-mode", default="resize", choices=("resize", "pad", "fit"))
    parser.add_argument("--dtype", choices=("fp32", "bf16", "fp16"), help="compute dtype")
    parser.add_argument("--attention", choices=("xla", "blocked", "cudnn"))
    parser.add_argument("--batch", type=int, default=1, help="pairs per compiled batch")
    parser.add_argument("--mono", action="store_true", help="zero the right image (monocular)")
    calib = parser.add_argument_group("calibration (adds depth and point clouds)")
    calib.add_argument(
        "--calib",
        help="calib.txt (Middlebury/ETH3D), calib.json (XYZ-IBD), or 'auto' to use the "
        "calib.txt/json next to each left image",
    )
    calib.add_argument("--fx", type=float, help="focal length in pixels")
    calib.add_argument("--baseline", type=float, help="baseline in metres")
    calib.add_argument("--doffs", type=float, default=0.0, help="cx(right) - cx(left), pixels")
    calib.add_argument("--cx", type=float, help="principal point (default: image centre)")
    calib.add_argument("--cy", type=float)
    calib.add_argument("--max-depth", type=float, help="drop farther points from the PLY")
    calib.add_argument("--ascii-ply", action="store_true", help="write text PLY, not binary")


def _calibration(args: argparse.Namespace) -> Callable[[PairFiles], CalibLike]:
    """The calibration of each pair, checked (and a shared file read) up front."""
    from nbs_jax.inference.predictor import load_calib

    given = [name for name in ("calib", "fx", "baseline") if getattr(args, name) is not None]
    if args.calib is not None and len(given) > 1:
        raise InputError("give --calib or --fx/--baseline, not both")
    if args.calib == "auto":
        return lambda pair: find_calib(pair.left)
    if args.calib is not None:
        calib = load_calib(args.calib)
        return lambda pair: calib
    if (args.fx is None) != (args.baseline is None):
        raise InputError("--fx and --baseline go together")
    if args.fx is None:
        return lambda pair: None
    calib = {"fx": args.fx, "baseline": args.baseline, "doffs": args.doffs}
    calib.update({k: v for k, v in (("cx", args.cx), ("cy", args.cy)) if v is not None})
    return lambda pair: load_calib(calib)


def _write(out: Path, pair: PairFiles, prediction, args: argparse.Namespace) -> None:
    from nbs_jax.data import io
    from nbs_jax.inference import geometry

    disparity, valid = prediction.disparity, prediction.valid
    io.write_pfm(out / f"{pair.name}.pfm", np.where(valid, disparity, np.inf))
    disp16 = np.where(valid, np.clip(np.round(disparity * DISP16_SCALE), 1, 65535), 0)
    io.write_png16(out / f"{pair.name}_disp16.png", disp16.astype(np.uint16))
    io.write_image(out / f"{pair.name}_color.png", prediction.colored)
    if prediction.depth is None:
        return
    np.save(out / f"{pair.name}_depth.npy", prediction.depth)
    h, w = disparity.shape
    calib = {"cx": (w - 1) / 2, "cy": (h - 1) / 2, **prediction.calib}
    q = geometry.q_from_calib(calib)
    points, colors = geometry.point_cloud(
        disparity, q, io.read_image(pair.left), valid, max_depth=args.max_depth
    )
    geometry.write_ply(out / f"{pair.name}.ply", points, colors, binary=not args.ascii_ply)


def run(args: argparse.Namespace) -> int:
    from nbs_jax.config import load_config
    from nbs_jax.inference import Predictor

    if args.mono and args.right is None:
        pairs = find_singles(args.left)
    else:
        pairs = find_pairs(args.left, args.right)
    calib_for = _calibration(args)
    if args.calib == "auto":
        missing = [p.left for p in pairs if find_calib(p.left) is None]
        if missing:
            raise InputError(f"--calib auto: no calib.txt/calib.json next to {missing[0]}")
    out = Path(args.output)
    out.mkdir(parents=True, exist_ok=True)
    predictor = Predictor.from_checkpoint(
        args.checkpoint,
        resolution=parse_resolution(args.resolution) if args.resolution else None,
        dtype=args.dtype,
        attention=args.attention,
        batch_size=args.batch,
        resize_mode=args.resize_mode,
        config=load_config(args.config) if args.config else None,
    )
    start = time.perf_counter()
    inputs = ((pair.left, pair.right, calib_for(pair)) for pair in pairs)
    results = predictor.iter_predictions(inputs, mono=args.mono)
    for pair, prediction in tqdm(
        zip(pairs, results, strict=True), total=len(pairs), desc="nbs predict", unit="pair"
    ):
        _write(out, pair, prediction, args)
    seconds = time.perf_counter() - start
    rate = len(pairs) / seconds
    print(f"wrote {len(pairs)} pairs to {out} in {seconds:.1f} s ({rate:.2f} pairs/s)")
    return 0
