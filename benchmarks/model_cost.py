"""Model cost: parameters, FLOPs, CPU forward time, matmul efficiency, peak memory.

    python benchmarks/model_cost.py                       # S, B, L at 966x546 and 483x280
    python benchmarks/model_cost.py --sizes B --repeats 5
    python benchmarks/model_cost.py --memory-only         # ViT-L blocked fp32 peak RSS

Each (size, resolution) runs in a fresh subprocess, so that its peak RSS is its
own. Efficiency is achieved forward FLOP/s (XLA's count) over the FLOP/s of a
same-dtype matmul measured in the same process, before and after the forward,
which cancels most of the noise of a shared machine.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time

from _common import matmul_flops_per_s, reset_peak_rss, status_kib

SIZES = {"S": "nbs_small", "B": "nbs_base", "L": "nbs_vitl_966x546"}


def child(args: argparse.Namespace) -> None:
    import flax.linen as nn
    import jax

    from nbs_jax.config import load_config
    from nbs_jax.cost import forward_cost
    from nbs_jax.model import build_model, dummy_inputs

    h, w = (int(v) for v in args.resolution.split("x"))
    overrides = [f"resolution=({h}, {w})", f"model.attention={args.attention}"]
    config = load_config(SIZES[args.size], overrides)
    cost = forward_cost(config)
    model = build_model(config)
    # Init inside jit: the weights are born on the device, with no host copy.
    init = jax.jit(lambda r: nn.unbox(model.init(r, *dummy_inputs(config))["params"]))
    params = init(jax.random.key(0))
    left = jax.random.uniform(jax.random.key(1), (1, h, w, 3))
    right = jax.random.uniform(jax.random.key(2), (1, h, w, 3))
    forward = jax.jit(lambda p, a, b: model.apply({"params": p}, a, b))

    t = time.perf_counter()
    forward(params, left, right).block_until_ready()
    compile_s = time.perf_counter() - t
    # The forward's own peak: weights and inputs resident, compilation excluded.
    reset_peak_rss()
    forward(params, left, right).block_until_ready()
    forward_peak_gb = status_kib("VmHWM") / 2**20
    mm_before = matmul_flops_per_s("float32")
    times = []
    for _ in range(args.repeats):
        t = time.perf_counter()
        forward(params, left, right).block_until_ready()
        times.append(time.perf_counter() - t)
    mm_after = matmul_flops_per_s("float32")
    times.sort()
    median = times[len(times) // 2]
    mm = (mm_before + mm_after) / 2
    achieved = cost.flops_forward / median
    print(
        json.dumps(
            {
                "size": args.size,
                "resolution": [h, w],
                "attention": args.attention,
                "params": cost.params,
                "tokens_per_image": cost.tokens_per_image,
                "flops_forward": cost.flops_forward,
                "matmul_flops_outside_attention": cost.matmul_flops_outside_attention,
                "attention_flops": cost.attention_flops,
                "first_call_s": compile_s,
                "forward_s": times,
                "forward_median_s": median,
                "achieved_flops_per_s": achieved,
                "matmul_flops_per_s": mm,
                "efficiency": achieved / mm,
                "forward_peak_rss_gb": forward_peak_gb,
                "peak_rss_gb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20,
            }
        )
    )


def run_child(size: str, resolution: str, attention: str, repeats: int) -> dict:
    cmd = [
        sys.executable,
        __file__,
        "--child",
        "--size",
        size,
        "--resolution",
        resolution,
        "--attention",
        attention,
        "--repeats",
        str(repeats),
    ]
    out = subprocess.run(cmd, capture_output=True, text=True, env=os.environ.copy())
    if out.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed:\n{out.stderr[-3000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sizes", default="S,B,L")
    p.add_argument("--resolutions", default="546x966,280x490")
    p.add_argument("--attention", default="xla")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--memory-only", action="store_true")
    p.add_argument("--child", action="store_true")
    p.add_argument("--size")
    p.add_argument("--resolution")
    args = p.parse_args()
    if args.child:
        return child(args)

    rows = []
    if not args.memory_only:
        for size in args.sizes.split(","):
            for res in args.resolutions.split(","):
                rows.append(run_child(size, res, args.attention, args.repeats))
                r = rows[-1]
                print(
                    f"{r['size']} {res:>9s} {r['attention']:7s} params {r['params'] / 1e6:7.1f} M  "
                    f"XLA {r['flops_forward'] / 1e12:6.3f} TFLOP  "
                    f"(matmuls outside attn {r['matmul_flops_outside_attention'] / 1e12:.3f}, "
                    f"attn {r['attention_flops'] / 1e12:.3f})  "
                    f"forward {r['forward_median_s']:7.2f} s  "
                    f"{r['achieved_flops_per_s'] / 1e9:6.1f} GFLOP/s = "
                    f"{r['efficiency']:.2f} x matmul "
                    f"({r['matmul_flops_per_s'] / 1e9:.1f} GFLOP/s)  "
                    f"forward peak RSS {r['forward_peak_rss_gb']:.2f} GB",
                    flush=True,
                )
    mem = run_child("L", "546x966", "blocked", 1)
    print(
        f"memory: ViT-L fp32 966x546 blocked attention: forward peak RSS "
        f"{mem['forward_peak_rss_gb']:.2f} GB "
        f"(process peak incl. compile {mem['peak_rss_gb']:.2f} GB) "
        f"(target <= 2.5 GB; weights {mem['params'] * 4 / 2**30:.2f} GB), "
        f"forward {mem['forward_median_s']:.1f} s, efficiency {mem['efficiency']:.2f}",
        flush=True,
    )
    print(json.dumps({"rows": rows, "memory": mem}))


if __name__ == "__main__":
    main()
