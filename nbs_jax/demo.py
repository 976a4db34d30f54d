"""`nbs demo`: train a tiny NBS on CPU, then score it against two baselines.

    budget -> plan (steps) -> nbs_jax.train.loop.train -> checkpoint
           -> nbs_jax.eval.runner on held-out procedural pairs, three rows:
              model     Predictor.from_checkpoint(workdir)
              constant  the mean training disparity everywhere
              sgbm      OpenCV StereoSGBM, fixed parameters (`SGBMParams`)
           -> table, results.json, *_color.png, loss_curve.png

Nothing here trains, loads data, predicts or scores by itself: it plans the
run, calls the code a TPU pod run uses (the grain pipeline over the synthetic
source, Muon-AdamW, the train loop with its orbax checkpoints, the
`Predictor`, the eval runner) and writes up what they return.

The budget is turned into a step count (`plan`) rather than enforced as a
deadline, so a run is the same computation on every machine: the config's
15-minute plan was sized on a 2-core CPU, a faster machine simply finishes
sooner. Rerunning in the same workdir resumes from the last checkpoint (the
loop saves on Ctrl-C), and a finished run is only evaluated again.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from nbs_jax.config import ConfigDict, config_to_dict, load_config, load_config_json
from nbs_jax.errors import ConfigError

DEFAULT_CONFIG = "demo_cpu"
ROWS = ("model", "constant", "sgbm")
REGIONS = ("all", "noc")
TABLE_METRICS = (("epe", "EPE"), ("bad1", "bad@1"), ("bad2", "bad@2"), ("bad4", "bad@4"))
FIGURE_PAIRS = 4  # held-out pairs drawn as *_color.png
MEAN_DISPARITY_SCENES = 256  # training scenes averaged for the constant baseline
# Keys that change what is shown, not what is computed: a rerun may differ in them.
PRESENTATION_KEYS = ("train.progress_bar ",)


# --------------------------------------------------------------------------- the plan


def plan(config: ConfigDict, minutes: float) -> ConfigDict:
    """The config's run rescaled from its `demo.minutes` budget to `minutes`.

    Every length (steps, warmup, curriculum, attention-aux decay, checkpoint
    interval, eval interval) scales with the budget, so that `--minutes 60` is
    the same recipe, four times longer. The config's own budget returns it
    unchanged.
    """
    if not minutes > 0:
        raise ConfigError(f"--minutes must be positive, got {minutes}")
    scale = minutes / float(config.demo.minutes)
    out = ConfigDict(config.to_dict(), type_safe=False)
    steps = max(2, round(config.train.steps * scale))

    def scaled(n: int, least: int) -> int:
        return min(max(least, round(n * scale)), steps) if n > 0 else n

    out.train.steps = steps
    out.optim.total_steps = steps
    out.optim.warmup_steps = min(scaled(config.optim.warmup_steps, 1), steps - 1)
    out.data.curriculum.steps = scaled(config.data.curriculum.steps, 1)
    out.loss.attention_aux.decay_steps = scaled(config.loss.attention_aux.decay_steps, 1)
    out.checkpoint.every = scaled(config.checkpoint.every, 1)
    out.eval.every = scaled(config.eval.every, 1)
    out.demo.minutes = float(minutes)
    out.lock()
    return out


def demo_config(
    workdir: Path, minutes: float | None, config_path: str = DEFAULT_CONFIG, overrides=()
) -> ConfigDict:
    """The planned config; in a workdir that already holds a run, that run's
    config, which a different request may not silently replace."""
    config = load_config(config_path, overrides)
    if "demo" not in config:
        raise ConfigError(f"config {config_path} has no 'demo' section (see configs/demo_cpu.py)")
    config = plan(config, float(config.demo.minutes if minutes is None else minutes))
    saved = workdir / "config.json"
    if saved.is_file():
        previous = load_config_json(saved)
        diff = [
            d
            for d in _differences(config_to_dict(previous), config_to_dict(config))
            if not d.startswith(PRESENTATION_KEYS)
        ]
        if diff:
            raise ConfigError(
                f"{workdir} holds a run with another config ({'; '.join(diff[:4])}); rerun with "
                f"the same --minutes/--set to resume it, or pick another --workdir"
            )
    return config


def _differences(old: Mapping[str, Any], new: Mapping[str, Any], prefix: str = "") -> list[str]:
    out = []
    for key in sorted(set(old) | set(new)):
        a, b = old.get(key), new.get(key)
        if isinstance(a, Mapping) and isinstance(b, Mapping):
            out += _differences(a, b, f"{prefix}{key}.")
        elif a != b:
            out.append(f"{prefix}{key} {a!r} there, {b!r} now")
    return out


# --------------------------------------------------------------------------- baselines


@dataclasses.dataclass(frozen=True)
class SGBMParams:
    """OpenCV StereoSGBM settings (fixed; block size and the filters were picked
    on training scenes, never on the held-out ones).

    The disparity search covers the evaluation data's whole range:
    [min_disparity, min_disparity + num_disparities) with num_disparities a
    multiple of 16 (`for_range`). P1 and P2 are OpenCV's recommended
    8 * 3 * block^2 and 32 * 3 * block^2 for 3-channel images. MODE_HH is the
    full 8-path SGM (the better one; images are small).
    """

    min_disparity: int = 1
    num_disparities: int = 32
    block_size: int = 3
    disp12_max_diff: int = 1
    pre_filter_cap: int = 63
    uniqueness_ratio: int = 10
    speckle_window_size: int = 50
    speckle_range: int = 2
    mode: str = "HH"

    MODES = {
        "SGBM": cv2.STEREO_SGBM_MODE_SGBM,
        "HH": cv2.STEREO_SGBM_MODE_HH,
        "SGBM_3WAY": cv2.STEREO_SGBM_MODE_SGBM_3WAY,
        "HH4": cv2.STEREO_SGBM_MODE_HH4,
    }

    @classmethod
    def for_range(cls, lo: float, hi: float, **kwargs: Any) -> SGBMParams:
        low = max(0, math.floor(lo))
        return cls(min_disparity=low, num_disparities=16 * math.ceil((hi - low + 1) / 16), **kwargs)

    @property
    def p1(self) -> int:
        return 8 * 3 * self.block_size**2

    @property
    def p2(self) -> int:
        return 32 * 3 * self.block_size**2

    def as_dict(self) -> dict[str, Any]:
        return {**dataclasses.asdict(self), "P1": self.p1, "P2": self.p2}

    def matcher(self) -> cv2.StereoSGBM:
        return cv2.StereoSGBM_create(
            minDisparity=self.min_disparity,
            numDisparities=self.num_disparities,
            blockSize=self.block_size,
            P1=self.p1,
            P2=self.p2,
            disp12MaxDiff=self.disp12_max_diff,
            preFilterCap=self.pre_filter_cap,
            uniquenessRatio=self.uniqueness_ratio,
            speckleWindowSize=self.speckle_window_size,
            speckleRange=self.speckle_range,
            mode=self.MODES[self.mode],
        )


def sgbm_disparity(left: np.ndarray, right: np.ndarray, params: SGBMParams) -> np.ndarray:
    """StereoSGBM on uint8 RGB views; pixels it leaves without a match are NaN."""
    bgr = [cv2.cvtColor(np.ascontiguousarray(v), cv2.COLOR_RGB2BGR) for v in (left, right)]
    raw = params.matcher().compute(*bgr).astype(np.float32) / 16.0  # fixed point, 4 bits
    return np.where(raw >= params.min_disparity, raw, np.nan).astype(np.float32)


def _fill_along_last(d: np.ndarray) -> np.ndarray:
    """Each NaN takes min(nearest finite value before it, nearest after it) along
    the last axis, or the one that exists at a border."""
    n = d.shape[-1]
    known = np.isfinite(d)
    idx = np.broadcast_to(np.arange(n), d.shape)
    prev = np.maximum.accumulate(np.where(known, idx, -1), axis=-1)
    nxt = np.minimum.accumulate(np.where(known, idx, n)[..., ::-1], axis=-1)[..., ::-1]
    take = lambda i: np.where(  # noqa: E731
        (i >= 0) & (i < n), np.take_along_axis(d, np.clip(i, 0, n - 1), -1), np.nan
    )
    return np.where(known, d, np.fmin(take(prev), take(nxt)))


def fill_background(disparity: np.ndarray) -> np.ndarray:
    """The KITTI devkit's `interpolateBackground` for missing predictions: holes
    in a row take the smaller (farther) of the disparities on either side, row
    ends are extended, then rows without any value are filled the same way
    along columns. An image without a single value stays NaN."""
    filled = _fill_along_last(np.asarray(disparity, np.float32))
    if not np.isfinite(filled).all():
        filled = _fill_along_last(filled.T).T
    return filled


def mean_training_disparity(config: ConfigDict, scenes: int = MEAN_DISPARITY_SCENES) -> float:
    """Mean ground-truth disparity over the first training scenes of each source
    of `data.train`, as rendered (no augmentation, no curriculum), weighted
    like the mixture."""
    from nbs_jax.data.pipeline import open_train_source, parse_mixture

    resolution = tuple(int(v) for v in config.resolution)
    means, weights = [], []
    for spec, weight in parse_mixture(config.data.train):
        source = open_train_source(spec, resolution)
        values = []
        for i in range(min(scenes, len(source))):
            sample = source[i]
            mask = sample["valid"] & np.isfinite(sample["disparity"]) & (sample["disparity"] > 0)
            values.append(sample["disparity"][mask].astype(np.float64))
        means.append(float(np.mean(np.concatenate(values))))
        weights.append(weight)
    return float(np.average(means, weights=weights))


# --------------------------------------------------------------------------- evaluation


def eval_spec(config: ConfigDict) -> str:
    """The held-out set as a source spec, for `nbs eval --data`."""
    if config.eval.data:
        return config.eval.data
    h, w = (int(v) for v in config.resolution)
    return f"synthetic:{config.eval.samples}@seed={config.eval.seed},h={h},w={w}"


def eval_source(config: ConfigDict):
    """The held-out pairs of the `eval` section (the training loop's own), and
    their disparity range, which SGBM's search must cover."""
    from nbs_jax.data.pipeline import build_eval_source

    source = build_eval_source(config)
    synthetic = getattr(source, "source", source)  # a spec'd source comes wrapped
    if not hasattr(synthetic, "disparity_range"):
        raise ConfigError(
            f"the demo evaluates on procedural pairs: eval.data must be '' or a synthetic "
            f"spec, got {config.eval.data!r}"
        )
    return source, synthetic.disparity_range


def _summary(result: Mapping[str, Any]) -> dict[str, Any]:
    """The headline blocks of an `evaluate` result (every metric it has)."""
    return {region: result[region] for region in REGIONS}


def evaluate_rows(
    config: ConfigDict, workdir: Path, *, progress: bool = True
) -> tuple[dict[str, Any], dict[str, Callable[[Mapping[str, Any]], np.ndarray]]]:
    """The three rows over the held-out set (each one `nbs_jax.eval.runner` run,
    per-scene records in `<workdir>/eval/<row>.jsonl`); also returns the
    predictors, for the figures."""
    from nbs_jax.eval.runner import evaluate
    from nbs_jax.inference import Predictor

    source, disparity_range = eval_source(config)
    data = eval_spec(config)
    predictor = Predictor.from_checkpoint(workdir, batch_size=1)
    constant = mean_training_disparity(config)
    sgbm = SGBMParams.for_range(*disparity_range)

    matches: dict[str, np.ndarray] = {}  # scene -> SGBM output with its holes

    def raw_sgbm(sample: Mapping[str, Any]) -> np.ndarray:
        # Three consumers (filled, holes as errors, density), one match per pair.
        scene = sample["meta"]["scene"]
        if scene not in matches:
            matches[scene] = sgbm_disparity(sample["left"], sample["right"], sgbm)
        return matches[scene]

    predictors = {
        "model": lambda s: predictor(s["left"], s["right"]).disparity,
        "constant": lambda s: np.full(s["disparity"].shape, constant, np.float32),
        "sgbm": lambda s: fill_background(raw_sgbm(s)),
    }
    labels = {
        "model": f"checkpoint:{workdir}",
        "constant": f"constant:{constant:.4f}",
        "sgbm": f"sgbm:{json.dumps(sgbm.as_dict(), sort_keys=True)}+kitti_fill",
        "sgbm_holes": f"sgbm:{json.dumps(sgbm.as_dict(), sort_keys=True)}",
    }
    results = {}
    for name, fn in [*predictors.items(), ("sgbm_holes", raw_sgbm)]:
        results[name] = evaluate(
            source,
            fn,
            name=data,
            predictor=labels[name],
            records_path=workdir / "eval" / f"{name}.jsonl",
            progress=progress,
        )
    density = float(np.mean([np.isfinite(raw_sgbm(source[i])).mean() for i in range(len(source))]))
    rows = {
        "model": {**_summary(results["model"]), "checkpoint": str(workdir / "checkpoints")},
        "constant": {**_summary(results["constant"]), "disparity": constant},
        "sgbm": {
            **_summary(results["sgbm"]),
            "params": sgbm.as_dict(),
            "density": density,
            "holes": "filled by the KITTI devkit's background interpolation",
            # The same matches with the holes left in, counted as errors.
            "holes_as_errors": _summary(results["sgbm_holes"]),
        },
    }
    return rows, predictors


def format_table(rows: Mapping[str, Mapping[str, Any]], title: str = "") -> str:
    """One line per row: EPE and bad@1/2/4 (%) on all and non-occluded pixels."""
    width = max(len(name) for name in rows)
    cell = 7
    group = len(TABLE_METRICS) * (cell + 1) - 1
    head = " " * width + "".join(f" | {r + ' pixels':^{group}}" for r in ("all", "noc"))
    cols = " " * width + (" | " + " ".join(f"{t:>{cell}}" for _, t in TABLE_METRICS)) * 2
    lines = [title] if title else []
    lines += [head, cols, "-" * len(cols)]
    for name, row in rows.items():
        cells = ""
        for region in REGIONS:
            block = row.get(region) or {}
            cells += " | " + " ".join(
                f"{_number(block.get(key)):>{cell}}" for key, _ in TABLE_METRICS
            )
        lines.append(f"{name:<{width}}{cells}")
    return "\n".join(lines)


def _number(value: Any) -> str:
    if value is None:
        return "-"
    return f"{value:.2f}" if math.isfinite(value) else str(value)


# --------------------------------------------------------------------------- figures


FIGURE_TILE_WIDTH = 384  # tiles are upscaled (nearest neighbour) to at least this width
ERROR_RANGE = 4.0  # px: the error maps' colour scale runs from 0 to this (and above)


def _label(image: np.ndarray, text: str) -> np.ndarray:
    """`image` (RGB uint8) with a caption strip on top."""
    scale = image.shape[1] / 256  # the text grows with the tile
    height = int(round(14 * max(scale, 1.0)))
    strip = np.full((height, image.shape[1], 3), 255, np.uint8)
    font = 0.35 * max(scale, 1.0)
    cv2.putText(strip, text, (2, height - 3), cv2.FONT_HERSHEY_SIMPLEX, font, (0, 0, 0), 1,
                cv2.LINE_AA)  # fmt: skip
    return np.concatenate([strip, image], axis=0)


def error_map(prediction: np.ndarray, gt: np.ndarray, limit: float = ERROR_RANGE) -> np.ndarray:
    """|prediction - gt| as inferno RGB uint8 over [0, limit] px (black = exact,
    yellow = limit or more; non-finite predictions are yellow too)."""
    err = np.abs(prediction.astype(np.float64) - gt)
    scaled = np.where(np.isfinite(err), np.clip(err / limit, 0.0, 1.0), 1.0)
    gray = np.round(scaled * 255).astype(np.uint8)
    return cv2.cvtColor(cv2.applyColorMap(gray, cv2.COLORMAP_INFERNO), cv2.COLOR_BGR2RGB)


def write_pair_figures(
    config: ConfigDict,
    predictors: Mapping[str, Callable[[Mapping[str, Any]], np.ndarray]],
    out_dir: Path,
    count: int = FIGURE_PAIRS,
) -> list[Path]:
    """`pairNN_color.png`: left view, ground truth, model, the model's error,
    SGBM, SGBM's error. Disparities share one colour scale (turbo over the
    ground truth's robust range; near is red), errors another (inferno over
    0..ERROR_RANGE px). The 64x128 tiles are upscaled by an integer factor with
    nearest-neighbour sampling, so each pixel stays a visible block."""
    from nbs_jax.inference.predictor import COLOR_PERCENTILES, colorize

    source, _ = eval_source(config)
    paths = []
    for i in range(min(count, len(source))):
        sample = source[i]
        gt = sample["disparity"]
        maps = {"ground truth": gt}
        maps.update({name: predictors[name](sample) for name in ("model", "sgbm")})
        # One colorize call over the side-by-side maps, clipped to the ground
        # truth's robust range (which the clipped ground truth spans), gives
        # them one scale.
        lo, hi = np.percentile(gt, COLOR_PERCENTILES)
        stacked = np.concatenate([np.clip(m, lo, hi) for m in maps.values()], axis=1)
        coloured = colorize(stacked, np.isfinite(stacked), percentiles=(0.0, 100.0))
        w = gt.shape[1]
        tiles = {"left view": sample["left"]}
        for k, name in enumerate(maps):
            tiles[name] = coloured[:, k * w : (k + 1) * w]
            if name != "ground truth":
                tiles[f"{name} |error| 0-{ERROR_RANGE:g} px"] = error_map(maps[name], gt)
        factor = max(1, -(-FIGURE_TILE_WIDTH // w))  # ceil
        row = [
            _label(cv2.resize(t, None, fx=factor, fy=factor, interpolation=cv2.INTER_NEAREST), n)
            for n, t in tiles.items()
        ]
        gap = np.full((row[0].shape[0], 4, 3), 255, np.uint8)
        figure = np.concatenate([x for tile in row for x in (tile, gap)][:-1], axis=1)
        path = out_dir / f"pair{i:02d}_color.png"
        cv2.imwrite(str(path), cv2.cvtColor(figure, cv2.COLOR_RGB2BGR))
        paths.append(path)
    return paths


def write_loss_curve(workdir: Path, rows: Mapping[str, Any], path: Path) -> Path:
    """Training loss (and its L1 / gradient-matching terms) per logged step, and
    the held-out EPE of the periodic evaluations beside the baselines'."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from nbs_jax.train.writers import read_jsonl

    records = read_jsonl(workdir / "metrics.jsonl")
    train = [r for r in records if "loss" in r]
    evals = [r for r in records if "eval/all/epe" in r]
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6), constrained_layout=True)
    ax = axes[0]
    for key in ("loss", "l1", "gm"):
        points = [(r["step"], r[key]) for r in train if key in r]
        if points:
            ax.plot(*zip(*points, strict=True), label=key)
    ax.set(xlabel="step", ylabel="training loss", title="training loss (mean per log interval)")
    ax.legend()
    ax = axes[1]
    if evals:
        ax.plot([r["step"] for r in evals], [r["eval/all/epe"] for r in evals], "o-", label="model")
    for name, style in (("constant", "--"), ("sgbm", ":")):
        epe = rows.get(name, {}).get("all", {}).get("epe")
        if epe is not None and math.isfinite(epe):
            ax.axhline(epe, linestyle=style, color="gray", label=name)
    final = rows.get("model", {}).get("all", {}).get("epe")
    if final is not None and train:
        ax.plot([train[-1]["step"]], [final], "k*", markersize=10, label="model (final)")
    ax.set(xlabel="step", ylabel="EPE (px)", title="held-out EPE, all pixels")
    ax.legend()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


# --------------------------------------------------------------------------- the run


@dataclasses.dataclass
class DemoResult:
    rows: dict[str, Any]
    table: str
    files: list[Path]
    finished: bool  # False: training was interrupted (rerun to resume)


def _finished_step(workdir: Path) -> int | None:
    from nbs_jax.checkpoint import find_checkpoint
    from nbs_jax.errors import CheckpointError

    try:
        return find_checkpoint(workdir)[1]
    except CheckpointError:
        return None


def _train_records(workdir: Path) -> list[dict[str, Any]]:
    from nbs_jax.train.writers import read_jsonl

    path = workdir / "metrics.jsonl"
    return [r for r in read_jsonl(path) if "loss" in r] if path.is_file() else []


def run(
    workdir: str | Path,
    minutes: float | None = None,
    *,
    config_path: str = DEFAULT_CONFIG,
    overrides: Sequence[str] = (),
    progress: bool = True,
    echo: Callable[[str], None] = print,
) -> DemoResult:
    """Trains (or resumes) in `workdir`, then evaluates and writes the results."""
    from nbs_jax.train.loop import train

    workdir = Path(workdir).expanduser().resolve()
    config = demo_config(workdir, minutes, config_path, overrides)
    if not progress:
        config.train.progress_bar = False
    steps = int(config.train.steps)
    done = _finished_step(workdir)
    started = time.perf_counter()
    if done is None or done < steps:
        echo(
            f"nbs demo: training {config.name} for {steps} steps (~{config.demo.minutes:g} min "
            f"on 2 CPU cores) in {workdir}" + (f", resuming from step {done}" if done else "")
        )
        state = train(config, workdir)
        if int(state.step) < steps:
            echo(f"nbs demo: stopped at step {int(state.step)}; run it again to resume")
            return DemoResult({}, "", [], finished=False)
    train_time = time.perf_counter() - started

    echo(f"nbs demo: evaluating on {config.eval.samples} held-out pairs ({eval_spec(config)})")
    rows, predictors = evaluate_rows(config, workdir, progress=progress)
    records = _train_records(workdir)
    speeds = [r["samples_per_s"] for r in records if "samples_per_s" in r]
    summary = {
        "config": config_path,
        "minutes": float(config.demo.minutes),
        "steps": steps,
        "batch_size": int(config.train.batch_size),
        "resolution": [int(v) for v in config.resolution],
        "train_seconds_this_run": round(train_time, 1),
        "samples_per_s": float(np.median(speeds)) if speeds else None,
        "first_loss": records[0]["loss"] if records else None,
        "last_loss": records[-1]["loss"] if records else None,
        "eval": {
            "data": eval_spec(config),
            "pairs": int(config.eval.samples),
            "averaging": "per_image",
        },
    }
    results = {**rows, "run": summary}
    path = workdir / "results.json"
    path.write_text(json.dumps(results, indent=2))
    table = format_table(
        {name: rows[name] for name in ROWS},
        title=f"{config.eval.samples} held-out pairs, {steps} training steps; "
        "EPE in px, bad@X in % of pixels",
    )
    figures = write_pair_figures(config, predictors, workdir)
    curve = write_loss_curve(workdir, rows, workdir / "loss_curve.png")
    density = rows["sgbm"]["density"]
    echo(table)
    echo(
        f"sgbm: {100 * density:.1f}% of pixels matched, the rest filled KITTI-style "
        f"(holes counted as errors instead: bad@2 all "
        f"{_number(rows['sgbm']['holes_as_errors']['all']['bad2'])}%)"
    )
    echo(f"wrote {path}, {curve.name} and {len(figures)} *_color.png in {workdir}")
    echo(
        f"the checkpoint works as is: nbs predict --checkpoint {workdir} LEFT RIGHT -o OUT; "
        f"nbs eval --checkpoint {workdir} --data {eval_spec(config)}"
    )
    return DemoResult(rows, table, [path, curve, *figures], finished=True)
