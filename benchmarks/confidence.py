"""Confidence on procedural held-out pairs: the left-right check against exact
occlusion ground truth, and the sparsification of a model's learned and
left-right confidences.

    python benchmarks/confidence.py                          # oracle only, seconds
    python benchmarks/confidence.py --checkpoint nbs_demo    # and a trained model

The occluded pixels of the synthetic source are ~nocc: the left pixel's surface
is not what the right view shows at x - d (or x - d leaves the image). Rows:

- `oracle`: the source's own left and right ground-truth disparities as the two
  passes, i.e. what the check gives a perfect matcher. It isolates the check
  from the model: its misses are occlusions whose occluder is within the
  threshold in disparity.
- `model` (with --checkpoint): `Predictor(lr_check=...)`, the second pass on
  the mirrored, swapped pair, as `nbs predict --lr-check` runs it.

With --checkpoint a second table gives, per --auc-data set (default: the
demo's held-out pairs and random-dot stereograms of the same layouts, the
matching ladder's D2, where one view alone holds no depth cue), the model's
EPE and the sparsification AUC of its errors (`nbs_jax.eval.metrics.
sparsification`: 20 steps, per-image mean, lower is better) ranked by the
learned confidence (a checkpoint with `model.decoder.confidence`; "-"
without), by the left-right check, by their product (what `nbs predict
--lr-check` writes for such a model), by the oracle (the error itself, the
lowest reachable) and at random (flat at the EPE).

Precision and recall of the occlusion mask (disagreement > threshold) against
~nocc are pooled over all pixels of all pairs, for each --thresholds value.
`--figure PATH` (with --checkpoint) draws pair 0: left view, the model's
disparity, its |error|, its confidence and occlusion mask, then the oracle's
confidence and the true occlusion (~nocc).
"""

from __future__ import annotations

import argparse

import cv2
import numpy as np

DEFAULT_DATA = "64@seed=1000003,h=64,w=128,max_disp=16"  # the demo's held-out pairs
# The same held-out layouts as random-dot stereograms (benchmarks/matching_ladder.py's D2).
DOTS_DATA = "64@seed=1000003,h=64,w=128,min_disp=1,max_disp=16,texture=dots,photometric=0"
AUC_DATA = f"demo={DEFAULT_DATA};dots={DOTS_DATA}"


def counts(occ: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """(true positives, predicted positives, actual positives)."""
    return np.array([(occ & truth).sum(), occ.sum(), truth.sum()], np.int64)


def report(name: str, totals: dict[float, np.ndarray], conf: dict[str, list]) -> None:
    for threshold, (tp, predicted, actual) in totals.items():
        precision = tp / predicted if predicted else float("nan")
        recall = tp / actual if actual else float("nan")
        print(f"{name:>7} {threshold:>9g} {100 * precision:>10.1f} {100 * recall:>7.1f} "
              f"{np.mean(conf['nocc']):>15.3f} {np.mean(conf['occ']):>14.3f}")  # fmt: skip


def figure(path: str, sample: dict, result, check) -> None:
    """One row of 3x nearest-neighbour tiles with captions (see the module doc)."""
    from nbs_jax.inference.confidence import lr_consistency
    from nbs_jax.inference.predictor import colorize
    from nbs_jax.viz import error_map

    gray = lambda m: np.repeat((np.clip(m, 0, 1) * 255).round().astype(np.uint8)[..., None], 3, -1)
    oracle_conf, _ = lr_consistency(sample["disparity"], sample["disparity_right"], check)
    tiles = {
        "left view": sample["left"],
        "model disparity": colorize(result.disparity, result.valid),
        "model |error| 0-4 px": error_map(result.disparity, sample["disparity"]),
        "model confidence": gray(result.lr_confidence),
        f"model occlusion (>{check.threshold:g} px)": gray(result.occlusion.astype(float)),
        "oracle confidence": gray(oracle_conf),
        "true occlusion": gray((~sample["nocc"]).astype(float)),
    }
    row = []
    for name, tile in tiles.items():
        tile = cv2.resize(tile, None, fx=3, fy=3, interpolation=cv2.INTER_NEAREST)
        strip = np.full((22, tile.shape[1], 3), 255, np.uint8)
        cv2.putText(strip, name, (3, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
        row += [np.concatenate([strip, tile]), np.full((tile.shape[0] + 22, 4, 3), 255, np.uint8)]
    cv2.imwrite(path, cv2.cvtColor(np.concatenate(row[:-1], axis=1), cv2.COLOR_RGB2BGR))
    print(f"wrote {path}")


def sparsification_table(predictor, sets: str) -> None:
    """One row per `name=spec` of `sets` (';'-separated synthetic specs)."""
    from nbs_jax.eval.probes import RANKINGS, confidence_probe

    print("\nsparsification AUC, px (EPE of the pixels left after removing the least "
          "confident, 20 steps, per-image mean; lower is better)")  # fmt: skip
    print(f"{'set':>6} {'pairs':>5} {'EPE':>7} " + " ".join(f"{k:>8}" for k in RANKINGS))
    named = dict(item.partition("=")[::2] for item in filter(None, sets.split(";")))
    for name, row in confidence_probe(predictor, named).items():
        cells = " ".join("       -" if np.isnan(row[k]) else f"{row[k]:>8.3f}" for k in RANKINGS)
        print(f"{name:>6} {row['pairs']:>5} {row['epe']:>7.3f} {cells}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", default=DEFAULT_DATA, help="synthetic source spec")
    parser.add_argument("--checkpoint", help="also measure this model")
    parser.add_argument("--thresholds", default="0.5,1,2,4", help="occlusion thresholds, px")
    parser.add_argument("--tau", type=float, default=1.0, help="confidence scale, px")
    parser.add_argument("--batch", type=int, default=8)
    parser.add_argument("--figure", help="with --checkpoint: draw pair 0 to this PNG")
    parser.add_argument(
        "--auc-data",
        default=AUC_DATA,
        help="with --checkpoint: ';'-separated name=synthetic-spec sets for the "
        "sparsification table (default: the demo's held-out pairs and random dots)",
    )
    args = parser.parse_args()

    from nbs_jax.data.synthetic import SyntheticStereo
    from nbs_jax.inference.confidence import LRCheck, lr_consistency, lr_disagreement

    source = SyntheticStereo.from_spec(args.data)
    thresholds = [float(t) for t in args.thresholds.split(",")]
    samples = [source[i] for i in range(len(source))]
    occluded = np.mean([(~s["nocc"]).mean() for s in samples])
    print(f"{len(samples)} synthetic pairs ({args.data}); {100 * occluded:.1f} % of pixels "
          f"occluded (~nocc); confidence = exp(-diff / {args.tau:g} px)")  # fmt: skip
    print(f"{'':>7} {'threshold':>9} {'precision%':>10} {'recall%':>7} "
          f"{'mean conf nocc':>15} {'mean conf occ':>14}")  # fmt: skip

    def measure(name: str, pairs) -> None:
        totals = {t: np.zeros(3, np.int64) for t in thresholds}
        conf: dict[str, list] = {"nocc": [], "occ": []}
        for sample, d_left, d_right in pairs:
            nocc = sample["nocc"]
            confidence, _ = lr_consistency(d_left, d_right, LRCheck(args.tau))
            diff = lr_disagreement(d_left, d_right)
            for t in thresholds:
                totals[t] += counts(diff > t, ~nocc)  # the mask of LRCheck(threshold=t)
            conf["nocc"].append(confidence[nocc].mean())
            conf["occ"].append(confidence[~nocc].mean())
        report(name, totals, conf)

    measure("oracle", ((s, s["disparity"], s["disparity_right"]) for s in samples))
    if not args.checkpoint:
        return

    from nbs_jax.inference import Predictor

    predictor = Predictor.from_checkpoint(
        args.checkpoint, batch_size=args.batch, lr_check=LRCheck(args.tau)
    )
    results = predictor([s["left"] for s in samples], [s["right"] for s in samples])
    pairs = list(zip(samples, results, strict=True))
    measure("model", ((s, r.disparity, r.disparity_right) for s, r in pairs))
    if args.figure:
        figure(args.figure, samples[0], results[0], predictor.lr_check)
    sparsification_table(predictor, args.auc_data)


if __name__ == "__main__":
    main()
