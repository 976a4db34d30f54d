"""Finished demo runs side by side: held-out set, harder set, resolution and
confidence. What `nbs demo` writes into results.json, as tables.

    python benchmarks/demo_probes.py base=runs/base rope=runs/rope [--json out.json]

Each argument is NAME=WORKDIR of a finished `nbs demo` (or `nbs train
--config demo_cpu`) run; runs saved before `demo.probe_pairs` existed get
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


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+", help="NAME=WORKDIR")
    parser.add_argument("--json", help="also write every run's blocks here")
    args = parser.parse_args()

    from nbs_jax import demo

    print(f"CPU: {cpu_model()}; load average {os.getloadavg()[0]:.2f} at the start")
    blocks = {}
    for item in args.runs:
        name, _, path = item.rpartition("=")
        workdir = Path(path).resolve()
        config = run_config(workdir)
        held_out, _ = demo.evaluate_rows(config, workdir, progress=False)
        blocks[name] = {"held_out": held_out, **demo.probe(config, workdir, progress=False)}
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
    if args.json:
        Path(args.json).write_text(json.dumps(blocks, indent=2))


if __name__ == "__main__":
    main()
