"""`nbs demo`: train a tiny NBS on CPU, then score it against two baselines.

    budget -> plan (steps) -> nbs_jax.train.loop.train -> checkpoint
           -> nbs_jax.eval.runner on held-out procedural pairs, three rows:
              model     Predictor.from_checkpoint(workdir)
              constant  the mean training disparity everywhere
              sgbm      OpenCV StereoSGBM, fixed parameters (nbs_jax.eval.baselines)
           -> table, results.json, *_color.png, loss_curve.png (nbs_jax.viz)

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
import tempfile
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from nbs_jax import storage
from nbs_jax.config import ConfigDict, config_to_dict, load_config, load_config_json
from nbs_jax.errors import ConfigError
from nbs_jax.eval.baselines import SGBMParams, fill_background, sgbm_disparity
from nbs_jax.viz import write_loss_curve, write_pair_figures

DEFAULT_CONFIG = "demo_cpu"
ROWS = ("model", "constant", "sgbm")
REGIONS = ("all", "noc")
TABLE_METRICS = (("epe", "EPE"), ("bad1", "bad@1"), ("bad2", "bad@2"), ("bad4", "bad@4"))
HARD_SEED = 2_000_003  # the harder held-out set's; training uses 0, the held-out set 1000003
MEAN_DISPARITY_SCENES = 256  # training scenes averaged for the constant baseline
# Keys that change what is shown, not what is computed: a rerun may differ in them.
PRESENTATION_KEYS = ("train.progress_bar ",)


# --------------------------------------------------------------------------- the plan


def plan(config: ConfigDict, minutes: float) -> ConfigDict:
    """The config's run rescaled from its `demo.minutes` budget to `minutes`.

    Every length (steps, warmup, attention-aux decay, checkpoint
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


def mean_training_disparity(config: ConfigDict, scenes: int = MEAN_DISPARITY_SCENES) -> float:
    """Mean ground-truth disparity over the first training scenes of each source
    of `data.train`, as rendered (no augmentation), weighted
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


def eval_source(config: ConfigDict, data: str | None = None):
    """The held-out pairs of `data` (a source spec; default: the `eval`
    section's, the training loop's own), and their synthetic source, whose
    disparity range SGBM's search must cover."""
    from nbs_jax.data import pipeline
    from nbs_jax.data.registry import open_source

    source = pipeline.build_eval_source(config) if data is None else open_source(data)
    synthetic = getattr(source, "source", source)  # a spec'd source comes wrapped
    if not hasattr(synthetic, "disparity_range"):
        raise ConfigError(
            f"the demo evaluates on procedural pairs: eval.data must be '' or a synthetic "
            f"spec, got {data or config.eval.data!r}"
        )
    return source, synthetic


def probe_sets(config: ConfigDict) -> dict[str, str]:
    """The probes' synthetic specs (no "synthetic:" prefix), `demo.probe_pairs`
    pairs each: "demo", the held-out scenes; "dots", the same layouts as
    random-dot stereograms (one view alone holds no depth cue); "hard", the
    harder held-out set, never trained on: the demo's size and disparity
    range with other textures, steep slants, curved surfaces, thin bars, weak
    and repeated texture and random-dot scenes
    (`nbs_jax.data.synthetic.HARD_SPEC_KEYS`), on its own seed."""
    from nbs_jax.data.synthetic import HARD_SPEC_KEYS

    held_out = eval_source(config)[1]
    lo, hi = held_out.disparity_range
    size = f"h={held_out.height},w={held_out.width},min_disp={lo:g},max_disp={hi:g}"
    pairs = int(config.demo.probe_pairs)
    return {
        "demo": f"{pairs}@seed={held_out.seed},{size}",
        "dots": f"{pairs}@seed={held_out.seed},{size},texture=dots,photometric=0",
        "hard": f"{pairs}@seed={HARD_SEED},{size},{HARD_SPEC_KEYS}",
    }


def _summary(result: Mapping[str, Any]) -> dict[str, Any]:
    """The headline blocks of an `evaluate` result (every metric it has)."""
    return {region: result[region] for region in REGIONS}


def evaluate_rows(
    config: ConfigDict,
    workdir: Path,
    *,
    data: str | None = None,
    set_name: str | None = None,
    progress: bool = True,
    out: Path | None = None,
) -> tuple[dict[str, Any], dict[str, Callable[[Mapping[str, Any]], np.ndarray]]]:
    """The three rows over the held-out set `data` (a source spec; default:
    the `eval` section's). Each row is one `nbs_jax.eval.runner` run, with
    per-scene records in `<out>/eval/[<set_name>/]<row>.jsonl` (`out`: the
    workdir unless given). Also returns the predictors, for the figures."""
    from nbs_jax.eval.runner import evaluate
    from nbs_jax.inference import Predictor

    source, synthetic = eval_source(config, data)
    records = (out or workdir) / "eval" / (set_name or "")
    data = data or eval_spec(config)
    predictor = Predictor.from_checkpoint(workdir, batch_size=1)
    constant = mean_training_disparity(config)
    sgbm = SGBMParams.for_range(*synthetic.disparity_range)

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
            records_path=records / f"{name}.jsonl",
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


def probe(
    config: ConfigDict, workdir: Path, *, progress: bool = True, out: Path | None = None
) -> dict[str, Any]:
    """Beyond the held-out set, for a finished run (`nbs_jax.eval.probes`):

    - "hard": the three rows on the harder held-out set (`probe_sets`);
    - "resolution": the held-out scenes at each `demo.resolution_scales` x the
      training size, run at their own size and at the native one, beside the
      constant (scaled) and SGBM (range scaled);
    - "confidence": the sparsification AUC of the learned confidence, the
      left-right check, their product, the oracle and random, on each set.
    """
    from nbs_jax.eval import probes
    from nbs_jax.inference import Predictor
    from nbs_jax.inference.confidence import LRCheck

    sets = probe_sets(config)
    hard, _ = evaluate_rows(
        config,
        workdir,
        data=f"synthetic:{sets['hard']}",
        set_name="hard",
        progress=progress,
        out=out,
    )
    constant = mean_training_disparity(config)
    patch = int(config.model.patch_size)
    width = probes.scaled_source(sets["demo"], 1.0, patch).width

    def scaled_constant(scale: float):
        value = constant * probes.scaled_source(sets["demo"], scale, patch).width / width
        return lambda s: np.full(s["disparity"].shape, value, np.float32)

    def scaled_sgbm(scale: float):
        source = probes.scaled_source(sets["demo"], scale, patch)
        params = SGBMParams.for_range(*source.disparity_range)
        return lambda s: fill_background(sgbm_disparity(s["left"], s["right"], params))

    scales = tuple(float(k) for k in config.demo.resolution_scales)
    resolution = probes.resolution_probe(
        str(workdir),
        sets["demo"],
        scales,
        extra={"constant": scaled_constant, "sgbm": scaled_sgbm},
    )
    predictor = Predictor.from_checkpoint(workdir, batch_size=8, lr_check=LRCheck())
    return {
        "hard": hard,
        "resolution": resolution,
        "confidence": probes.confidence_probe(predictor, sets),
    }


def format_probes(runs: Mapping[str, Mapping[str, Any]]) -> str:
    """The resolution and confidence blocks of `probe`, one or more runs
    (name -> blocks), as two tables."""
    lines = ["EPE (px, all pixels) of the held-out scenes rendered at k x the training size"]
    for i, (name, blocks) in enumerate(runs.items()):
        res = blocks["resolution"]
        scales = list(res["scales"])
        if not i:
            head = "".join(f"{k:>8}" for k in scales)
            lines.append(f"{'run':<14}{'row':<10}{head}{'ratio':>8}")
        for row, ratio in res["epe_ratio"].items():
            cells = "".join(f"{res['scales'][k][row]['all']['epe']:>8.3f}" for k in scales)
            lines.append(f"{name:<14}{row:<10}{cells}{ratio:>8.3f}")
    lines += ["ratio: (EPE at the largest k / k) / EPE at 1x", ""]
    lines.append("sparsification AUC as a multiple of a random ranking's (lower is better)")
    keys = ("learned", "lr-check", "product", "oracle")
    head = "".join(f"{k:>10}" for k in keys)
    lines.append(f"{'run':<14}{'set':<10}{'EPE':>8}{'random':>8}{head}")
    for name, blocks in runs.items():
        for set_name, row in blocks["confidence"].items():
            cells = "".join(
                f"{row[k + '_vs_random']:>10.3f}" if math.isfinite(row[k]) else f"{'-':>10}"
                for k in keys
            )
            lines.append(f"{name:<14}{set_name:<10}{row['epe']:>8.3f}{row['random']:>8.3f}{cells}")
    return "\n".join(lines)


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
    """Trains (or resumes) in `workdir`, then evaluates and writes the results.
    The workdir is locked for the whole run (nbs_jax.train.workdir_lock)."""
    from nbs_jax.train.workdir_lock import workdir_lock

    workdir = storage.run_path(workdir)
    with workdir_lock(workdir):
        if not storage.is_remote(workdir):
            return _run(workdir, workdir, minutes, config_path, overrides, progress, echo)
        # Training writes to the store itself; the reports are written here
        # first (OpenCV, matplotlib and the eval records write local files).
        with tempfile.TemporaryDirectory(prefix="nbs-demo-") as staging:
            result = _run(workdir, Path(staging), minutes, config_path, overrides, progress, echo)
            storage.upload_tree(Path(staging), workdir)
        return dataclasses.replace(
            result, files=[workdir / str(Path(f).relative_to(staging)) for f in result.files]
        )


def expected_minutes_line(seconds_per_step: float, steps: int, minutes: float) -> str:
    """What the plan takes at the measured speed, and the --minutes that fits
    the budget on this machine (the plan's steps scale with --minutes)."""
    expected = seconds_per_step * steps / 60
    fit = minutes * minutes / expected
    return (
        f"nbs demo: {seconds_per_step:.2f} s a step here: the {steps}-step plan takes about "
        f"{expected:.0f} min on this machine; --minutes {fit:.1f} would fit {minutes:g} minutes"
    )


def _run(
    workdir: Path,
    out: Path,
    minutes: float | None,
    config_path: str,
    overrides: Sequence[str],
    progress: bool,
    echo: Callable[[str], None],
) -> DemoResult:
    from nbs_jax.train.loop import train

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
        budget = float(config.demo.minutes)
        state = train(
            config,
            workdir,
            on_step_time=lambda s: echo(expected_minutes_line(s, steps, budget)),
        )
        if int(state.step) < steps:
            echo(f"nbs demo: stopped at step {int(state.step)}; run it again to resume")
            return DemoResult({}, "", [], finished=False)
    train_time = time.perf_counter() - started

    echo(f"nbs demo: evaluating on {config.eval.samples} held-out pairs ({eval_spec(config)})")
    rows, predictors = evaluate_rows(config, workdir, progress=progress, out=out)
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
    echo("nbs demo: probing the harder set, other resolutions and the confidence")
    blocks = probe(config, workdir, progress=progress, out=out)
    summary["hard"] = {"data": f"synthetic:{probe_sets(config)['hard']}"}
    results = {**rows, **blocks, "run": summary}
    path = out / "results.json"
    path.write_text(json.dumps(results, indent=2))
    table = format_table(
        {name: rows[name] for name in ROWS},
        title=f"{config.eval.samples} held-out pairs, {steps} training steps; "
        "EPE in px, bad@X in % of pixels",
    )
    figures = write_pair_figures(eval_source(config)[0], predictors, out)
    curve = write_loss_curve(workdir, rows, out / "loss_curve.png")
    density = rows["sgbm"]["density"]
    echo(table)
    echo(
        f"sgbm: {100 * density:.1f}% of pixels matched, the rest filled KITTI-style "
        f"(holes counted as errors instead: bad@2 all "
        f"{_number(rows['sgbm']['holes_as_errors']['all']['bad2'])}%)"
    )
    echo(format_table(blocks["hard"], title="the harder held-out set (never trained on)"))
    echo(format_probes({"model": blocks}))
    echo(f"wrote {path}, {curve.name} and {len(figures)} *_color.png in {workdir}")
    echo(
        f"the checkpoint works as is: nbs predict --checkpoint {workdir} LEFT RIGHT -o OUT; "
        f"nbs eval --checkpoint {workdir} --data {eval_spec(config)}"
    )
    return DemoResult(rows, table, [path, curve, *figures], finished=True)
