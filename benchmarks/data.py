"""Input pipeline throughput: samples/s of the synthetic and a packed ArrayRecord
source, alone and through the full training pipeline (decode, full
augmentation, crop to the training resolution, batching) with 0 and 2 grain
workers.

    python benchmarks/data.py                     # 966x546 crops, as in the paper
    python benchmarks/data.py --res 154x280 --packed-res 180x320

The packed set is written to a temporary directory from synthetic pairs at
`--packed-res` (default 720x1280, FSD's size) with `nbs_jax.data.packed.pack`.
Each figure is the median over `--runs` timing windows of `--batches` batches,
after one warm-up batch (which includes starting the workers). In-process
figures also come per CPU-second of the process, which a busy machine distorts
less than wall-clock time.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time

import numpy as np

from nbs_jax.config import base_config, parse_resolution
from nbs_jax.data import pipeline
from nbs_jax.data.packed import PackedSource, pack
from nbs_jax.data.synthetic import SyntheticStereo


def _timed(fn, count: int, runs: int) -> tuple[float, float]:
    """Median samples/s over `runs` calls of `fn` (each yields `count` samples), by
    wall clock and by this process's CPU time (less sensitive to a busy machine;
    worker processes' CPU time is not included)."""
    wall, cpu = [], []
    for _ in range(runs):
        w0, c0 = time.perf_counter(), time.process_time()
        fn()
        wall.append(count / (time.perf_counter() - w0))
        cpu.append(count / max(time.process_time() - c0, 1e-9))
    return float(np.median(wall)), float(np.median(cpu))


def source_rate(source, runs: int, n: int) -> tuple[float, float]:
    source[0]  # warm-up (builds the synthetic texture bank)
    counter = iter(range(10**9))

    def read():
        for _ in range(n):
            source[next(counter) % len(source)]

    return _timed(read, n, runs)


def pipeline_rate(spec: str, res, workers: int, batch: int, batches: int, runs: int):
    c = base_config()
    c.resolution = res
    c.train.batch_size = batch
    c.data.train = ((spec, 1.0),)
    c.data.workers = workers
    c.data.prefetch = 2
    it = pipeline.build_train_iterator(c)
    try:
        next(it)  # warm-up: worker start-up, first decode
        return _timed(lambda: [next(it) for _ in range(batches)], batch * batches, runs)
    finally:
        it.close()


def _line(name: str, rates: tuple[float, float], workers: int = 0) -> str:
    wall, cpu = rates
    cpu_text = f"  ({cpu:7.2f} per CPU-second of this process)" if workers == 0 else ""
    return f"  {name:52s} {wall:8.2f} samples/s{cpu_text}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--res", default="546x966", help="training crop, HxW (default 546x966)")
    parser.add_argument("--packed-res", default="720x1280", help="packed pairs' size, HxW")
    parser.add_argument("--packed-samples", type=int, default=16)
    parser.add_argument("--image-format", default="png", choices=("png", "jpeg"))
    parser.add_argument("--workers", default="0,2", help="comma-separated worker counts")
    parser.add_argument("--batch", type=int, default=4)
    parser.add_argument("--batches", type=int, default=4, help="batches per timing window")
    parser.add_argument("--runs", type=int, default=3, help="timing windows (median reported)")
    args = parser.parse_args()
    res = parse_resolution(args.res)
    packed_hw = parse_resolution(args.packed_res)
    workers = [int(w) for w in args.workers.split(",")]

    synthetic_spec = f"synthetic:100000@seed=0,h={res[0]},w={res[1]}"
    print(
        f"training crop {res[1]}x{res[0]} (WxH), batch {args.batch}, "
        f"median of {args.runs} windows, {os.cpu_count()} CPUs, "
        f"load average {os.getloadavg()[0]:.1f}"
    )
    n = max(2, args.batches * args.batch // 2)
    synthetic = SyntheticStereo.from_spec(synthetic_spec.split(":", 1)[1])
    print(
        _line(f"synthetic source alone ({res[1]}x{res[0]})", source_rate(synthetic, args.runs, n))
    )

    with tempfile.TemporaryDirectory() as tmp:
        raw = SyntheticStereo(args.packed_samples, seed=1, height=packed_hw[0], width=packed_hw[1])
        start = time.perf_counter()
        pack(raw, tmp, image_format=args.image_format, spec="benchmark")
        print(
            f"  (packed {args.packed_samples} synthetic pairs at {packed_hw[1]}x{packed_hw[0]}, "
            f"{args.image_format}, in {time.perf_counter() - start:.1f} s)"
        )
        rates = source_rate(PackedSource(tmp), args.runs, min(n, args.packed_samples))
        print(_line(f"packed source alone ({packed_hw[1]}x{packed_hw[0]} decode)", rates))
        for spec, name in ((synthetic_spec, "synthetic"), (f"packed:{tmp}", "packed")):
            for w in workers:
                rates = pipeline_rate(spec, res, w, args.batch, args.batches, args.runs)
                print(_line(f"pipeline: {name} + full augmentation, {w} workers", rates, w))


if __name__ == "__main__":
    main()
