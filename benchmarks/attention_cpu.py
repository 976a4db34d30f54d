"""CPU attention implementations on NBS-L's shapes at 966x546, fp32.

    python benchmarks/attention_cpu.py
    python benchmarks/attention_cpu.py --candidates fused_cpu,rows --repeats 5

NBS-L at 966x546 has 2696 tokens per image (1 + registers + 69 x 39 patches),
16 heads of head_dim 64: a local layer attends within each image (B = 2
images, N = 2696), a global one over both (B = 1, N = 5392). Each
implementation is timed jitted on random inputs: after a warm-up call of
each, --repeats rounds call every (implementation, shape) once in turn, and
the table has the median of each one's calls (round-robin, so that a burst of
load elsewhere on a shared machine falls on all of them, not on one).
Attention FLOPs are the two matmuls, 4 B H Nq Nk D (the softmax is not
counted). "x matmul" divides the achieved FLOP/s by that of
benchmarks/_common.matmul_reference, the (5392, 1024) @ (1024, 4096) product
the model-cost breakdown uses; "x dot2048" by a plain (2048, 2048) @ (2048,
2048) jnp.dot. Both references are timed in this process, in the same rounds
as the attention calls (median of their calls too), which cancels most of
the noise of a shared machine. "max abs diff" is against "xla" on the same
inputs.

"fused_cpu" is the compiled kernel (nbs_jax/kernels), built on first use if
it is not in the cache yet (a few seconds, before anything is timed), with
the widest instruction set this CPU runs, or $NBS_KERNELS_ISA's (the header
says which); without a compiler it is "rows", and the table says so.
The header also says what "auto" runs on each shape here, by the calibration
(nbs_jax.kernels.calibration: measured once per CPU and kernel build, then
cached; timed before the table's rounds too). The glibc malloc tuning
(nbs_jax/_malloc.py) is applied before jax is imported, as `nbs` does.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time

from _common import cpu_model, matmul_reference

from nbs_jax._malloc import applied, tune_malloc

# (batch, tokens) of the local and global attention of NBS-L at 966x546.
SHAPES = {"local": (2, 2696), "global": (1, 5392)}
HEADS, HEAD_DIM = 16, 64


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--candidates", default="xla,rows,rows@512,fused_cpu")
    p.add_argument("--shapes", default="local,global")
    p.add_argument("--repeats", type=int, default=3)
    args = p.parse_args()

    tune_malloc()  # before jax is imported
    import jax
    import jax.numpy as jnp
    import numpy as np

    from nbs_jax import kernels
    from nbs_jax.kernels import calibration
    from nbs_jax.ops.attention import get_attention, xla_attention

    kernel = kernels.available()  # builds it on first use, before any timing
    print(f"CPU: {cpu_model()} ({os.cpu_count()} cores); load average {os.getloadavg()}")
    print(
        f"jax {jax.__version__}, malloc tuned: {applied()}; fused_cpu kernel: "
        + (
            f"{kernels.isa()} of {','.join(kernels.isas())} ({kernels.library()})"
            if kernel
            else f"not available, runs 'rows' ({kernels.unavailable_reason()})"
        ),
        flush=True,
    )
    chosen = {
        kind: calibration.choose((b, n, HEADS, HEAD_DIM), (b, n, HEADS, HEAD_DIM))
        for kind, (b, n) in SHAPES.items()
    }
    print(f"auto runs {chosen} (ranking {calibration.ranking()})", flush=True)
    cases = []
    for kind in args.shapes.split(","):
        batch, n = SHAPES[kind]
        keys = jax.random.split(jax.random.key(0), 3)
        qkv = tuple(jax.random.normal(key, (batch, n, HEADS, HEAD_DIM)) for key in keys)
        reference = np.asarray(jax.jit(xla_attention)(*qkv))
        for spec in args.candidates.split(","):
            name, _, block = spec.partition("@")
            fn = jax.jit(get_attention(name, int(block) if block else 256))
            diff = float(jnp.abs(fn(*qkv) - reference).max())  # compiles and warms up
            label = spec if name != "fused_cpu" or kernel else f"{spec} (= rows)"
            row = {"implementation": label, "shape": kind, "times": [], "max_abs_diff": diff}
            row["flops"] = 4 * batch * HEADS * n * n * HEAD_DIM
            cases.append((fn, qkv, row))
        del reference
    # The references, timed in the same rounds.
    mm_fn, mm_operands, mm_flops = matmul_reference("float32")
    square = jax.random.normal(jax.random.key(3), (2048, 2048), jnp.float32)
    references = [
        (mm_fn, mm_operands, {"flops": mm_flops}),
        (jax.jit(jnp.dot), (square, square), {"flops": 2 * 2048**3}),
    ]
    for fn, operands, row in references:
        row["times"] = []
        jax.block_until_ready(fn(*operands))
    for _ in range(args.repeats):
        for fn, operands, row in references + cases:
            t = time.perf_counter()
            jax.block_until_ready(fn(*operands))
            row["times"].append(time.perf_counter() - t)
    mm, dot = (r["flops"] / statistics.median(r["times"]) for _, _, r in references)
    rows = [row for _, _, row in cases]
    for row in rows:
        row["s"] = statistics.median(row["times"])
    print(
        f"\nfp32 matmul {mm / 1e9:.1f} GFLOP/s (5392x1024 @ 1024x4096), "
        f"dot2048 {dot / 1e9:.1f} GFLOP/s; load average {os.getloadavg()}\n"
    )
    print("| attention | shape | ms / call | GFLOP/s | x matmul | x dot2048 | max abs diff |")
    print("|---|---|---:|---:|---:|---:|---:|")
    for r in rows:
        achieved = r["flops"] / r["s"]
        r["x_matmul"], r["x_dot2048"] = achieved / mm, achieved / dot
        print(
            f"| {r['implementation']} | {r['shape']} | {r['s'] * 1e3:.1f} | {achieved / 1e9:.1f} "
            f"| {r['x_matmul']:.2f} | {r['x_dot2048']:.2f} | {r['max_abs_diff']:.1e} |"
        )
    print(json.dumps({"matmul_flops_per_s": mm, "dot2048_flops_per_s": dot, "rows": rows}))


if __name__ == "__main__":
    main()
