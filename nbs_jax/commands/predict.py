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
    <name>_conf.npy       float32 confidence in [0, 1]     with --lr-check or a confidence head
    <name>_conf.png       the confidence as 8-bit gray (255 = 1)             (the same)
    <name>_occ.png        occlusion mask (255 = occluded or outside)    with --lr-check
    <name>_conf_learned.npy, <name>_conf_lr.npy   its two factors      with both
    <name>_depth.npy      depth in metres (inf = invalid)         with calibration
    <name>.ply            coloured point cloud (metres)           with calibration

The confidence is the learned one of a checkpoint whose model has the
confidence head (`model.decoder.confidence`, exp(-b / 1 px) for its expected
error b), the left-right check's with `--lr-check` (exp(-diff / tau)), or
with both their product (nbs_jax.inference.learned_confidence), whose two
factors are then also written.

With `--stereo-calib` (an unrectified rig, see nbs_jax.inference.rectify) the
pair is rectified first; everything of the rectified left view is written as
`<name>_rect*` (`_rect.pfm`, `_rect_disp16.png`, `_rect_color.png`,
`_rect_depth.npy`, `_rect.ply`, `_rect_left.png`, `_rect_right.png`), and,
pixel-aligned with the original left image,

    <name>_depth.npy      depth in the original left camera, T's unit (inf = invalid)
    <name>_points.npy     (H, W, 3) points in the original left camera (NaN = invalid)
    <name>.ply            those points, coloured by the original left image
    rectification_<W>x<H>.json   R1, R2, P1, P2, Q, alpha and the calibration
"""

from __future__ import annotations

import argparse
import sys
import time
from collections import deque
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from tqdm import tqdm

from nbs_jax.config import parse_resolution
from nbs_jax.errors import InputError, NbsError
from nbs_jax.inference.pairs import PairFiles, find_calib, find_pairs, find_singles
from nbs_jax.ops.attention import IMPLEMENTATIONS

if TYPE_CHECKING:  # the command imports jax only when it runs
    from nbs_jax.inference.confidence import LRCheck

CalibLike = str | Path | dict | None

HELP = "predict disparity (and depth / point clouds) for stereo pairs with a checkpoint"

DISP16_SCALE = 256.0


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("left", help="left image, folder or glob (or one folder/glob with both)")
    parser.add_argument("right", nargs="?", help="right image, folder or glob")
    parser.add_argument("--checkpoint", required=True, help="workdir, checkpoint root or step")
    parser.add_argument("-o", "--output", required=True, help="output folder")
    parser.add_argument("--config", help="check the checkpoint against this config file")
    parser.add_argument(
        "--resolution",
        help="native HxW (default: the checkpoint's), or 'input': each pair at its own size, "
        "padded to whole 14-px patches (e.g. 3840x2160 runs as 3850x2170) and cropped back",
    )
    parser.add_argument("--resize-mode", default="resize", choices=("resize", "pad", "fit"))
    parser.add_argument("--dtype", choices=("fp32", "bf16", "fp16"), help="compute dtype")
    parser.add_argument(
        "--attention",
        choices=IMPLEMENTATIONS,
        help="default: the checkpoint's; a checkpoint's 'xla' becomes 'rows' (CPU) or "
        "'blocked' above 16k joint tokens or with --resolution input (memory linear in tokens)",
    )
    parser.add_argument("--batch", type=int, default=1, help="pairs per compiled batch")
    parser.add_argument(
        "--fail-fast",
        action="store_true",
        help="stop at the first pair that cannot be read (default: report it, write the rest, "
        "exit 1 at the end)",
    )
    parser.add_argument("--mono", action="store_true", help="zero the right image (monocular)")
    lr = parser.add_argument_group(
        "left-right check (a second pass on the mirrored, swapped pair, in the same batch)"
    )
    lr.add_argument(
        "--lr-check",
        action="store_true",
        help="write <name>_conf.npy/.png (exp(-|d_L(x) - d_R(x - d_L(x))| / tau), times the "
        "learned confidence of a model with the confidence head) and <name>_occ.png "
        "(disagreement > threshold)",
    )
    lr.add_argument("--lr-tau", type=float, help="confidence scale tau in pixels (default 1)")
    lr.add_argument(
        "--occ-threshold",
        type=float,
        help="disagreement in pixels above which a pixel is occluded (default 1)",
    )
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
    calib.add_argument(
        "--disp16-offset",
        type=float,
        help="store round((d + OFFSET) * 256) in <name>_disp16.png so negative disparities fit "
        "(default 0, KITTI's format; a pair with negative values then gets no disp16, only PFM)",
    )
    rig = parser.add_argument_group("unrectified input (rectify, predict, map back)")
    rig.add_argument(
        "--stereo-calib",
        nargs="+",
        metavar="FILE",
        help="two-camera calibration: OpenCV YAML/XML/JSON (K1 D1 K2 D2 R T), OpenCV's "
        "intrinsics.yml + extrinsics.yml, ROS camera_info left.yaml right.yaml (or one file "
        "with left/right), or a Kalibr camchain",
    )
    rig.add_argument(
        "--rectify-alpha",
        type=float,
        default=0.0,
        help="cv2.stereoRectify alpha in [0, 1]: 0 (default) keeps only valid pixels, "
        "1 keeps every source pixel",
    )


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
    _write_disp16(out / f"{pair.name}_disp16.png", disparity, valid, args)
    io.write_image(out / f"{pair.name}_color.png", prediction.colored)
    if prediction.confidence is not None:
        np.save(out / f"{pair.name}_conf.npy", prediction.confidence)
        conf8 = np.round(prediction.confidence * 255).astype(np.uint8)
        io.write_image(out / f"{pair.name}_conf.png", conf8)
    if prediction.occlusion is not None:
        io.write_image(out / f"{pair.name}_occ.png", prediction.occlusion.astype(np.uint8) * 255)
    if prediction.learned_confidence is not None and prediction.lr_confidence is not None:
        # _conf is their product; each factor is kept, to be used or ranked alone.
        np.save(out / f"{pair.name}_conf_learned.npy", prediction.learned_confidence)
        np.save(out / f"{pair.name}_conf_lr.npy", prediction.lr_confidence)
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


def _write_disp16(path: Path, disparity: np.ndarray, valid: np.ndarray, args) -> None:
    """KITTI's 16-bit PNG, or with --disp16-offset the offset encoding. Without
    an offset, a map with negative disparities is skipped with a warning (the
    PFM holds it); with one, a value still below -offset is an error."""
    from nbs_jax.data import io

    offset = getattr(args, "disp16_offset", None)
    if offset is None and np.any(valid & (disparity < 0)):
        tqdm.write(
            f"nbs predict: {path.name} not written: negative disparities do not fit KITTI's "
            "16-bit PNG; pass --disp16-offset PX (or read the .pfm)",
            file=sys.stderr,
        )
        return
    io.write_disp16(path, disparity, valid, offset or 0.0)


def _stereo_calibration(args: argparse.Namespace):
    """--stereo-calib's calibration, read and checked before the model loads."""
    if getattr(args, "stereo_calib", None) is None:
        return None
    given = [f"--{n}" for n in ("calib", "fx", "baseline") if getattr(args, n) is not None]
    if given:
        raise InputError(f"--stereo-calib holds the calibration; drop {', '.join(given)}")
    if args.resize_mode == "pad":
        raise InputError("--stereo-calib needs --resize-mode resize or fit (pad crops the view)")
    from nbs_jax.inference.rectify import read_stereo_calibration

    return read_stereo_calibration(*args.stereo_calib)


def _write_unrectified(out: Path, pair: PairFiles, result, args: argparse.Namespace) -> None:
    """The rectified view's files as <name>_rect*, then depth, points and PLY in
    the original left camera, and the rectification."""
    import json

    from nbs_jax.data import io
    from nbs_jax.inference import geometry

    rect = PairFiles(
        f"{pair.name}_rect", out / f"{pair.name}_rect_left.png", out / f"{pair.name}_rect_right.png"
    )
    for path, image in ((rect.left, result.left_rectified), (rect.right, result.right_rectified)):
        if image is not None:
            io.write_image(path, np.round(np.clip(image, 0, 1) * 255).astype(np.uint8))
    _write(out, rect, result.rectified, args)
    np.save(out / f"{pair.name}_depth.npy", result.depth)
    np.save(out / f"{pair.name}_points.npy", result.points)
    keep = result.valid
    if args.max_depth is not None:
        keep = keep & (result.depth <= args.max_depth)
    colors = io.read_image(pair.left)[keep]
    geometry.write_ply(
        out / f"{pair.name}.ply", result.points[keep], colors, binary=not args.ascii_ply
    )
    w, h = result.rig.size
    (out / f"rectification_{w}x{h}.json").write_text(json.dumps(result.rig.to_dict(), indent=1))


def lr_check_from(args: argparse.Namespace) -> LRCheck | None:
    """The `LRCheck` of --lr-check/--lr-tau/--occ-threshold, or None."""
    tuning = [f for f, v in (("--lr-tau", args.lr_tau), ("--occ-threshold", args.occ_threshold))
              if v is not None]  # fmt: skip
    if not args.lr_check:
        if tuning:
            raise InputError(f"{' and '.join(tuning)} need --lr-check")
        return None
    if args.mono:
        raise InputError("--lr-check compares the two views; --mono has only one")
    from nbs_jax.inference.confidence import LRCheck

    defaults = LRCheck()
    return LRCheck(
        tau=defaults.tau if args.lr_tau is None else args.lr_tau,
        threshold=defaults.threshold if args.occ_threshold is None else args.occ_threshold,
    )


def _resolution(text: str | None) -> tuple[int, int] | str | None:
    from nbs_jax.inference.predictor import INPUT

    if text is None:
        return None
    return INPUT if text.lower() == INPUT else parse_resolution(text)


class _Readable:
    """The pairs whose files read (images, calibration; left and right of one
    size), in order; the others are reported and skipped (or, with
    `fail_fast`, raised). `pending` holds the pairs handed out whose
    predictions have not been collected yet, oldest first."""

    def __init__(self, calib_for: Callable, mono: bool, fail_fast: bool):
        self.calib_for, self.mono, self.fail_fast = calib_for, mono, fail_fast
        self.failed: list[tuple[PairFiles, str]] = []
        self.pending: deque[PairFiles] = deque()

    def _read(self, pair: PairFiles) -> tuple[np.ndarray, np.ndarray | None, object]:
        from nbs_jax.data import io

        left = io.read_image(pair.left)
        right = None if self.mono else io.read_image(pair.right)
        if right is not None and right.shape[:2] != left.shape[:2]:
            raise InputError(
                f"{pair.left} is {left.shape[1]}x{left.shape[0]} but {pair.right} is "
                f"{right.shape[1]}x{right.shape[0]}"
            )
        # The paths go on, so that the predictor's own errors name the files.
        return pair.left, None if self.mono else pair.right, self.calib_for(pair)

    def __call__(self, pairs: Iterable[PairFiles]) -> Iterator[tuple]:
        for pair in pairs:
            try:
                inputs = self._read(pair)
            except NbsError as e:
                if self.fail_fast:
                    raise
                self.failed.append((pair, str(e)))
                tqdm.write(f"nbs predict: skipped {pair.name}: {e}", file=sys.stderr)
                continue
            self.pending.append(pair)
            yield inputs


def run(args: argparse.Namespace) -> int:
    from nbs_jax.config import load_config
    from nbs_jax.inference import Predictor

    lr_check = lr_check_from(args)
    if args.mono and args.right is None:
        pairs = find_singles(args.left)
    else:
        pairs = find_pairs(args.left, args.right)
    stereo = _stereo_calibration(args)
    calib_for = _calibration(args)
    if args.calib == "auto":
        missing = [p.left for p in pairs if find_calib(p.left) is None]
        if missing:
            raise InputError(f"--calib auto: no calib.txt/calib.json next to {missing[0]}")
    out = Path(args.output)
    out.mkdir(parents=True, exist_ok=True)
    predictor = Predictor.from_checkpoint(
        args.checkpoint,
        resolution=_resolution(args.resolution),
        dtype=args.dtype,
        attention=args.attention,
        batch_size=args.batch,
        resize_mode=args.resize_mode,
        config=load_config(args.config) if args.config else None,
        lr_check=lr_check or False,
    )
    native = (
        "each input's size padded to whole patches"
        if predictor.resolution is None
        else "x".join(map(str, predictor.resolution[::-1]))
    )
    print(f"nbs predict: native {native}, {predictor.attention} attention", file=sys.stderr)
    start = time.perf_counter()
    # One pair is a plain error; a folder keeps going past a bad pair.
    readable = _Readable(calib_for, args.mono, args.fail_fast or len(pairs) == 1)
    if stereo is not None:
        from nbs_jax.inference.rectify import iter_unrectified

        views = ((left, right) for left, right, _ in readable(pairs))
        results = iter_unrectified(
            predictor, views, stereo, alpha=args.rectify_alpha, mono=args.mono
        )
        write = _write_unrectified
    else:
        results = predictor.iter_predictions(readable(pairs), mono=args.mono)
        write = _write
    written = 0
    for prediction in tqdm(results, total=len(pairs), desc="nbs predict", unit="pair"):
        write(out, readable.pending.popleft(), prediction, args)
        written += 1
    seconds = time.perf_counter() - start
    rate = written / seconds
    print(f"wrote {written} pairs to {out} in {seconds:.1f} s ({rate:.2f} pairs/s)")
    if readable.failed:
        print(f"nbs predict: {len(readable.failed)} of {len(pairs)} pairs failed:", file=sys.stderr)
        for pair, reason in readable.failed:
            print(f"  {pair.name}: {reason}", file=sys.stderr)
        return 1
    return 0
