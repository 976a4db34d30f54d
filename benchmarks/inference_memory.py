"""Compiled memory of native high-resolution inference: the ViT-L forward per device.

    python benchmarks/inference_memory.py                       # the full table (compiles 8 cases)
    python benchmarks/inference_memory.py --resolutions 3840x2160 --dtypes fp16
    python benchmarks/inference_memory.py --attention rows --set model.attention_block_size=512

Nothing runs: each case lowers and compiles the forward that `Predictor` jits
(`nbs_jax.inference.predictor.model_forward`, float32 (1, H, W, 3) images in,
(1, H, W) float32 disparity out) for abstract parameters (`jax.eval_shape`, so
no weights are needed) and reads XLA's `memory_analysis()` of the compiled
program. Peak = arguments (the fp32 parameters, as the predictor holds them,
and both images) + outputs + temporaries.
Sizes that are no multiple of the 14-px patch are padded up to one (3840x2160
runs as 3850x2170), as `Predictor(resize_mode="pad")` pads an input: the
positional grid is resampled to that token grid as at any size.

One fresh subprocess per case, one device, on the platform jax picks
(`JAX_PLATFORMS=cpu` unless set).
"""

from __future__ import annotations

import argparse
import os
import sys
import time

from _common import append_jsonl, emit_row, padded_wh, run_child

GIB = 1024**3
CONFIG = "nbs_vitl_966x546"
RESOLUTIONS = ("966x546", "1932x1330", "2872x1984", "3840x2160")


def child(args: argparse.Namespace) -> None:
    import flax.linen as nn
    import jax
    import jax.numpy as jnp

    from nbs_jax.config import load_config
    from nbs_jax.inference.predictor import model_forward
    from nbs_jax.model import abstract_params

    config = load_config(args.config, args.set)
    p = int(config.model.patch_size)
    w, h = padded_wh(args.resolution, p)
    forward = model_forward(config, dtype=args.dtype, attention=args.attention)
    params = nn.unbox(abstract_params(config))
    image = jax.ShapeDtypeStruct((1, h, w, 3), jnp.float32)
    t0 = time.perf_counter()
    lowered = jax.jit(forward).lower(params, image, image)
    lower_s = time.perf_counter() - t0
    compiled = lowered.compile()
    compile_s = time.perf_counter() - t0 - lower_s
    m = compiled.memory_analysis()
    peak = m.argument_size_in_bytes + m.output_size_in_bytes + m.temp_size_in_bytes
    row = {
        "resolution": args.resolution,
        "padded_to": f"{w}x{h}",
        "tokens": 2 * (h // p) * (w // p),
        "dtype": args.dtype,
        "attention": args.attention or str(config.model.attention),
        "block_size": int(config.model.attention_block_size),
        "backend": jax.devices()[0].platform,
        "args_gib": m.argument_size_in_bytes / GIB,
        "out_gib": m.output_size_in_bytes / GIB,
        "temp_gib": m.temp_size_in_bytes / GIB,
        "peak_gib": peak / GIB,
        "lower_s": lower_s,
        "compile_s": compile_s,
    }
    if args.buffers:
        row["largest_buffers"] = largest_buffers(compiled, args.buffers)
    emit_row(row)


def largest_buffers(compiled, n: int) -> list[str]:
    """The n largest allocations of the compiled HLO's buffer assignment, if XLA
    exposes its text (for finding where memory goes)."""
    import re

    try:
        text = compiled.as_text()
    except Exception:  # noqa: BLE001 - only a diagnostic
        return []
    sizes = []
    for line in text.splitlines():
        found = re.search(r"= ([a-z0-9]+)\[([0-9,]*)\]", line)
        if not found:
            continue
        dims = [int(d) for d in found.group(2).split(",") if d]
        itemsize = {"f32": 4, "f16": 2, "bf16": 2, "s32": 4, "pred": 1, "u32": 4}.get(
            found.group(1), 4
        )
        count = 1
        for d in dims:
            count *= d
        sizes.append((count * itemsize, line.strip()[:160]))
    sizes.sort(reverse=True)
    return [f"{s / GIB:.2f} GiB  {line}" for s, line in sizes[:n]]


def run_case(resolution: str, dtype: str, args: argparse.Namespace) -> dict | None:
    env = dict(os.environ)
    env.setdefault("JAX_PLATFORMS", "cpu")
    cmd = [sys.executable, __file__, "--child", "--config", args.config,
           "--resolution", resolution, "--dtype", dtype]  # fmt: skip
    if args.attention:
        cmd += ["--attention", args.attention]
    if args.buffers:
        cmd += ["--buffers", str(args.buffers)]
    for item in args.set:
        cmd += ["--set", item]
    return run_child(cmd, env, f"{resolution:>10} {dtype:>5}")


HEADER = (
    f"{'WxH':>10} {'padded':>10} {'tokens':>7} {'dtype':>5} {'attention':>12} "
    f"{'peak GiB':>9} {'args':>6} {'out':>6} {'temp':>7} {'compile s':>10}"
)


def print_row(r: dict) -> None:
    attention = f"{r['attention']}/{r['block_size']}"
    print(
        f"{r['resolution']:>10} {r['padded_to']:>10} {r['tokens']:>7} {r['dtype']:>5} "
        f"{attention:>12} {r['peak_gib']:9.2f} {r['args_gib']:6.2f} "
        f"{r['out_gib']:6.2f} {r['temp_gib']:7.2f} {r['lower_s'] + r['compile_s']:10.1f}",
        flush=True,
    )
    for line in r.get("largest_buffers", []):
        print(f"    {line}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", default=CONFIG)
    parser.add_argument("--resolutions", default=",".join(RESOLUTIONS), help="WxH,...")
    parser.add_argument("--dtypes", default="fp32,fp16")
    parser.add_argument("--attention", default="blocked", help="override model.attention")
    parser.add_argument("--set", action="append", default=[], help="config override a.b=value")
    parser.add_argument("--buffers", type=int, default=0, help="also list the N largest buffers")
    parser.add_argument("--json", help="append every row to this JSONL file")
    parser.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--resolution", help=argparse.SUPPRESS)
    parser.add_argument("--dtype", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        child(args)
        return

    print(f"inference memory, batch 1, one device, config {args.config}, "
          f"overrides {args.set or 'none'}")  # fmt: skip
    print(HEADER)
    for resolution in args.resolutions.split(","):
        for dtype in args.dtypes.split(","):
            row = run_case(resolution, dtype, args)
            if row is None:
                continue
            print_row(row)
            append_jsonl(args.json, row)


if __name__ == "__main__":
    main()
