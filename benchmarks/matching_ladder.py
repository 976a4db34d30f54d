"""Does the tiny NBS learn to match? Short trainings on graded data, one table.

    python benchmarks/matching_ladder.py [--rungs D0/base,D0/mimetic ...] [--steps 300]

Each rung trains `configs/demo_cpu.py`'s model (its from-scratch options
reset to off, then the rung's own) through the real train loop
(grain pipeline, Muon-AdamW, `nbs_jax.train.loop.train`) on one data variant
of the procedural source with a set of from-scratch options, then scores 64
held-out pairs (seed 1000003; training uses seed 0). Data, easiest first:

- D0: random dots, the right view a constant shift of the left by 1, 2 or 3
  whole patches (8, 16, 24 px; a shift of 0 would be invalid ground truth);
- D1: random dots, a constant continuous shift in [1, 16] px (sub-patch);
- D2: layered random-dot stereograms: the demo's scene layouts, every surface
  the same dot texture, so one view alone holds no depth cue;
- D3: the demo's procedural scenes, without augmentation or photometric
  differences;
- demo: the demo's data as it trains (augmentation, photometric differences).

`A>B` is a curriculum: half the steps on A, then the other half on B from A's
params, scored on B (e.g. `D0>D1`: whole-patch shifts before sub-patch ones).

Columns: held-out EPE of the model, of the constant predictor (the mean
training disparity) and of StereoSGBM (the demo's parameters, holes filled),
and routing: the attention mass that the left patch tokens of the first
global block put on their ground-truth right tokens (best head; the
interpolated pair of tokens, `nbs_jax.routing`), as a multiple of chance
(1 / number of keys); 2x/1x: the resolution rung, (EPE / 2) with the held-out
scenes rendered at twice the size (disparities doubled) and run at that size,
over the 1x EPE (1.00: the model holds at the new size). `fusion` rungs are
the early-fusion diagnostic (both views on channels in one patch embedding):
not NBS, a bound on what decoder, data and budget reach once routing is
trivial; they have no routing figure.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from nbs_jax import demo, routing
from nbs_jax.config import ConfigDict, apply_overrides, load_config
from nbs_jax.data.synthetic import SyntheticStereo
from nbs_jax.eval import probes
from nbs_jax.eval.baselines import SGBMParams, fill_background, sgbm_disparity
from nbs_jax.model import build_model
from nbs_jax.train.loop import train

H, W = 64, 128
EVAL_SEED = 1_000_003
# Training specs give no size: the pipeline renders them with the crop's margin
# (nbs_jax.data.pipeline.open_train_source), so crops keep the native scale of
# the held-out pairs, which are rendered at exactly H x W.
COMMON = "photometric=0"
DATA = {
    "D0": f"layout=plane,texture=dots,min_disp=8,max_disp=24,disp_step=8,{COMMON}",
    "D1": f"layout=plane,texture=dots,min_disp=1,max_disp=16,{COMMON}",
    "D2": f"texture=dots,min_disp=1,max_disp=16,{COMMON}",
    "D3": f"min_disp=1,max_disp=16,{COMMON}",
    "demo": "",  # the config's own data, augmentation on
}
# Trained on D3 and D2 half and half, scored on D3: random-dot pairs hold no
# monocular cue, so only matching lowers their loss.
MIXED = {"D3+D2": ("D3", "D2")}
OPTIONS = {
    "base": [],
    "pos1": ["model.init.pos_embed_std=1.0", "model.init.view_embed_std=1.0"],
    "mimetic": ["model.init.mimetic_qk=1.0", "model.init.mimetic_vo=0.5"],
    "mim+pos1": [
        "model.init.mimetic_qk=1.0",
        "model.init.mimetic_vo=0.5",
        "model.init.pos_embed_std=1.0",
        "model.init.view_embed_std=1.0",
    ],
    "rope": ["model.rope=true", "model.init.view_embed_std=1.0"],
    "rope+mim": [
        "model.rope=true",
        "model.init.view_embed_std=1.0",
        "model.init.mimetic_qk=1.0",
        "model.init.mimetic_vo=0.5",
    ],  # fmt: skip
    "qknorm+rope+mim": [
        "model.qk_norm=true",
        "model.rope=true",
        "model.init.view_embed_std=1.0",
        "model.init.mimetic_qk=1.0",
        "model.init.mimetic_vo=0.5",
    ],  # fmt: skip
    "aux": ["loss.attention_aux.weight=1.0"],
    "aux+pos1": [
        "loss.attention_aux.weight=1.0",
        "model.init.pos_embed_std=1.0",
        "model.init.view_embed_std=1.0",
    ],  # fmt: skip
    "aux+rope+mim": [
        "loss.attention_aux.weight=1.0",
        "model.rope=true",
        "model.init.view_embed_std=1.0",
        "model.init.mimetic_qk=1.0",
        "model.init.mimetic_vo=0.5",
    ],  # fmt: skip
    "aux+rope+mim+pos1": [
        "loss.attention_aux.weight=1.0",
        "model.rope=true",
        "model.init.pos_embed_std=1.0",
        "model.init.view_embed_std=1.0",
        "model.init.mimetic_qk=1.0",
        "model.init.mimetic_vo=0.5",
    ],  # fmt: skip
    "aux+mim+pos1": [
        "loss.attention_aux.weight=1.0",
        "model.init.pos_embed_std=1.0",
        "model.init.view_embed_std=1.0",
        "model.init.mimetic_qk=1.0",
        "model.init.mimetic_vo=0.5",
    ],  # fmt: skip
    "aux+rope+mim+sincos": [
        "loss.attention_aux.weight=1.0",
        "model.rope=true",
        "model.init.pos_embed=sincos",
        "model.init.pos_embed_std=1.0",
        "model.init.view_embed_std=1.0",
        "model.init.mimetic_qk=1.0",
        "model.init.mimetic_vo=0.5",
    ],  # fmt: skip
    "fusion": ["model.early_fusion=true"],
}
# The full set plus one more option each: RoPE on values and outputs
# (model.rope_values), QK-norm.
FULL = "aux+rope+mim+pos1"
OPTIONS[FULL + "+rv"] = [*OPTIONS[FULL], "model.rope_values=true"]
OPTIONS[FULL + "+qknorm"] = [*OPTIONS[FULL], "model.qk_norm=true"]
# Patch size: 16-px patches (4 x 8 tokens a view) put every disparity of D1
# within one or two tokens.
OPTIONS[FULL + "+rv+p16"] = [*OPTIONS[FULL + "+rv"], "model.patch_size=16"]
# The resolution rung: positions from RoPE alone, no learned grid to resample
# at another size (model.absolute_pos); read its 2x/1x column.
OPTIONS[FULL + "+rv-grid"] = [*OPTIONS[FULL + "+rv"], "model.absolute_pos=false"]
DEFAULT_RUNGS = [
    *("D0/base", f"D0/{FULL}", f"D0/{FULL}+rv", f"D1/{FULL}", f"D1/{FULL}+rv"),
    *("D2/base", f"D2/{FULL}", f"D2/{FULL}+rv", "D2/fusion"),
    *(f"D3/{FULL}", f"D3/{FULL}+rv", f"D3/{FULL}+rv-grid", "D3/fusion"),
]


# The demo config's from-scratch choices, undone so that each rung names all of
# its options ("base" is the demo's model with every option off).
RESET = [
    "model.rope=false",
    "model.rope_values=false",
    "model.absolute_pos=true",
    "model.pos_grid=16",
    "model.decoder.confidence=false",
    "model.qk_norm=false",
    "model.early_fusion=false",
    "model.init.pos_embed=normal",
    "model.init.pos_embed_std=0.02",
    "model.init.view_embed_std=0.02",
    "model.init.mimetic_qk=0.0",
    "model.init.mimetic_vo=0.0",
    "loss.attention_aux.weight=0.0",
    "loss.attention_aux.decay_steps=0",
]


def rung_config(rung: str, steps: int, extra: list[str]) -> ConfigDict:
    data, _, option = rung.partition("/")
    if data not in {**DATA, **MIXED} or option not in OPTIONS:
        raise SystemExit(
            f"unknown rung {rung!r}: data in {[*DATA, *MIXED]}, options in {list(OPTIONS)}"
        )
    parts = MIXED.get(data, (data,))
    config = load_config("demo_cpu")
    overrides = [
        f"train.steps={steps}",
        f"optim.total_steps={steps}",
        f"optim.warmup_steps={min(50, steps // 6)}",
        "eval.every=0",
        f"checkpoint.every={steps}",
        "checkpoint.keep=1",
        "train.progress_bar=false",
        "train.tensorboard=false",
        f"train.log_every={max(steps // 6, 1)}",
    ]
    if DATA[parts[0]]:
        overrides += ["data.augment.enabled=false"]
    config = apply_overrides(config, RESET + overrides + OPTIONS[option] + extra)
    if DATA[parts[0]]:
        with config.unlocked():
            config.data.train = tuple(
                (f"synthetic:100000@seed=0,{DATA[p]}", 1.0 / len(parts)) for p in parts
            )
            config.eval.data = f"synthetic:64@seed={EVAL_SEED},h={H},w={W},{DATA[parts[0]]}"
    return config


def heldout(config: ConfigDict, n: int) -> list[dict]:
    spec = config.eval.data.split(":", 1)[1]
    source = SyntheticStereo.from_spec(spec)
    return [source[i] for i in range(min(n, len(source)))]


def epe(pred: np.ndarray, sample: dict) -> float:
    mask = sample["valid"] & np.isfinite(sample["disparity"]) & (sample["disparity"] > 0)
    return float(np.abs(pred - sample["disparity"])[mask].mean())


def epe_at_scale(config: ConfigDict, params, n: int, scale: float) -> float:
    """Held-out EPE / scale with the held-out scenes rendered at `scale` x the
    size, disparities scaled (`nbs_jax.eval.probes.scaled_source`), each run at
    its own size: 1 x the 1x EPE when the model holds at the new size."""
    spec = config.eval.data.split(":", 1)[1]
    source = probes.scaled_source(spec, scale, config.model.patch_size)
    forward = jax.jit(build_model(config).apply)
    errors = []
    for i in range(min(n, len(source))):
        s = source[i]
        left, right = (s[k][None].astype(np.float32) / 255 for k in ("left", "right"))
        errors.append(epe(np.asarray(forward({"params": params}, left, right))[0], s))
    return float(np.mean(errors)) / (source.width / SyntheticStereo.from_spec(spec).width)


def score(config: ConfigDict, params, samples: list[dict]) -> dict[str, float]:
    model = build_model(config)
    capture = not config.model.early_fusion
    if capture:
        model = routing.capturing(model)
    prefix = model.config.prefix
    patch = model.config.patch_size

    @jax.jit
    def forward(params, left, right, disp, valid):
        if not capture:
            return model.apply({"params": params}, left, right), jnp.zeros(()), jnp.zeros(())
        pred, state = model.apply({"params": params}, left, right, mutable=["intermediates"])
        first = next(
            iter(routing.captured_qk(state["intermediates"], model.config.global_layers).values())
        )
        mass, chance = routing.routing_mass(first, disp, valid, patch, prefix)
        return pred, mass.max(), chance

    errors, masses, chance = [], [], 1.0
    for i in range(0, len(samples), 16):
        chunk = samples[i : i + 16]
        batch = {key: np.stack([s[key] for s in chunk]) for key in chunk[0] if key != "meta"}
        left, right = (batch[k].astype(np.float32) / 255 for k in ("left", "right"))
        pred, mass, chance = forward(params, left, right, batch["disparity"], batch["valid"])
        errors += [epe(p, s) for p, s in zip(np.asarray(pred), chunk, strict=True)]
        masses.append(float(mass) * len(chunk))
    constant = demo.mean_training_disparity(config, scenes=128)
    lo, hi = SyntheticStereo.from_spec(config.eval.data.split(":", 1)[1]).disparity_range
    sgbm = SGBMParams.for_range(lo, hi)
    sgbm_epe = [epe(fill_background(sgbm_disparity(s["left"], s["right"], sgbm)), s)
                for s in samples]  # fmt: skip
    return {
        "epe": float(np.mean(errors)),
        "constant": float(
            np.mean([epe(np.full_like(s["disparity"], constant), s) for s in samples])
        ),  # fmt: skip
        "sgbm": float(np.mean(sgbm_epe)),
        "routing": (sum(masses) / len(samples)) / float(chance) if capture else float("nan"),
        "epe_2x": epe_at_scale(config, params, len(samples), 2.0),
    }


def train_rung(config: ConfigDict, workdir: str) -> tuple:
    state = train(config, workdir)
    lines = (Path(workdir) / "metrics.jsonl").read_text().splitlines()
    records = [json.loads(x) for x in lines if x]
    return state, [r["l1"] for r in records if "l1" in r]


def run_rung(rung: str, steps: int, extra: list[str], samples: int) -> dict:
    """A rung `A>B/options` is a curriculum: half the steps on A, then the rest
    on B from A's params (a fresh optimizer and warmup), scored on B."""
    data, _, option = rung.partition("/")
    stages = data.split(">")
    lengths = [steps // len(stages)] * (len(stages) - 1)
    lengths.append(steps - sum(lengths))
    t = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="ladder_") as root:
        previous = ""
        for i, (stage, length) in enumerate(zip(stages, lengths, strict=True)):
            config = rung_config(f"{stage}/{option}", length, extra)
            if previous:
                config = apply_overrides(config, [f"init_from.checkpoint={previous}"])
            previous = str(Path(root) / str(i))
            state, losses = train_rung(config, previous)
    seconds = time.perf_counter() - t
    result = score(config, state.params, heldout(config, samples))
    return {"rung": rung, "steps": steps, "seconds": seconds, "train_l1": losses[-1], **result}


def format_row(r: dict) -> str:
    ratio = r["epe"] / r["constant"]
    routing_text = "    -" if np.isnan(r["routing"]) else f"{r['routing']:5.1f}x"
    at_2x = r.get("epe_2x")  # rows recorded before the resolution rung lack it
    at_2x_text = "-" if at_2x is None else f"{at_2x / r['epe']:.2f}"
    return (
        f"{r['rung']:<28} {r['steps']:>5} {r['epe']:>7.2f} {r['constant']:>8.2f} {ratio:>7.2f} "
        f"{r['sgbm']:>6.2f} {routing_text:>8} {at_2x_text:>6} {r['train_l1']:>7.2f} "
        f"{r['seconds']:>6.0f}"
    )


HEADER = (
    f"{'rung':<28} {'steps':>5} {'EPE':>7} {'constant':>8} {'/const':>7} {'SGBM':>6} "
    f"{'routing':>8} {'2x/1x':>6} {'trainL1':>7} {'sec':>6}"
)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rungs", default=",".join(DEFAULT_RUNGS))
    parser.add_argument("--steps", type=int, default=300)
    parser.add_argument("--samples", type=int, default=64, help="held-out pairs per rung")
    parser.add_argument("--set", action="append", default=[], help="extra override, every rung")
    parser.add_argument("--json", default="", help="append each rung's result to this JSONL")
    parser.add_argument(
        "--table", nargs="*", default=None, help="only print the rungs recorded in these JSONL"
    )
    args = parser.parse_args()
    if args.table is not None:
        rows = [json.loads(line) for f in args.table for line in open(f) if line.strip()]
        print(HEADER)
        for row in rows:
            print(format_row(row))
        return
    print(f"devices: {jax.devices()}; {args.steps} steps per rung; extra {args.set}")
    rows = []
    for rung in args.rungs.split(","):
        row = run_rung(rung.strip(), args.steps, args.set, args.samples)
        rows.append(row)
        print(HEADER if len(rows) == 1 else "", flush=True)
        print(format_row(row), flush=True)
        if args.json:
            with open(args.json, "a") as f:
                f.write(json.dumps({**row, "set": args.set}) + "\n")
    print("\n" + HEADER)
    for row in rows:
        print(format_row(row))


if __name__ == "__main__":
    main()
