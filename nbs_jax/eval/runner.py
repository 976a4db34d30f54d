"""The benchmark runner behind `nbs eval`: any predictor over any source.

`evaluate(source, predict_fn)` walks a random-access source (see
`nbs_jax.data.sample`), asks `predict_fn(sample)` for a disparity map at the
sample's original size, and scores it with `nbs_jax.eval.metrics`. The predictor is
a plain function so that the runner knows nothing about models: `nbs eval
--checkpoint` wraps `nbs_jax.inference.Predictor`, `--predictions` wraps a
`PredictionFolder` of files another method wrote. (It takes the whole sample,
not just the two images, because files are matched to scenes by name.) It may
return `{"disparity": ..., "confidence": ...}` instead of the disparity alone;
then each scene also gets the sparsification curves of its errors ranked by
the confidence, beside the oracle's and a random ranking's
(`metrics.sparsification`), and the result a `sparsification` block.

Each scene's record, holding the poolable sums and its metrics, is appended
to a JSONL file and flushed as soon as it is scored, so a crash loses nothing
and `resume=True` carries on where a run stopped. The result dict (see
`summarize`) holds the headline `all`/`noc` blocks in the benchmark's own
aggregation, both aggregations under `per_image`/`pooled`, `depth` and `mono`
blocks when the calibration allows, and a `per_scene` list.
"""

from __future__ import annotations

import json
import math
import os
import sys
from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from nbs_jax.data import io
from nbs_jax.errors import DataError, InputError, NbsError
from nbs_jax.eval import metrics

MODES = ("stereo", "mono")
BLOCKS = ("all", "noc", "depth", "mono")
PREDICTION_FORMATS = (".pfm", ".npy", ".png")
KITTI_PNG_SCALE = 256.0  # 16-bit PNG disparity = round(d * 256), 0 = no prediction

# sample -> disparity, or -> {"disparity": ..., "confidence": ...} (higher = more trusted)
PredictFn = Callable[[Mapping[str, Any]], np.ndarray | Mapping[str, np.ndarray]]


# --------------------------------------------------------------------------- predictions on disk


class PredictionFolder:
    """Disparity files written by any method, matched to scenes by name.

    For a scene named S (the source's `meta["scene"]`, which may contain `/`),
    exactly one of these must exist under `root`, for any extension in
    .pfm / .npy / .png:

      S.<ext>            flat, as ETH3D (`low_res_two_view/`) and KITTI (`disp_0/`)
      S/disp0*.<ext>     per scene folder, as the Middlebury SDK (`disp0<METHOD>.pfm`)
      S/disp.<ext>

    PNGs must be 16-bit and hold disparity * 256 with 0 for "no prediction"
    (KITTI's format); those pixels become NaN, i.e. non-finite predictions.
    Two matches for one scene are an error rather than a guess.
    """

    def __init__(self, root: str | Path, png_scale: float = KITTI_PNG_SCALE):
        self.root = Path(root)
        self.png_scale = float(png_scale)
        if not self.root.is_dir():
            raise InputError(f"predictions folder {self.root} does not exist")

    def candidates(self, scene: str) -> list[Path]:
        found = []
        for ext in PREDICTION_FORMATS:
            flat = self.root / f"{scene}{ext}"
            if flat.is_file():
                found.append(flat)
            folder = self.root / scene
            if folder.is_dir():
                found += sorted(p for p in folder.glob(f"disp0*{ext}") if p.is_file())
                if (folder / f"disp{ext}").is_file():
                    found.append(folder / f"disp{ext}")
        return found

    def path_for(self, scene: str) -> Path:
        found = self.candidates(scene)
        if not found:
            raise InputError(
                f"no prediction for scene '{scene}' in {self.root}: expected {scene}.pfm|npy|png, "
                f"{scene}/disp0*.pfm|npy|png or {scene}/disp.pfm|npy|png"
            )
        if len(found) > 1:
            names = ", ".join(str(p.relative_to(self.root)) for p in found)
            raise InputError(f"several predictions for scene '{scene}' in {self.root}: {names}")
        return found[0]

    def read(self, path: Path) -> np.ndarray:
        suffix = path.suffix.lower()
        if suffix == ".png":
            raw = io.read_png16(path)
            disparity = raw.astype(np.float32) / np.float32(self.png_scale)
            return np.where(raw > 0, disparity, np.nan).astype(np.float32)
        values = io.read_npy(path) if suffix == ".npy" else io.read_pfm(path)
        values = np.squeeze(np.asarray(values))
        if values.ndim != 2 or not np.issubdtype(values.dtype, np.number):
            raise InputError(f"{path}: a disparity must be a 2-D number array, got {values.shape}")
        return values.astype(np.float32)

    def __call__(self, sample: Mapping[str, Any]) -> np.ndarray:
        path = self.path_for(sample["meta"]["scene"])
        disparity = self.read(path)
        expected = sample["disparity"].shape
        if disparity.shape != expected:
            raise InputError(
                f"{path}: prediction is {disparity.shape[1]}x{disparity.shape[0]} (WxH) but the "
                f"ground truth of scene '{sample['meta']['scene']}' is {expected[1]}x{expected[0]}"
            )
        return disparity


# --------------------------------------------------------------------------- scoring


def _describe(sample: Mapping[str, Any]) -> str:
    meta = sample.get("meta", {})
    return meta.get("paths", {}).get("disparity") or meta.get("scene", "?")


def score_sample(
    prediction: np.ndarray,
    sample: Mapping[str, Any],
    *,
    mode: str = "stereo",
    nonfinite: str = "error",
    confidence: np.ndarray | None = None,
    signed: bool = False,
) -> dict[str, Any]:
    """Sums and metrics of one scene: `all`, `noc`, and `depth` (stereo) or `mono`;
    with a `confidence` map, its sparsification on the `all` pixels. `signed`
    scores negative ground truth too (a `model.decoder.output="signed"` model)."""
    prediction = np.asarray(prediction)
    gt = sample["disparity"]
    if prediction.shape != gt.shape:
        raise InputError(
            f"prediction for {_describe(sample)} has shape {prediction.shape}, "
            f"ground truth {gt.shape}"
        )
    if confidence is not None and np.shape(confidence) != gt.shape:
        raise InputError(
            f"confidence for {_describe(sample)} has shape {np.shape(confidence)}, "
            f"ground truth {gt.shape}"
        )
    sums: dict[str, Any] = metrics.stereo_sums(
        prediction, gt, sample["valid"], sample.get("nocc"), nonfinite=nonfinite, signed=signed
    )
    record: dict[str, Any] = {}
    calib = sample.get("calib")
    region = metrics.valid_gt(gt, sample["valid"], signed=signed)
    if mode == "mono":
        if calib is None:
            raise DataError(
                f"{_describe(sample)}: monocular evaluation converts disparity to depth and "
                "needs the scene's calibration (fx, baseline, doffs), which this dataset lacks"
            )
        sums["mono"], (scale, shift) = metrics.mono_depth_sums(
            prediction, gt, region, calib, nonfinite=nonfinite
        )
        record["mono_alignment"] = {"scale": scale, "shift": shift}
    elif calib is not None:
        sums["depth"] = metrics.stereo_depth_sums(
            prediction, gt, region, calib, nonfinite=nonfinite
        )
    record["sums"] = sums
    record["metrics"] = {
        block: None if s is None else metrics.metrics_from_sums(s) for block, s in sums.items()
    }
    if confidence is not None:
        record["sparsification"] = _sparsification(prediction, gt, region, confidence, nonfinite)
    return record


def _sparsification(
    prediction: np.ndarray,
    gt: np.ndarray,
    region: np.ndarray,
    confidence: np.ndarray,
    nonfinite: str,
) -> dict[str, Any] | None:
    """`metrics.sparsification` of the region's errors, non-finite predictions
    treated as everywhere else (`nonfinite`): infinite errors, or left out."""
    p = np.asarray(prediction, np.float64)[region]
    g = np.asarray(gt, np.float64)[region]
    c = np.asarray(confidence, np.float64)[region]
    finite = np.isfinite(p)
    if nonfinite == "drop":
        p, g, c, finite = p[finite], g[finite], c[finite], finite[finite]
    if p.size == 0:
        return None
    error = np.where(finite, np.abs(np.where(finite, p, 0.0) - g), np.inf)
    return metrics.sparsification(error, c)


def summarize(records: Sequence[Mapping[str, Any]], *, averaging: str) -> dict[str, Any]:
    """Aggregates scored records (skipped ones are counted, not scored)."""
    if averaging not in metrics.AVERAGINGS:
        raise InputError(f"averaging must be one of {metrics.AVERAGINGS}, got {averaging!r}")
    scored = [r for r in records if "sums" in r]
    skipped = [r for r in records if "skipped" in r]
    out: dict[str, Any] = {
        "averaging": averaging,
        "scenes": len(scored),
        "skipped": len(skipped),
        "skipped_scenes": [
            {"index": r["index"], "scene": r["scene"], "reason": r["skipped"]} for r in skipped
        ],
    }
    per_image, pooled = {}, {}
    for block in BLOCKS:
        agg = metrics.aggregate([r["sums"].get(block) for r in scored])
        if agg is None:
            if block in ("all", "noc"):  # always present, null when not measurable
                out[block] = per_image[block] = pooled[block] = None
            continue
        per_image[block] = {**agg["per_image"], "images": agg["images"]}
        pooled[block] = {**agg["pooled"], "images": agg["images"]}
        out[block] = per_image[block] if averaging == "per_image" else pooled[block]
    out["per_image"] = per_image
    out["pooled"] = pooled
    sparsified = [r["sparsification"] for r in scored if r.get("sparsification")]
    if sparsified:
        out["sparsification"] = _mean_sparsification(sparsified)
    out["per_scene"] = [
        {"index": r["index"], "scene": r["scene"], **r["metrics"], **_alignment(r), **_aucs(r)}
        for r in scored
    ]
    return out


def _mean_sparsification(items: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """Per-image sparsification averaged over the images (curves point by point)."""
    steps = len(items[0]["curve"])
    out: dict[str, Any] = {
        "region": "all",
        "images": len(items),
        "removed": [k / steps for k in range(steps)],  # fraction removed at each point
    }
    for key in ("auc", "oracle_auc", "random_auc"):
        out[key] = float(np.mean([item[key] for item in items]))
    for key in ("curve", "oracle_curve", "random_curve"):
        out[key] = [float(v) for v in np.mean([item[key] for item in items], axis=0)]
    return out


def _aucs(record: Mapping[str, Any]) -> dict[str, Any]:
    s = record.get("sparsification")
    if not s:
        return {}
    return {"sparsification": {k: s[k] for k in ("auc", "oracle_auc", "random_auc")}}


def _alignment(record: Mapping[str, Any]) -> dict[str, Any]:
    return {"mono_alignment": record["mono_alignment"]} if "mono_alignment" in record else {}


# --------------------------------------------------------------------------- the runner


class _Records:
    """Append-only JSONL of per-scene records with a header line, for resuming."""

    def __init__(self, path: Path | None, header: dict[str, Any], resume: bool):
        self.path = path
        self.done: dict[int, dict[str, Any]] = {}
        if path is None:
            self._file = None
            return
        path.parent.mkdir(parents=True, exist_ok=True)
        if resume and path.is_file() and path.stat().st_size > 0:
            self.done = self._load(path, header)
            self._file = open(path, "a")  # kept open (and flushed) for the whole run
        else:
            self._file = open(path, "w")
            self._write({"header": header})

    @staticmethod
    def _load(path: Path, header: dict[str, Any]) -> dict[int, dict[str, Any]]:
        lines = path.read_text().splitlines()
        try:
            old = json.loads(lines[0])["header"]
        except (json.JSONDecodeError, KeyError, IndexError) as e:
            raise InputError(f"cannot resume from {path}: no header line") from e
        if old != header:
            raise InputError(
                f"cannot resume from {path}: it was written with {old}, this run is {header}"
            )
        done = {}
        for line in lines[1:]:
            try:
                record = json.loads(line)
            except json.JSONDecodeError:
                continue  # the last line of a killed run may be cut off
            if "sums" in record:  # skipped scenes are tried again
                done[record["index"]] = record
        return done

    def _write(self, record: Mapping[str, Any]) -> None:
        if self._file is not None:
            self._file.write(json.dumps(record) + "\n")
            self._file.flush()
            os.fsync(self._file.fileno())

    def add(self, record: Mapping[str, Any]) -> None:
        self._write(record)

    def close(self) -> None:
        if self._file is not None:
            self._file.close()


def evaluate(
    source: Any,
    predict_fn: PredictFn,
    *,
    mode: str = "stereo",
    nonfinite: str = "error",
    averaging: str | None = None,
    dataset: str | None = None,
    name: str | None = None,
    predictor: str | None = None,
    skip_bad: bool = False,
    records_path: str | Path | None = None,
    resume: bool = False,
    limit: int | None = None,
    progress: bool = True,
    signed: bool = False,
) -> dict[str, Any]:
    """Scores `predict_fn` over `source` and returns the summary (see `summarize`).
    `signed` scores negative ground truth too (see `score_sample`).

    Args:
      source: random-access dataset (`len`, `source[i]` -> sample dict).
      predict_fn: sample -> disparity (H, W) at the sample's original size.
      mode: "stereo", or "mono" (predictions made without the right view; adds
        the aligned-depth `mono` block instead of `depth`).
      nonfinite: "error" or "drop" (see `nbs_jax.eval.metrics`).
      averaging: "per_image" or "pooled" for the headline blocks; by default
        the benchmark's own (`metrics.headline_averaging(dataset)`).
      dataset: dataset kind (e.g. "kitti2015"); default: the first sample's
        `meta["dataset"]`.
      name: label of the data stored in the output (e.g. the --data spec).
      predictor: label of what predicted (e.g. "checkpoint:DIR"). With `name`,
        `mode` and `nonfinite` it must match the records file to resume.
      skip_bad: count and skip scenes that raise `NbsError` (missing gt,
        unreadable or mis-sized prediction, ...) instead of stopping.
      records_path: JSONL file that receives each record as it is scored.
      resume: reuse the scored records already in `records_path`.
      limit: evaluate only the first `limit` scenes.
    """
    if mode not in MODES:
        raise InputError(f"mode must be one of {MODES}, got {mode!r}")
    if nonfinite not in metrics.NONFINITE_MODES:
        raise InputError(f"nonfinite must be one of {metrics.NONFINITE_MODES}, got {nonfinite!r}")
    total = len(source) if limit is None else min(int(limit), len(source))
    if total == 0:
        raise InputError(f"dataset {name or '(unnamed)'} has no scenes to evaluate")
    header = {"data": name, "predictor": predictor, "mode": mode, "nonfinite": nonfinite}
    path = None if records_path is None else Path(records_path)
    log = _Records(path, header, resume)
    records: list[dict[str, Any]] = []
    try:
        with tqdm(total=total, desc="nbs eval", unit="scene", disable=not progress) as bar:
            for index in range(total):
                if index in log.done:
                    records.append(log.done[index])
                else:
                    record = _evaluate_one(
                        source, index, predict_fn, mode, nonfinite, skip_bad, signed
                    )
                    log.add(record)
                    records.append(record)
                    bar.set_postfix_str(_postfix(records), refresh=False)
                bar.update()
    finally:
        log.close()
    if dataset is None:
        dataset = next((r["dataset"] for r in records if r.get("dataset")), "")
    averaging = averaging or metrics.headline_averaging(dataset)
    return {**header, "dataset": dataset, **summarize(records, averaging=averaging)}


def _evaluate_one(
    source: Any,
    index: int,
    predict_fn: PredictFn,
    mode: str,
    nonfinite: str,
    skip_bad: bool,
    signed: bool = False,
) -> dict[str, Any]:
    scene = f"#{index}"
    try:
        sample = source[index]
        scene = str(sample["meta"]["scene"])
        prediction, confidence = predict_fn(sample), None
        if isinstance(prediction, Mapping):
            prediction, confidence = prediction["disparity"], prediction.get("confidence")
        scored = score_sample(
            prediction, sample, mode=mode, nonfinite=nonfinite, confidence=confidence,
            signed=signed,
        )  # fmt: skip
    except NbsError as e:
        if not skip_bad:
            raise
        tqdm.write(f"nbs eval: skipped scene {scene}: {e}", file=sys.stderr)
        return {"index": index, "scene": scene, "skipped": str(e)}
    return {"index": index, "scene": scene, "dataset": sample["meta"].get("dataset"), **scored}


def _postfix(records: Sequence[Mapping[str, Any]]) -> str:
    epes = [r["metrics"]["all"]["epe"] for r in records if "metrics" in r and r["metrics"]["all"]]
    skipped = sum("skipped" in r for r in records)
    text = f"EPE {np.mean(epes):.3f}" if epes else ""
    return f"{text} skipped {skipped}" if skipped else text


def write_json(path: str | Path, result: Mapping[str, Any]) -> None:
    """Writes the result atomically (non-finite metrics as JSON's Infinity/NaN)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(result, indent=2))
    tmp.replace(path)


def records_path_for(out: str | Path) -> Path:
    """Where the per-scene JSONL of `--out FILE.json` goes: FILE.jsonl."""
    out = Path(out)
    return (
        out.with_suffix(".jsonl")
        if out.suffix.lower() != ".jsonl"
        else out.with_suffix(".records.jsonl")
    )


# --------------------------------------------------------------------------- tables


_STEREO_COLUMNS = (
    ("epe", "EPE"),
    ("rms", "RMS"),
    ("bad0.5", "bad@0.5"),
    ("bad1", "bad@1"),
    ("bad2", "bad@2"),
    ("bad4", "bad@4"),
    ("d1", "D1"),
)
_DEPTH_COLUMNS = (("absrel", "AbsRel"), ("delta1", "δ1"), ("delta2", "δ2"), ("delta3", "δ3"))


def _cell(value: Any, key: str) -> str:
    if value is None:
        return "-"
    if isinstance(value, float) and not math.isfinite(value):
        return "inf" if value > 0 else "nan"
    return f"{value:.3f}" if key in metrics.DEPTH_METRICS else f"{value:.2f}"


def _table(
    rows: Iterable[tuple[str, Mapping[str, Any]]],
    groups: Sequence[tuple[str, str]],
    columns: Sequence[tuple[str, str]],
) -> str:
    rows = list(rows)
    label_width = max([len("Scene"), *(len(label) for label, _ in rows)])
    width = max(7, *(len(title) for _, title in columns))
    group_width = len(columns) * (width + 1) - 1
    head1 = " " * label_width + "".join(f" | {title:^{group_width}}" for _, title in groups)
    head2 = f"{'':<{label_width}}" + "".join(
        " | " + " ".join(f"{t:>{width}}" for _, t in columns) for _ in groups
    )
    lines = [head1, head2, "-" * len(head2)]
    for label, blocks in rows:
        cells = ""
        for block, _ in groups:
            values = blocks.get(block)
            cells += " | " + " ".join(
                f"{_cell(None if values is None else values.get(k), k):>{width}}"
                for k, _ in columns
            )
        lines.append(f"{label:<{label_width}}{cells}")
    return "\n".join(lines)


def _needs_coverage(result: Mapping[str, Any]) -> bool:
    blocks = [result.get(kind, {}).get(b) for kind in metrics.AVERAGINGS for b in BLOCKS]
    return result["nonfinite"] == "drop" or any(b and b["coverage"] < 100 for b in blocks)


def format_report(result: Mapping[str, Any], *, per_scene: bool = True) -> str:
    """Paper-style tables: per scene, then the aggregate (headline marked with *)."""
    stereo_groups = [("all", "All pixels")]
    if result.get("noc") is not None:
        stereo_groups.insert(0, ("noc", "Non-occluded pixels"))
    stereo_columns = _STEREO_COLUMNS
    depth_columns = _DEPTH_COLUMNS
    if _needs_coverage(result):  # say how much was estimated, or how much was NaN
        stereo_columns += (("coverage", "cov%"),)
        depth_columns += (("coverage", "cov%"),)
    depth_groups = [
        (b, t) for b, t in (("depth", "Depth"), ("mono", "Mono (aligned)")) if b in result
    ]
    scenes = result.get("per_scene", [])
    parts = []
    if per_scene and scenes:
        rows = [(s["scene"], s) for s in scenes]
        parts.append(_table(rows, stereo_groups, stereo_columns))
        if depth_groups:
            parts.append(_table(rows, depth_groups, depth_columns))
    headline = result["averaging"]
    agg_rows = [
        (f"{'*' if kind == headline else ' '}{kind.replace('_', '-')}", result[kind])
        for kind in metrics.AVERAGINGS
    ]
    parts.append(_table(agg_rows, stereo_groups, stereo_columns))
    if depth_groups:
        parts.append(_table(agg_rows, depth_groups, depth_columns))
    if result.get("sparsification"):
        parts.append(format_sparsification(result["sparsification"]))
    title = (
        f"{result.get('data') or result.get('dataset') or 'dataset'} | mode {result['mode']} | "
        f"{result['scenes']} scenes, {result['skipped']} skipped | * = headline ({headline}) | "
        f"non-finite predictions: {result['nonfinite']}"
    )
    return "\n\n".join([title, *parts])


def format_sparsification(block: Mapping[str, Any]) -> str:
    """The AUCs of a `sparsification` block, with the curves at a few points."""
    removed = block["removed"]
    shown = [k for k in range(0, len(removed), max(1, len(removed) // 5))]
    head = "removed " + " ".join(f"{removed[k] * 100:>6.0f}%" for k in shown)
    rows = [
        f"{label:<7} " + " ".join(f"{block[key][k]:>7.3f}" for k in shown)
        for label, key in (("conf.", "curve"), ("oracle", "oracle_curve"),
                           ("random", "random_curve"))
    ]  # fmt: skip
    return "\n".join(
        [
            f"Sparsification (EPE of the pixels left after removing the least confident; "
            f"{block['region']} pixels, mean over {block['images']} images)",
            f"AUC {block['auc']:.3f} | oracle {block['oracle_auc']:.3f} | "
            f"random {block['random_auc']:.3f}  (lower is better; oracle <= any ranking)",
            head,
            *rows,
        ]
    )
