"""What `nbs demo` reaches: held-out EPE of the trained model against its baselines.

    python benchmarks/demo_quality.py [--minutes 15] [--workdir runs/demo_15]

Runs (or resumes, or only re-reads) `nbs demo` in the workdir, then prints its
table and the two ratios the demo issue sets targets for:

- model EPE / constant-baseline EPE (target <= 0.5);
- model EPE / StereoSGBM EPE (stretch target < 1).

`--minutes` sets the step count (the config's plan is sized for 2 CPU cores),
so a loaded machine takes longer but computes the same run. The printed
training time is the wall time of this invocation's training, and samples/s is
the median of the logged intervals.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from nbs_jax import demo
from nbs_jax.errors import NbsError


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--minutes", type=float, default=15.0)
    parser.add_argument("--workdir", default="")
    parser.add_argument("--no-progress", action="store_true")
    args = parser.parse_args()
    workdir = Path(args.workdir or f"runs/demo_{args.minutes:g}")

    try:
        result = demo.run(workdir, args.minutes, progress=not args.no_progress)
    except NbsError as e:
        raise SystemExit(f"demo_quality: {e}") from None
    if not result.finished:
        raise SystemExit("training was interrupted; rerun to resume")
    results = json.loads((workdir / "results.json").read_text())
    run = results["run"]
    print()
    print(result.table)
    for region in demo.REGIONS:
        model = results["model"][region]["epe"]
        constant = results["constant"][region]["epe"]
        sgbm = results["sgbm"][region]["epe"]
        holes = results["sgbm"]["holes_as_errors"][region]["bad2"]
        print(
            f"{region:>3}: model/constant EPE {model / constant:.3f} (target <= 0.5), "
            f"model/SGBM EPE {model / sgbm:.3f} (stretch < 1); SGBM bad@2 with its holes "
            f"counted as errors {holes:.2f}% (EPE inf)"
        )
    print(
        f"budget {run['minutes']:g} min -> {run['steps']} steps x {run['batch_size']} pairs at "
        f"{run['resolution'][0]}x{run['resolution'][1]}; training wall time this run "
        f"{run['train_seconds_this_run']:.0f} s, median {run['samples_per_s']:.1f} samples/s; "
        f"loss {run['first_loss']:.3f} -> {run['last_loss']:.3f}"
    )


if __name__ == "__main__":
    main()
