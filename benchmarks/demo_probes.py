"""Finished demo runs side by side: held-out set, harder set, resolution and
confidence. What `nbs demo` writes into results.json, as tables.

    python benchmarks/demo_probes.py base=runs/base rope=runs/rope [--json out.json]

Each argument is NAME=WORKDIR of a finished `nbs demo` (or `nbs train
--config demo_cpu`) run. A run whose results.json holds `nbs demo`'s probes
is tabulated from it (`--recompute` probes it again: the same figures);
others are probed here, those saved before `demo.probe_pairs` existed with
the demo config's probe settings. Per run (`nbs_jax.demo.probe`):

1. the demo's 64 held-out pairs (seed 1000003) and the harder held-out set
   (seed 2000003, `nbs_jax.data.synthetic.HARD_SPEC_KEYS`): EPE and bad@2 of
   the model, the constant predictor and StereoSGBM;
2. the held-out scenes at 1x, 1.5x and 2x the training size (disparity
   range scaled), run at their own size (`input`) and at the native one,
   and ratio = (EPE at 2x / 2) / EPE at 1x;
3. sparsification AUC (per-image mean, 20 steps) of the learned confidence,
   the left-right check, their product and the oracle, as multiples of a
   random ranking's, on the held-out pairs, the same layouts as random-dot
   stereograms, and the harder set.
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

from _common import cpu_model


def run_config(workdir: Path):
    """The run's saved config, with the demo config's probe settings where it
    predates them."""
    from nbs_jax.config import ConfigDict, load_config, load_config_json

    saved = load_config_json(workdir / "config.json").to_dict()
    defaults = load_config("demo_cpu").demo.to_dict()
    saved["demo"] = {**defaults, **saved.get("demo", {})}
    return ConfigDict(saved)


def also(workdir: Path, spec: str) -> dict:
    """{mode: score} of a checkpoint on a synthetic spec, in both modes."""
    from nbs_jax.data.synthetic import SyntheticStereo
    from nbs_jax.eval.probes import MODES, score
    from nbs_jax.inference import Predictor

    source = SyntheticStereo.from_spec(spec)
    out = {}
    for mode in MODES:
        predictor = Predictor.from_checkpoint(
            workdir, resolution="input" if mode == "input" else None
        )
        out[mode] = score(source, lambda s, p=predictor: p(s["left"], s["right"]).disparity)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+", help="NAME=WORKDIR")
    parser.add_argument("--json", help="also write every run's blocks here")
    parser.add_argument(
        "--recompute",
        action="store_true",
        help="probe every run again, also those whose results.json holds nbs demo's probes",
    )
    parser.add_argument(
        "--also",
        action="append",
        default=[],
        help="NAME=SPEC: a synthetic set of any size, scored with resolution='input' and "
        "the native one (e.g. the 185x125 pairs: '32@seed=1000003,h=125,w=185,"
        "min_disp=1.8,max_disp=15')",
    )
    args = parser.parse_args()

    from nbs_jax import demo

    print(f"CPU: {cpu_model()}; load average {os.getloadavg()[0]:.2f} at the start")
    blocks = {}
    for item in args.runs:
        name, _, path = item.rpartition("=")
        workdir = Path(path).resolve()
        config = run_config(workdir)
        saved = workdir / "results.json"
        results = json.loads(saved.read_text()) if saved.is_file() else {}
        if "resolution" in results and not args.recompute:  # nbs demo's own probes
            held_out = {row: results[row] for row in demo.ROWS}
            probes = {key: results[key] for key in ("hard", "resolution", "confidence")}
        else:
            held_out, _ = demo.evaluate_rows(config, workdir, progress=False)
            probes = demo.probe(config, workdir, progress=False)
        blocks[name] = {"held_out": held_out, **probes}
        steps = json.loads((workdir / "config.json").read_text())["train"]["steps"]
        print(f"{name}: {workdir}, {steps} steps; load average {os.getloadavg()[0]:.2f}")

    print("\n1. EPE px / bad@2 % (all pixels, per-image mean)")
    print(f"{'run':<16}{'row':<10}{'held-out':>16}{'hard':>16}")
    for name, b in blocks.items():
        for row in ("model", "constant", "sgbm"):
            cells = "".join(
                f"{b[s][row]['all']['epe']:>8.3f}{b[s][row]['all']['bad2']:>8.2f}"
                for s in ("held_out", "hard")
            )
            print(f"{name:<16}{row:<10}{cells}")

    print("\n" + demo.format_probes(blocks))
    if args.also:
        print("\nEPE px / bad@2 % (all pixels) on other sets, run at their own size and native")
        for item in args.also:
            set_name, _, spec = item.partition("=")
            for name, path in (r.rpartition("=")[::2] for r in args.runs):
                row = also(Path(path), spec)
                blocks[name].setdefault("also", {})[set_name] = {"data": spec, **row}
                cells = "".join(
                    f"{row[m]['all']['epe']:>8.3f}{row[m]['all']['bad2']:>8.2f}" for m in row
                )
                print(f"{name:<16}{set_name:<16}{'input, native':>16}{cells}")
    if args.json:
        Path(args.json).write_text(json.dumps(blocks, indent=2))


if __name__ == "__main__":
    main()
