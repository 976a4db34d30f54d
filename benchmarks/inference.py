"""Inference speed and memory: latency / throughput by batch, resolution and dtype,
and the peak memory of blocked against XLA attention as the token count grows.

    python benchmarks/inference.py                    # both parts, a few minutes on 2 CPU cores
    python benchmarks/inference.py --skip-memory --repeats 9
    python benchmarks/inference.py --skip-speed --tokens 2048,4096,8192,16384

Speed: ViT-tiny NBS (configs/nbs_tiny.py, random weights) through `Predictor`,
the path `nbs predict` takes. `forward` is the compiled executable alone on
native-size inputs; `end-to-end` adds host conversion, sizing and its undo.
Each figure is the median of `--repeats` timed calls after one warm-up call.
With jax2onnx and onnxruntime installed (`.[onnx]`), the same weights are
exported to ONNX (fp32, dynamic batch) and onnxruntime's CPU session is timed
at every batch size of the sweep, in the same process (`runtime` ort; its
`forward` is `session.run` on the same float32 inputs; `--skip-onnx`).

Memory: a small all-global model (width 64, 2 heads, 2 layers, so attention
dominates) at joint token counts N = 2 * (H/14) * (W/14). Every (attention, N)
runs in a fresh subprocess, which reports the forward's peak RSS (the kernel's
high-water mark, reset after compiling, less the idle process's RSS), the whole
process's getrusage maxrss, and XLA's own count for the compiled forward
(memory_analysis: temporaries + arguments + outputs). XLA attention holds
(heads, N, N) scores, so its peak grows ~4x per doubling of N; blocked attention
holds (heads, block, block) tiles and grows ~2x, like the activations.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import time

import numpy as np
from _common import reset_peak_rss, status_kib

SPEED_CONFIG = "nbs_tiny"
MEMORY_OVERRIDES = [
    "model.size=test",
    "model.width=64",
    "model.num_heads=2",
    "model.mlp_dim=128",
    "model.depth=2",
    "model.attention_schedule=all_global",
    "model.decoder.layers=(0, 0, 1, 1)",
    "model.decoder.features=16",
    "model.decoder.out_channels=(8, 16, 16, 32)",
    "model.pos_grid=16",
]


def random_params(config):
    """Random weights from the parameter shapes (no jitted init to compile)."""
    import flax.linen as nn
    import jax

    from nbs_jax.model import abstract_params

    rng = np.random.default_rng(0)
    shapes = nn.unbox(abstract_params(config))
    return jax.tree.map(lambda s: (0.02 * rng.standard_normal(s.shape)).astype(np.float32), shapes)


def median_seconds(fn, repeats: int) -> float:
    fn()  # warm-up (and compile)
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


# --------------------------------------------------------------------------- speed


def time_predictor(predictor, left, right, repeats: int) -> tuple[float, float]:
    """Median seconds of the compiled forward alone and of a whole predictor call."""
    x = (left / np.float32(255)).astype(np.float32)
    y = (right / np.float32(255)).astype(np.float32)
    compiled = predictor.compiled(x.shape)
    forward = median_seconds(lambda: compiled(predictor.params, x, y).block_until_ready(), repeats)
    return forward, median_seconds(lambda: predictor(left, right), repeats)


def speed(args: argparse.Namespace) -> None:
    import jax

    from nbs_jax.config import load_config
    from nbs_jax.inference import Predictor
    from nbs_jax.inference.predictor import model_forward

    config = load_config(SPEED_CONFIG)
    params = random_params(config)
    native = tuple(config.resolution)
    big = (2 * native[0], 2 * native[1])
    # (batch, resolution, dtype): a batch sweep, a resolution step and a dtype sweep.
    runs = [(b, native, "fp32") for b in args.batches]
    runs += [(1, big, "fp32")]
    runs += [(1, native, d) for d in args.dtypes if d != "fp32"]
    print(f"\n== speed: {SPEED_CONFIG} (ViT-tiny), {jax.devices()[0].platform}, "
          f"median of {args.repeats} ==")  # fmt: skip
    header = f"{'runtime':>7} {'batch':>5} {'resolution':>10} {'dtype':>5} {'forward ms':>11} "
    header += f"{'ms / pair':>10} {'pairs/s':>8} {'e2e pairs/s':>12}"
    print(header)
    forwards = {d: model_forward(config, dtype=d) for d in {r[2] for r in runs}}
    rng = np.random.default_rng(0)
    for batch, (h, w), dtype in runs:
        predictor = Predictor(
            forwards[dtype], params, resolution=(h, w), patch_size=14, batch_size=batch
        )
        left = rng.integers(0, 256, (batch, h, w, 3), np.uint8)
        right = rng.integers(0, 256, (batch, h, w, 3), np.uint8)
        t_forward, t_e2e = time_predictor(predictor, left, right, args.repeats)
        print(
            f"{'xla':>7} {batch:>5} {f'{h}x{w}':>10} {dtype:>5} {1e3 * t_forward:>11.1f} "
            f"{1e3 * t_forward / batch:>10.1f} {batch / t_forward:>8.2f} {batch / t_e2e:>12.2f}"
        )
    if not args.skip_onnx:
        onnx_rows(config, params, native, args)


def onnx_rows(config, params, native: tuple[int, int], args: argparse.Namespace) -> None:
    """The fp32 batch sweep at the native resolution through onnxruntime (CPU)."""
    import tempfile

    try:
        from nbs_jax.inference import onnx_export

        onnx_export._require_converter()
        import onnxruntime
    except Exception as e:  # any missing piece skips the rows, with the reason
        print(f"{'ort':>7}   skipped: {e}")
        return
    with tempfile.TemporaryDirectory() as tmp:
        start = time.perf_counter()
        path = onnx_export.export_onnx(config, params, f"{tmp}/model.onnx", resolution=native)[0]
        seconds = time.perf_counter() - start
        session = onnx_export.ort_session(path)
    rng = np.random.default_rng(0)
    h, w = native
    for batch in args.batches:
        x, y = rng.uniform(0, 1, (2, batch, h, w, 3)).astype(np.float32)
        feed = {"left": x, "right": y}
        t = median_seconds(lambda feed=feed: session.run(None, feed), args.repeats)
        print(f"{'ort':>7} {batch:>5} {f'{h}x{w}':>10} {'fp32':>5} {1e3 * t:>11.1f} "
              f"{1e3 * t / batch:>10.1f} {batch / t:>8.2f} {'-':>12}")  # fmt: skip
    print(f"(onnxruntime {onnxruntime.__version__}, CPU provider; export took {seconds:.1f} s)")


# --------------------------------------------------------------------------- memory


def resolution_for(tokens: int) -> tuple[int, int]:
    """An image size whose two views give `tokens` joint patch tokens (patch 14)."""
    per_view = tokens // 2
    gh = 2 ** (int(per_view).bit_length() // 2)
    gw = per_view // gh
    return 14 * gh, 14 * gw


def memory_child(attention: str, tokens: int) -> None:
    """Compiles and runs one forward; prints a JSON line. Called in a fresh process.

    getrusage's maxrss covers the whole process (import, compile, forward). For
    the forward's own peak the kernel's high-water mark is reset after compiling
    and read back (VmHWM) after the forward, less the idle RSS before it.
    """
    import jax

    from nbs_jax.config import load_config
    from nbs_jax.inference.predictor import model_forward

    h, w = resolution_for(tokens)
    overrides = [*MEMORY_OVERRIDES, f"resolution=({h}, {w})", f"model.attention={attention}"]
    config = load_config(SPEED_CONFIG, overrides)
    params = jax.device_put(random_params(config))
    x = jax.device_put(np.random.default_rng(0).uniform(0, 1, (1, h, w, 3)).astype(np.float32))
    compiled = jax.jit(model_forward(config)).lower(params, x, x).compile()
    stats = compiled.memory_analysis()
    idle = status_kib("VmRSS")
    reset = reset_peak_rss()
    start = time.perf_counter()
    compiled(params, x, x).block_until_ready()
    seconds = time.perf_counter() - start
    forward_peak = status_kib("VmHWM")
    maxrss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss  # KiB on Linux
    xla = stats.temp_size_in_bytes + stats.argument_size_in_bytes + stats.output_size_in_bytes
    print(json.dumps({
        "forward_mib": (forward_peak - idle) / 1024 if reset else float("nan"),
        "maxrss_mib": maxrss / 1024,
        "xla_mib": xla / 2**20,
        "seconds": seconds,
        "resolution": f"{h}x{w}",
    }))  # fmt: skip


def memory(args: argparse.Namespace) -> None:
    print(f"\n== peak memory, small all-global model, blocked (block "
          f"{args.block_size}) vs xla attention, one fresh process each ==")  # fmt: skip
    print(
        "forward MiB: peak RSS during the forward over the idle process (VmHWM, reset after\n"
        "compiling); maxrss MiB: getrusage's maxrss of the whole process, imports and\n"
        "compilation included; XLA MiB:\n"
        "compiled.memory_analysis() temp + args + outputs. XLA:CPU hands the whole xla\n"
        "attention to one YNNPACK fusion whose (N, N) scores live outside XLA's buffer\n"
        "assignment, so on CPU only RSS shows the N^2 term."
    )
    print(f"{'attention':>9} {'tokens':>7} {'image':>9} {'forward MiB':>12} {'x prev':>7} "
          f"{'maxrss MiB':>11} {'XLA MiB':>8} {'x prev':>7} {'forward s':>10}")  # fmt: skip
    results: dict[str, dict[int, dict]] = {"xla": {}, "blocked": {}}
    for attention in ("xla", "blocked"):
        for tokens in args.tokens:
            if attention == "xla" and tokens > args.xla_max_tokens:
                print(f"{attention:>9} {tokens:>7}   skipped (> --xla-max-tokens)")
                continue
            env = dict(os.environ, NBS_BENCH_BLOCK=str(args.block_size))
            cmd = [sys.executable, __file__, "--child", attention, str(tokens)]
            out = subprocess.run(cmd, capture_output=True, text=True, env=env)
            if out.returncode != 0:
                print(f"{attention:>9} {tokens:>7}   failed: {out.stderr.strip()[-300:]}")
                continue
            r = json.loads(out.stdout.strip().splitlines()[-1])
            rows = results[attention]
            prev = rows[max(rows)] if rows else None
            rss_ratio = f"{r['forward_mib'] / prev['forward_mib']:.2f}" if prev else "-"
            xla_ratio = f"{r['xla_mib'] / prev['xla_mib']:.2f}" if prev else "-"
            rows[tokens] = r
            print(
                f"{attention:>9} {tokens:>7} {r['resolution']:>9} {r['forward_mib']:>12.0f} "
                f"{rss_ratio:>7} {r['maxrss_mib']:>11.0f} {r['xla_mib']:>8.0f} {xla_ratio:>7} "
                f"{r['seconds']:>10.2f}"
            )
    both = sorted(set(results["xla"]) & set(results["blocked"]))
    if both:
        top = both[-1]
        ratio = results["xla"][top]["forward_mib"] / results["blocked"][top]["forward_mib"]
        print(f"at {top} tokens the XLA-attention forward peaks at {ratio:.1f}x blocked's")
    for attention, rows in results.items():
        if len(rows) >= 2:
            lo, hi = min(rows), max(rows)
            growth = rows[hi]["forward_mib"] / rows[lo]["forward_mib"]
            span = hi / lo
            exponent = np.log(growth) / np.log(span)
            print(f"{attention}: tokens x{span:g} -> forward peak x{growth:.1f}, i.e. ~N^"
                  f"{exponent:.2f} (linear: x{span:g}, quadratic: x{span**2:g})")  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--batches", default="1,2,4")
    parser.add_argument("--dtypes", default="fp32,bf16")
    parser.add_argument("--tokens", default="2048,4096,8192,16384")
    parser.add_argument(
        "--xla-max-tokens",
        type=int,
        default=8192,
        help="skip XLA attention above this (its scores need N^2 memory)",
    )
    parser.add_argument("--block-size", type=int, default=512)
    parser.add_argument("--skip-speed", action="store_true")
    parser.add_argument("--skip-memory", action="store_true")
    parser.add_argument("--skip-onnx", action="store_true", help="no onnxruntime rows")
    parser.add_argument("--child", nargs=2, metavar=("ATTENTION", "TOKENS"), help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        MEMORY_OVERRIDES.append(f"model.attention_block_size={os.environ['NBS_BENCH_BLOCK']}")
        memory_child(args.child[0], int(args.child[1]))
        return
    args.batches = [int(b) for b in args.batches.split(",")]
    args.dtypes = args.dtypes.split(",")
    args.tokens = [int(t) for t in args.tokens.split(",")]
    # Memory first: a forked child's maxrss starts at its parent's RSS, so the
    # children are spawned before this process has loaded jax and run models.
    if not args.skip_memory:
        memory(args)
    if not args.skip_speed:
        speed(args)


if __name__ == "__main__":
    main()
