"""`nbs eval`: benchmark a checkpoint, or disparity files of any method, on a dataset.

  nbs eval --checkpoint DIR --data KIND:PATH [--mode stereo|mono] [--resolution HxW]
           [--resize-mode resize|pad] [--lr-check] [--out FILE.json] [--skip-bad]
  nbs eval --predictions DIR --data KIND:PATH [--mode stereo|mono] [--out FILE.json]

With --checkpoint each pair is resized (or padded) to the model's resolution,
and the disparity is mapped back to the original size (scaled by W_orig /
W_model) before it is compared with the original ground truth. With
--predictions the files are matched to scenes by name (see
`nbs_jax.eval.runner.PredictionFolder`). --lr-check adds the left-right
consistency confidence (`nbs_jax.inference.confidence`) and scores it by its
sparsification AUC, beside the oracle's and a random ranking's; a checkpoint
whose model has the confidence head is scored so by its learned confidence
(`nbs_jax.inference.learned_confidence`; with --lr-check, the product of
both). --out also
writes FILE.jsonl, one record per scene as it is scored; --resume continues
from it.
"""

from __future__ import annotations

import argparse
import sys
from typing import Any

from nbs_jax.errors import InputError

HELP = "evaluate a checkpoint or saved predictions on a benchmark (EPE, bad@X, D1, depth, mono)"

# The runner imports jax; these mirror its constants so that `nbs --help` stays
# fast (tests/test_evaluate.py checks that they agree).
MODES = ("stereo", "mono")
NONFINITE_MODES = ("error", "drop")
AVERAGINGS = ("per_image", "pooled")
PNG_SCALE = 256.0


def add_arguments(parser: argparse.ArgumentParser) -> None:
    what = parser.add_mutually_exclusive_group(required=True)
    what.add_argument("--checkpoint", metavar="DIR", help="workdir, checkpoint root or step dir")
    what.add_argument(
        "--predictions",
        metavar="DIR",
        help="disparity files: <scene>.pfm|npy|png, <scene>/disp0*.<ext> or <scene>/disp.<ext>",
    )
    parser.add_argument(
        "--data", required=True, metavar="KIND:PATH", help="dataset, e.g. middlebury:/data/mb"
    )
    parser.add_argument(
        "--mode",
        choices=MODES,
        default="stereo",
        help="mono: right image zeroed, depth aligned by LSQ scale and shift (paper's mono table)",
    )
    parser.add_argument("--resolution", metavar="HxW", help="model input size (default: config's)")
    parser.add_argument(
        "--resize-mode",
        choices=("resize", "pad"),
        default="resize",
        help="how a pair reaches the model resolution (--checkpoint only)",
    )
    parser.add_argument(
        "--lr-check",
        action="store_true",
        help="also run the mirrored, swapped pair and report the sparsification AUC of the "
        "error ranked by the left-right confidence (--checkpoint only)",
    )
    parser.add_argument("--out", metavar="FILE.json", help="write the results as JSON")
    parser.add_argument(
        "--fail-fast",
        action="store_true",
        help="stop at the first scene that cannot be read or scored (default: report it as it "
        "happens and in the summary, never score it, and exit 1 at the end)",
    )
    parser.add_argument("--skip-bad", action="store_true", help="the default; kept for scripts")
    parser.add_argument(
        "--signed",
        action="store_true",
        help="score negative ground truth too (automatic for a checkpoint with "
        "model.decoder.output=signed)",
    )
    parser.add_argument(
        "--nonfinite",
        choices=NONFINITE_MODES,
        default="error",
        help="error: non-finite predictions are infinite errors (default); drop: ETH3D "
        "evaluator convention, left out and reported as coverage",
    )
    parser.add_argument(
        "--averaging",
        choices=AVERAGINGS,
        help="headline aggregation (default: the benchmark's own; both are in the JSON)",
    )
    parser.add_argument("--limit", type=int, metavar="N", help="evaluate the first N scenes only")
    parser.add_argument("--resume", action="store_true", help="continue from --out's FILE.jsonl")
    parser.add_argument(
        "--png-scale",
        type=float,
        default=PNG_SCALE,
        help="16-bit PNG predictions hold disparity * this (default 256)",
    )
    parser.add_argument("--no-per-scene", action="store_true", help="print only the aggregate")
    parser.add_argument("--no-progress", action="store_true", help="hide the progress bar")


def _open_source(spec: str) -> Any:
    if ":" not in spec:
        raise InputError(f"--data must be KIND:PATH (e.g. middlebury:/data/mb), got '{spec}'")
    from nbs_jax.data import open_source  # the readers load their own dependencies

    return open_source(spec)


def _checkpoint_predictor(args: argparse.Namespace):
    from nbs_jax.config import parse_resolution
    from nbs_jax.inference import Predictor  # jax/model imports only when a model runs

    resolution = None if args.resolution is None else parse_resolution(args.resolution)
    predictor = Predictor.from_checkpoint(
        args.checkpoint, resolution=resolution, resize_mode=args.resize_mode,
        lr_check=args.lr_check,
    )  # fmt: skip
    mono = args.mode == "mono"
    args.signed = args.signed or predictor.signed

    def predict(sample):
        result = predictor(sample["left"], sample["right"], mono=mono)
        # The left-right one, a model's learned one, or their product.
        if result.confidence is not None:
            return {"disparity": result.disparity, "confidence": result.confidence}
        return result.disparity

    return predict


def run(args: argparse.Namespace) -> int:
    from nbs_jax.eval import runner

    if args.resume and not args.out:
        raise InputError("--resume needs --out (it continues from the --out file's .jsonl)")
    if args.limit is not None and args.limit <= 0:
        raise InputError(f"--limit must be positive, got {args.limit}")
    if args.predictions is not None and (args.resolution or args.resize_mode != "resize"):
        raise InputError("--resolution/--resize-mode apply to --checkpoint, not --predictions")
    if args.lr_check and (args.predictions is not None or args.mode == "mono"):
        raise InputError("--lr-check runs the model on both views: --checkpoint, stereo mode")
    source = _open_source(args.data)
    if args.checkpoint is not None:
        predict_fn = _checkpoint_predictor(args)
    else:
        predict_fn = runner.PredictionFolder(args.predictions, png_scale=args.png_scale)
    result = runner.evaluate(
        source,
        predict_fn,
        mode=args.mode,
        nonfinite=args.nonfinite,
        averaging=args.averaging,
        dataset=args.data.split(":", 1)[0],
        name=args.data,
        predictor=(
            f"checkpoint:{args.checkpoint}{'+lr-check' if args.lr_check else ''}"
            if args.checkpoint
            else f"predictions:{args.predictions}"
        ),
        skip_bad=not args.fail_fast,
        records_path=None if args.out is None else runner.records_path_for(args.out),
        resume=args.resume,
        limit=args.limit,
        progress=not args.no_progress,
        signed=args.signed,
    )
    if args.out:
        runner.write_json(args.out, result)
    print(runner.format_report(result, per_scene=not args.no_per_scene))
    if args.out:
        print(f"\nwrote {args.out} (per-scene records: {runner.records_path_for(args.out)})")
    if result["skipped"]:
        print(f"nbs eval: {result['skipped']} scenes could not be scored:", file=sys.stderr)
        for s in result["skipped_scenes"]:
            print(f"  {s['scene']} (#{s['index']}): {s['reason']}", file=sys.stderr)
        return 1
    return 0
