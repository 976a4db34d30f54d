"""Train-step cost on this CPU: step time, samples/s and MFU; peak memory of remat.

    python benchmarks/train_step.py [--repeats 2] [--skip-memory]
    python benchmarks/train_step.py --attention xla,rows,auto --small-only --skip-memory
    python benchmarks/train_step.py --memory-options --repeats 5   # cost of the memory options

Each case runs the real jitted train step of `nbs_jax.train.step` (loss,
Muon-AdamW, clipping, donation) on one CPU device with a random batch:

- step time: median over `--repeats` steps after a warm-up step;
- MFU = model FLOPs of one step (XLA's cost analysis of the same step lowered
  unrolled, with plain attention and no remat: `model_flops`) / step time /
  FLOP/s of a same-dtype (fp32) matmul measured in the same process (the
  better of a measurement before and after the steps);
- the small config runs at its native 966x546; the base config at 490x280
  (half size, our reduction to keep the runtime to minutes).

Memory: one train step of the small config at the paper's high-resolution
token count (1932x1330: 2 x 13110 patch tokens, blocked attention), with and
without `model.remat`, from the compiled step's `memory_analysis()`
(arguments + outputs + temporaries - donated aliases). Nothing is run, so it
costs two compilations. On XLA:CPU the two come out alike: its pipeline
removes the optimization barriers that `jax.checkpoint` places before CSE
merges the recomputation back into the forward pass, so per-block remat of an
unrolled layer stack saves nothing here (a `lax.scan` over layers keeps it);
on GPU/TPU the barriers hold. The figure is still the real CPU peak.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time

os.environ.setdefault("XLA_FLAGS", "--xla_force_host_platform_device_count=1")
os.environ.setdefault("JAX_PLATFORMS", "cpu")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from _common import matmul_flops_per_s  # noqa: E402

from nbs_jax.config import load_config  # noqa: E402
from nbs_jax.model import (
    abstract_params,
    build_model,  # noqa: E402
)
from nbs_jax.optim import build_optimizer  # noqa: E402
from nbs_jax.train import mesh as mesh_lib  # noqa: E402
from nbs_jax.train import partitioning  # noqa: E402
from nbs_jax.train.loop import tokens_per_pair  # noqa: E402
from nbs_jax.train.state import TrainState, state_shardings  # noqa: E402
from nbs_jax.train.step import make_train_step  # noqa: E402

GB = 1024**3


class Case:
    """A config's train step on the first `devices` devices (default mesh: FSDP
    over all of them), with random parameters and batch."""

    def __init__(self, name: str, overrides: list[str], devices: int = 1):
        mesh = ["mesh.data=1", f"mesh.fsdp={devices}"]
        self.config = load_config(name, ["train.microbatches=1", *mesh, *overrides])
        c = self.config
        self.mesh = mesh_lib.make_mesh(c.mesh, jax.devices()[:devices])
        self.rules = partitioning.logical_rules(c.mesh, self.mesh)
        self.model = build_model(c)
        self.tx, self.schedules = build_optimizer(c, abstract_params(c, self.model))
        self.abstract, self.shardings = state_shardings(
            self.model, c, self.tx, self.mesh, self.rules
        )
        self.step = make_train_step(
            self.model, c, self.tx, self.schedules, self.mesh, self.rules, self.shardings
        )
        b, (h, w) = c.train.batch_size, c.resolution
        self.batch_spec = {
            "left": jax.ShapeDtypeStruct((b, h, w, 3), jnp.uint8),
            "right": jax.ShapeDtypeStruct((b, h, w, 3), jnp.uint8),
            "disparity": jax.ShapeDtypeStruct((b, h, w), jnp.float32),
            "valid": jax.ShapeDtypeStruct((b, h, w), jnp.bool_),
        }

    def lower(self):
        with jax.set_mesh(self.mesh):
            return self.step.jitted.lower(self.abstract, self.batch_spec)

    def compile(self):
        lowered = self.lower()
        with jax.set_mesh(self.mesh):
            return lowered.compile()

    def random_state(self, seed: int = 0) -> TrainState:
        # Random weights from numpy: timing does not need the real initialisers,
        # and this skips compiling them.
        rng = np.random.default_rng(seed)

        def leaf(s):
            if jnp.issubdtype(s.dtype, jnp.floating):
                return (0.02 * rng.standard_normal(s.shape)).astype(s.dtype)
            return np.zeros(s.shape, s.dtype)

        state = jax.tree.map(leaf, self.abstract)
        return jax.device_put(state, self.shardings)

    def random_batch(self, seed: int = 0) -> dict[str, np.ndarray]:
        rng = np.random.default_rng(seed)
        s = self.batch_spec
        return {
            "left": rng.integers(0, 256, s["left"].shape, dtype=np.uint8),
            "right": rng.integers(0, 256, s["right"].shape, dtype=np.uint8),
            "disparity": rng.uniform(1, 64, s["disparity"].shape).astype(np.float32),
            "valid": rng.uniform(size=s["valid"].shape) > 0.1,
        }


def model_flops(name: str, overrides: list[str]) -> float:
    """FLOPs of one train step without recomputation: XLA's cost analysis of the
    same step lowered with unrolled layers, plain attention and no remat. The
    cost analysis counts a loop body once, so scanned layers or blocked
    attention would be undercounted (a scanned ViT-S step: 0.099 TFLOP
    against 0.332), and remat's recomputation is not model work."""
    plain = ["model.scan_layers=false", "model.attention=xla", "model.remat=false"]
    analysis = Case(name, [*overrides, *plain]).lower().cost_analysis()
    return float((analysis[0] if isinstance(analysis, (list, tuple)) else analysis)["flops"])


def time_case(label: str, name: str, overrides: list[str], repeats: int) -> dict:
    case = Case(name, overrides)
    t0 = time.perf_counter()
    compiled = case.compile()
    compile_s = time.perf_counter() - t0
    flops = model_flops(name, overrides)
    mm_before = matmul_flops_per_s(width=768)
    state = case.random_state()
    batch = jax.device_put(case.random_batch(), partitioning.batch_sharding(case.mesh, case.rules))
    state, metrics = compiled(state, batch)  # warm-up
    jax.block_until_ready(metrics)
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        state, metrics = compiled(state, batch)
        jax.block_until_ready((state, metrics))
        times.append(time.perf_counter() - t)
    mm_after = matmul_flops_per_s(width=768)
    step_s = statistics.median(times)
    mm = max(mm_before, mm_after)
    c = case.config
    pairs = c.train.batch_size
    row = {
        "case": label,
        "config": name,
        "resolution": list(c.resolution),
        "batch": pairs,
        "compile_s": compile_s,
        "step_s": step_s,
        "samples_per_s": pairs / step_s,
        "tokens_per_s": pairs * tokens_per_pair(c) / step_s,
        "step_tflops": flops / 1e12,
        "achieved_gflops_per_s": flops / step_s / 1e9,
        "matmul_gflops_per_s": mm / 1e9,
        "mfu": flops / step_s / mm,
        "loss_finite": bool(np.isfinite(float(metrics["loss"]))),
    }
    print(
        f"{label:<28} {row['resolution'][1]}x{row['resolution'][0]} batch {pairs}: "
        f"step {step_s:7.2f} s  {row['samples_per_s']:6.3f} samples/s  "
        f"{row['tokens_per_s']:8.0f} tokens/s  {row['step_tflops']:.3f} TFLOP/step  "
        f"MFU {row['mfu']:.2f} (matmul {mm / 1e9:.1f} GFLOP/s)  [compile {compile_s:.0f} s]",
        flush=True,
    )
    return row


def memory_case(remat: bool) -> dict:
    overrides = [
        "resolution=(1330,1932)",
        "model.pos_grid=296",
        "model.attention=blocked",
        f"model.remat={remat}",
        "train.batch_size=1",
    ]
    case = Case("nbs_small", overrides)
    m = case.compile().memory_analysis()
    peak = m.argument_size_in_bytes + m.output_size_in_bytes + m.temp_size_in_bytes
    peak -= m.alias_size_in_bytes
    row = {
        "remat": remat,
        "tokens_per_view": tokens_per_pair(case.config) // 2,
        "arguments_gb": m.argument_size_in_bytes / GB,
        "temporaries_gb": m.temp_size_in_bytes / GB,
        "peak_gb": peak / GB,
    }
    print(
        f"small 1932x1330 remat={str(remat):<5}: peak {row['peak_gb']:.2f} GiB "
        f"(temporaries {row['temporaries_gb']:.2f} GiB, state {row['arguments_gb']:.2f} GiB, "
        f"{row['tokens_per_view']} tokens per view)",
        flush=True,
    )
    return row


# The high-resolution stage's memory settings (configs/stage2_highres_*: blocked
# attention, remat, scanned layers) at a size that runs in minutes here.
MEMORY_BASE = [
    "train.batch_size=1",
    "resolution=(280,490)",
    "model.attention=blocked",
    "model.remat=true",
    "model.scan_layers=true",
]
MEMORY_OPTIONS = {
    "neither": [],
    "attention_remat_queries": ["model.attention_remat_queries=true"],
    "decoder.remat": ["model.decoder.remat=true"],
    "both": ["model.attention_remat_queries=true", "model.decoder.remat=true"],
}


def memory_options_cost(repeats: int) -> list[dict]:
    """Step time of the two train-memory options (default off), one process,
    ViT-S at 490x280 (700 tokens a view, so blocked attention runs 3 query
    blocks): what their recomputation costs where memory is no issue."""
    rows = []
    # "neither" again at the end: how far the machine drifted during the run.
    cases = [*MEMORY_OPTIONS.items(), ("neither, again", [])]
    for label, extra in cases:
        rows.append(time_case(label, "nbs_small", [*MEMORY_BASE, *extra], repeats))
    base = rows[0]["step_s"]
    for r in rows:
        r["step_vs_neither"] = r["step_s"] / base
        print(f"{r['case']:<28} step {r['step_s']:6.2f} s = {r['step_vs_neither']:.3f} x neither")
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--skip-memory", action="store_true")
    parser.add_argument(
        "--memory-options",
        action="store_true",
        help="only the step-time cost of model.attention_remat_queries and model.decoder.remat",
    )
    parser.add_argument(
        "--attention",
        default="auto",
        help="comma-separated attentions of the small case, e.g. xla,auto (the kernel's "
        "fused backward against XLA's)",
    )
    parser.add_argument("--small-only", action="store_true", help="only the small case")
    args = parser.parse_args()
    print(f"jax {jax.__version__} on {jax.devices()[0].device_kind}, {os.cpu_count()} CPUs")
    print(f"load average {os.getloadavg()}")
    if args.memory_options:
        print(json.dumps({"memory_options": memory_options_cost(args.repeats)}))
        return
    rows = [
        time_case(f"small (ViT-S) native, {attention}", "nbs_small",
                  ["train.batch_size=1", f"model.attention={attention}"], args.repeats)
        for attention in args.attention.split(",")
    ]  # fmt: skip
    if not args.small_only:
        half = ["train.batch_size=1", "resolution=(280,490)"]
        rows.append(time_case("base (ViT-B) half-size", "nbs_base", half, args.repeats))
    memory = [] if args.skip_memory else [memory_case(True), memory_case(False)]
    if len(memory) == 2:
        print(
            f"remat cuts the step's peak memory {memory[1]['peak_gb'] / memory[0]['peak_gb']:.1f}x"
        )
    print(json.dumps({"rows": rows, "memory": memory}))


if __name__ == "__main__":
    main()
