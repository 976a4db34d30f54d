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

Each image is decoded once. In a folder, a pair that fails (unreadable,
rejected or failing in the model, or not written) is reported and skipped, and
the command exits 1 after writing the rest; one pair, or --fail-fast, stops
at the error.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from collections import deque
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from tqdm import tqdm

from nbs_jax.config import parse_resolution
from nbs_jax.errors import InputError, NbsError, first_line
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
        help="stop at the first pair that fails (unreadable, or failing in the model or while "
        "written; default: report it, write the rest, exit 1 at the end)",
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


def _write(
    out: Path, pair: PairFiles, prediction, args: argparse.Namespace, left: np.ndarray | None = None
) -> None:
    """The pair's files; `left`, its (H, W, 3) uint8 left image (read if not
    given), colours the point cloud."""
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
    left = io.read_image(pair.left) if left is None else left
    points, colors = geometry.point_cloud(disparity, q, left, valid, max_depth=args.max_depth)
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


def _write_unrectified(
    out: Path, pair: PairFiles, result, args: argparse.Namespace, left: np.ndarray | None = None
) -> None:
    """The rectified view's files as <name>_rect*, then depth, points and PLY in
    the original left camera (coloured by `left`, read if not given), and the
    rectification."""
    import json

    from nbs_jax.data import io
    from nbs_jax.inference import geometry

    rect = PairFiles(
        f"{pair.name}_rect", out / f"{pair.name}_rect_left.png", out / f"{pair.name}_rect_right.png"
    )
    views = ((rect.left, result.left_rectified), (rect.right, result.right_rectified))
    views8 = {path: np.round(np.clip(image, 0, 1) * 255).astype(np.uint8)
              for path, image in views if image is not None}  # fmt: skip
    for path, image8 in views8.items():
        io.write_image(path, image8)
    _write(out, rect, result.rectified, args, views8.get(rect.left))  # PLY coloured as written
    np.save(out / f"{pair.name}_depth.npy", result.depth)
    np.save(out / f"{pair.name}_points.npy", result.points)
    keep = result.valid
    if args.max_depth is not None:
        keep = keep & (result.depth <= args.max_depth)
    colors = (io.read_image(pair.left) if left is None else left)[keep]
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


@dataclasses.dataclass
class _Read:
    """One pair as read, once: its images (uint8 RGB; no right with --mono) and
    calibration."""

    pair: PairFiles
    left: np.ndarray
    right: np.ndarray | None
    calib: dict[str, float] | None


def _reason(error: Exception) -> str:
    """One line: an NbsError's message, else `errors.first_line`."""
    return str(error) if isinstance(error, NbsError) else first_line(error)


class _Pairs:
    """Runs the pairs through the predictor, in order, and writes each one.

    Every image is decoded once, here, and goes on as an array. Whatever the
    predictor itself could only say of an array ("left image #3") is checked
    here first, against the files: left and right of one size, at least one
    patch. A pair that fails anywhere (reading, the predictor's checks, the
    forward pass, writing) is reported and skipped, or with `fail_fast`
    raised; any `Exception` counts (KeyboardInterrupt and SystemExit stop the
    run). A failure inside the predictor ends its iterator and loses the
    batches in flight, so those pairs (`pending`: handed out, not collected)
    are run again one at a time, their arrays kept, and only the pair that
    fails alone is skipped; then a fresh iterator takes the rest.
    """

    def __init__(
        self,
        calib_for: Callable,
        mono: bool,
        fail_fast: bool,
        patch_size: int,
        write: Callable[[PairFiles, object, np.ndarray], None],
        progress: tqdm,
    ):
        self.calib_for, self.mono, self.fail_fast = calib_for, mono, fail_fast
        self.patch_size, self.write_pair, self.progress = patch_size, write, progress
        self.failed: list[tuple[PairFiles, str]] = []
        self.pending: deque[_Read] = deque()  # oldest first
        self.written = 0

    def _read(self, pair: PairFiles) -> _Read:
        from nbs_jax.data import io
        from nbs_jax.inference.predictor import load_calib

        left = io.read_image(pair.left)
        right = None if self.mono else io.read_image(pair.right)
        h, w = left.shape[:2]
        if right is not None and right.shape[:2] != (h, w):
            raise InputError(
                f"{pair.left} is {w}x{h} but {pair.right} is {right.shape[1]}x{right.shape[0]}"
            )
        p = self.patch_size
        if h < p or w < p:
            raise InputError(f"{pair.left}: image {w}x{h} is smaller than one {p}x{p} patch")
        return _Read(pair, left, right, load_calib(self.calib_for(pair)))

    def _fail(self, pair: PairFiles, error: Exception) -> None:
        """Report a pair and go on; the caller re-raises with `fail_fast`."""
        reason = _reason(error)
        self.failed.append((pair, reason))
        tqdm.write(f"nbs predict: skipped {pair.name}: {reason}", file=sys.stderr)
        self.progress.update()

    def _readable(self, pairs: Iterable[PairFiles]) -> Iterator[_Read]:
        for pair in pairs:
            try:
                item = self._read(pair)
            except Exception as e:
                if self.fail_fast:
                    raise
                self._fail(pair, e)
                continue
            self.pending.append(item)
            yield item

    def _write(self, item: _Read, result) -> None:
        try:
            self.write_pair(item.pair, result, item.left)
        except Exception as e:
            if self.fail_fast:
                raise
            self._fail(item.pair, e)
            return
        self.written += 1
        self.progress.update()

    def run(self, pairs: Iterable[PairFiles], predict: Callable[[Iterable[_Read]], Iterator]):
        """`predict`: `_Read`s -> their results, in order (the predictor's iterator)."""
        source = self._readable(pairs)  # lives on past the predictor iterators it feeds
        while True:
            try:
                for result in predict(source):
                    self._write(self.pending.popleft(), result)
                return
            except Exception as e:
                if self.fail_fast or not self.pending:  # not a pair's failure
                    raise
                lost = list(self.pending)
                self.pending.clear()
                if len(lost) == 1:
                    self._fail(lost[0].pair, e)
                    continue
                for item in lost:
                    try:
                        (result,) = predict([item])
                    except Exception as alone:
                        self._fail(item.pair, alone)
                        continue
                    self._write(item, result)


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
    if stereo is not None:
        from nbs_jax.inference.rectify import iter_unrectified

        def predict(items: Iterable[_Read]) -> Iterator:
            views = ((item.left, item.right) for item in items)
            return iter_unrectified(
                predictor, views, stereo, alpha=args.rectify_alpha, mono=args.mono
            )

        write = _write_unrectified
    else:

        def predict(items: Iterable[_Read]) -> Iterator:
            triples = ((item.left, item.right, item.calib) for item in items)
            return predictor.iter_predictions(triples, mono=args.mono)

        write = _write
    # One pair is a plain error; a folder keeps going past a bad pair.
    with tqdm(total=len(pairs), desc="nbs predict", unit="pair") as progress:
        folder = _Pairs(
            calib_for,
            args.mono,
            args.fail_fast or len(pairs) == 1,
            predictor.patch_size,
            lambda pair, result, left: write(out, pair, result, args, left),
            progress,
        )
        folder.run(pairs, predict)
    written = folder.written
    seconds = time.perf_counter() - start
    rate = written / seconds
    print(f"wrote {written} pairs to {out} in {seconds:.1f} s ({rate:.2f} pairs/s)")
    if folder.failed:
        print(f"nbs predict: {len(folder.failed)} of {len(pairs)} pairs failed:", file=sys.stderr)
        for pair, reason in folder.failed:
            print(f"  {pair.name}: {reason}", file=sys.stderr)
        return 1
    return 0
