"""Model cost: parameters, FLOPs, CPU forward time, matmul efficiency, peak memory.

    python benchmarks/model_cost.py                       # S, B, L at 966x546 and 483x280
    python benchmarks/model_cost.py --sizes B --repeats 5
    python benchmarks/model_cost.py --breakdown           # NBS-L 966x546, part by part
    python benchmarks/model_cost.py --malloc              # full forward with and without
                                                          # the allocator tuning
    python benchmarks/model_cost.py --memory-only         # ViT-L fp32 966x546: XLA's buffers
                                                          # and the forward's own peak RSS

Each (size, resolution) runs in a fresh subprocess, so that its peak RSS is its
own. Efficiency is achieved forward FLOP/s (XLA's count) over the FLOP/s of a
same-dtype matmul measured in the same process, before and after the forward,
which cancels most of the noise of a shared machine.

`--breakdown` times each part of the forward as its own jitted function on the
shapes the forward gives it: the model's own modules (harvested from one
abstract forward pass with `flax.linen.intercept_methods`) with its own
parameters, on random inputs. "projections + MLP" is a whole transformer block
with its attention core replaced by q + k + v; the attention cores are timed
alone. The DPT parts are composed from the decoder's own submodules, and the
composition is checked against the decoder's output. "rest" is the measured
forward minus the parts: norms, concatenations, the view embedding, slicing.
It also times every attention implementation on the local and global shapes,
which is the measurement behind the CPU default ("auto").

Every process applies the glibc malloc tuning (nbs_jax/_malloc.py) before it
imports jax, as `nbs` does; NBS_MALLOC_TUNING=0 turns it off.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from _common import cpu_model, matmul_flops_per_s, reset_peak_rss, status_kib

from nbs_jax._malloc import ENV_VAR, applied, release_free_memory, tune_malloc

# The forward is the inference one, `nbs_jax.inference.predictor.model_forward`,
# as Predictor and `nbs predict` run it (on CPU, the DPT tail in row strips).

SIZES = {"S": "nbs_small", "B": "nbs_base", "L": "nbs_vitl_966x546"}


def _build(args: argparse.Namespace):
    """(config, model, params, left, right) for the child's size and resolution."""
    import flax.linen as nn
    import jax

    from nbs_jax.config import load_config
    from nbs_jax.model import build_model, dummy_inputs

    h, w = (int(v) for v in args.resolution.split("x"))
    overrides = [f"resolution=({h}, {w})", f"model.attention={args.attention}", *args.set]
    config = load_config(SIZES[args.size], overrides)
    model = build_model(config)
    # Init inside jit: the weights are born on the device, with no host copy.
    init = jax.jit(lambda r: nn.unbox(model.init(r, *dummy_inputs(config))["params"]))
    # Waited for: dispatch is asynchronous, and what init frees must be freed
    # before the callers' release_free_memory.
    params = jax.block_until_ready(init(jax.random.key(0)))
    left = jax.random.uniform(jax.random.key(1), (1, h, w, 3))
    right = jax.random.uniform(jax.random.key(2), (1, h, w, 3))
    return config, model, params, left, right


def _median(values: list[float]) -> float:
    return sorted(values)[len(values) // 2]


def _time(fn: Callable[[], Any], repeats: int) -> list[float]:
    import jax

    jax.block_until_ready(fn())  # warm-up: first-call allocations and caches
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t)
    return times


def _minor_faults() -> int:
    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt


# --------------------------------------------------------------------------- forward


def child_forward(args: argparse.Namespace) -> dict:
    import jax

    from nbs_jax.cost import forward_cost
    from nbs_jax.inference.predictor import model_forward

    config, model, params, left, right = _build(args)
    cost = forward_cost(config)
    t = time.perf_counter()
    forward = jax.jit(model_forward(config)).lower(params, left, right).compile()
    compile_s = time.perf_counter() - t
    release_free_memory()  # what initialisation and compilation freed
    forward(params, left, right).block_until_ready()
    process_peak_gb = status_kib("VmHWM") / 2**20  # before the reset: init and compile
    # The forward's own peak: weights and inputs resident, compilation excluded.
    reset_peak_rss()
    forward(params, left, right).block_until_ready()
    forward_peak_gb = status_kib("VmHWM") / 2**20
    mm_before = matmul_flops_per_s("float32")
    faults = _minor_faults()
    times = []
    for _ in range(args.repeats):
        t = time.perf_counter()
        forward(params, left, right).block_until_ready()
        times.append(time.perf_counter() - t)
    faults = (_minor_faults() - faults) / args.repeats
    mm_after = matmul_flops_per_s("float32")
    median = _median(times)
    mm = (mm_before + mm_after) / 2
    achieved = cost.flops_forward / median
    return {
        "size": args.size,
        "resolution": [left.shape[1], left.shape[2]],
        "attention": args.attention,
        "malloc_tuned": applied(),
        "params": cost.params,
        "tokens_per_image": cost.tokens_per_image,
        "flops_forward": cost.flops_forward,
        "matmul_flops_outside_attention": cost.matmul_flops_outside_attention,
        "attention_flops": cost.attention_flops,
        "compile_s": compile_s,
        "forward_s": times,
        "forward_median_s": median,
        "minor_faults_per_forward": faults,
        "achieved_flops_per_s": achieved,
        "matmul_flops_per_s": mm,
        "efficiency": achieved / mm,
        "forward_peak_rss_gb": forward_peak_gb,
        "peak_rss_gb": max(process_peak_gb, status_kib("VmHWM") / 2**20),
    }


# --------------------------------------------------------------------------- breakdown


@dataclass
class Call:
    """One module call of the abstract forward pass."""

    path: tuple[str, ...]
    module: Any  # an unbound copy of the module, with all its attributes
    args: tuple  # arrays as jax.ShapeDtypeStruct, everything else as passed


@dataclass
class Part:
    name: str
    fn: Callable
    args: tuple
    calls: int  # how many times one forward runs it
    flops_fn: Callable | None = None  # counts FLOPs instead of fn (loops count once)


def _abstract(tree):
    import jax

    return jax.tree.map(
        lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype) if isinstance(x, jax.Array) else x, tree
    )


def _harvest(model, params, left, right) -> tuple[list[Call], list[tuple]]:
    """The module calls and the attention-core input shapes of one forward pass,
    from an abstract evaluation (nothing is computed)."""
    from unittest import mock

    import flax.linen as nn
    import jax

    from nbs_jax.model import attention

    calls: list[Call] = []
    attention_shapes: list[tuple] = []

    def interceptor(next_fun, args, kwargs, context):
        if context.method_name == "__call__":
            calls.append(
                Call(context.module.path, context.module.clone(parent=None), _abstract(args))
            )
        return next_fun(*args, **kwargs)

    real = attention.get_attention

    def recording(name, *args, **kwargs):
        fn = real(name, *args, **kwargs)

        def record(q, k, v):
            attention_shapes.append((q.shape, k.shape, q.dtype))
            return fn(q, k, v)

        return record

    patched = mock.patch.object(attention, "get_attention", recording)
    with patched, nn.intercept_methods(interceptor):
        jax.eval_shape(lambda p, a, b: model.apply({"params": p}, a, b), params, left, right)
    if not attention_shapes:
        raise RuntimeError(
            "nbs_jax.model.attention no longer calls get_attention; update the breakdown"
        )
    return calls, attention_shapes


def _module_fn(call: Call) -> Callable:
    """(params, *args) -> the call's module applied to them."""
    return lambda params, *args: call.module.apply({"params": params}, *args)


def _subtree(params, path: tuple[str, ...]):
    for name in path:
        params = params[name]
    return params


def _random_like(shapes, seed: int = 0):
    import jax

    leaves, treedef = jax.tree.flatten(shapes)
    keys = jax.random.split(jax.random.key(seed), max(len(leaves), 1))
    arrays = [
        jax.random.normal(k, s.shape, s.dtype) if isinstance(s, jax.ShapeDtypeStruct) else s
        for k, s in zip(keys, leaves, strict=False)
    ]
    return jax.tree.unflatten(treedef, arrays)


@contextlib.contextmanager
def _attention_core_as_sum() -> Iterator[list[int]]:
    """Inside: every block's attention core is q + k + v, which keeps the q and
    k projections alive (a core returning v alone would let XLA drop them)."""
    from unittest import mock

    from nbs_jax.model import attention

    used = [0]

    def stub(name, *args, **kwargs):
        def core(q, k, v):
            used[0] += 1
            return q + k + v

        return core

    with mock.patch.object(attention, "get_attention", stub):
        yield used


def _decoder_parts(calls: list[Call], params):
    """reassemble, fusion and head of the DPT as three functions built from the
    decoder's own submodules, in dpt.py's order, and the decoder's inputs."""
    import jax

    from nbs_jax.model.dpt import _resize

    (dpt_call,) = [c for c in calls if c.path == ("decoder",)]
    dpt = dpt_call.module
    tokens, grid = dpt_call.args
    sub = {c.path[1]: c.module for c in calls if len(c.path) == 2 and c.path[0] == "decoder"}
    dec_params = params["decoder"]

    def run(name, *args):
        return sub[name].apply({"params": dec_params[name]}, *args)

    def reassemble(tokens):
        h, w = grid
        feats = []
        for i, t in enumerate(tokens):
            x = run(f"project_{i}", t.reshape(t.shape[0], h, w, t.shape[-1]))
            if f"resize_{i}" in sub:
                x = run(f"resize_{i}", x)
            feats.append(run(f"layer_rn_{i}", x))
        return feats

    def fusion(feats):
        sizes = [f.shape[1:3] for f in feats]
        path = run("fusion_3", feats[3], None, sizes[2])
        path = run("fusion_2", path, feats[2], sizes[1])
        path = run("fusion_1", path, feats[1], sizes[0])
        return run("fusion_0", path, feats[0], (2 * sizes[0][0], 2 * sizes[0][1]))

    def head(path):
        h, w = grid
        x = run("head_conv1", path)
        x = _resize(x, (h * dpt.patch_size, w * dpt.patch_size))
        x = jax.nn.relu(run("head_conv2", x))
        return jax.nn.sigmoid(run("head_conv3", x)[..., 0].astype("float32"))

    def decoder(tokens):
        return dpt.apply({"params": dec_params}, tokens, grid)

    return reassemble, fusion, head, decoder, tokens


def child_breakdown(args: argparse.Namespace) -> dict:
    import jax
    import numpy as np

    from nbs_jax.cost import forward_cost, xla_flops
    from nbs_jax.inference.predictor import model_forward
    from nbs_jax.model.pos_embed import resample_grid
    from nbs_jax.ops.attention import get_attention, xla_attention

    config, model, params, left, right = _build(args)
    cost = forward_cost(config)
    calls, attention_shapes = _harvest(model, params, left, right)
    block_size = config.model.attention_block_size

    parts: list[Part] = []
    (embed,) = [c for c in calls if c.path == ("encoder", "patch_embed")]
    parts.append(
        Part(
            "patch embed",
            _module_fn(embed),
            (_subtree(params, embed.path), *_random_like(embed.args)),
            1,
        )
    )
    grid = (left.shape[1] // config.model.patch_size, left.shape[2] // config.model.patch_size)
    pos = params["encoder"]["pos_embed"]
    parts.append(Part("PE resample", lambda g: resample_grid(g, grid), (pos,), 1))

    # Attention cores, grouped by shape: local layers see (B*V, N, ...), global (B, V*N, ...).
    shapes: dict[tuple, int] = {}
    for q_shape, k_shape, dtype in attention_shapes:
        shapes[(q_shape, k_shape, dtype)] = shapes.get((q_shape, k_shape, dtype), 0) + 1
    by_length = sorted(shapes.items(), key=lambda item: item[0][0][1])
    core = get_attention(args.attention, block_size)
    kinds = ["local", "global"] if len(by_length) == 2 else [str(i) for i in range(len(by_length))]
    attention_inputs = {}
    for kind, ((q_shape, k_shape, dtype), count) in zip(kinds, by_length, strict=True):
        qkv = _random_like(
            (
                jax.ShapeDtypeStruct(q_shape, dtype),
                jax.ShapeDtypeStruct(k_shape, dtype),
                jax.ShapeDtypeStruct(k_shape, dtype),
            )
        )
        attention_inputs[kind] = qkv
        parts.append(Part(f"{kind} attention", core, qkv, count, flops_fn=xla_attention))

    # Projections + MLP: one local and one global block with the core stubbed out.
    blocks = [c for c in calls if len(c.path) == 2 and c.path[1].startswith("block_")]
    for kind, is_global in (("local", False), ("global", True)):
        same = [c for c in blocks if c.module.is_global == is_global]
        if same:
            first = same[0]
            inputs = (_subtree(params, first.path), *_random_like(first.args))
            parts.append(Part(f"projections + MLP ({kind})", _module_fn(first), inputs, len(same)))

    reassemble, fusion, head, decoder, dpt_tokens = _decoder_parts(calls, params)
    tokens = _random_like(dpt_tokens)
    feats = jax.jit(reassemble)(tokens)
    path = jax.jit(fusion)(feats)
    # The composition is the decoder: a stale breakdown fails here, not silently.
    composed = np.asarray(jax.jit(head)(path))
    expected = np.asarray(jax.jit(decoder)(tokens))
    if not np.allclose(composed, expected, rtol=1e-4, atol=1e-5):
        raise RuntimeError(
            "the DPT parts no longer compose to nbs_jax.model.dpt.DPT (max diff "
            f"{np.abs(composed - expected).max():.2e}); update _decoder_parts"
        )
    parts += [
        Part("DPT reassemble", reassemble, (tokens,), 1),
        Part("DPT fusion blocks", fusion, (feats,), 1),
        Part("DPT head", head, (path,), 1),
    ]

    def compile_part(part: Part):
        lowered = jax.jit(part.fn).lower(*part.args)
        flops = xla_flops(part.flops_fn, *part.args) if part.flops_fn else None
        if flops is None:
            analysis = lowered.cost_analysis()
            analysis = analysis[0] if isinstance(analysis, list | tuple) else analysis
            flops = float(analysis["flops"])
        return lowered.compile(), flops

    mm_before = matmul_flops_per_s("float32")
    rows = []
    for part in parts:
        is_block = part.name.startswith("projections")
        with _attention_core_as_sum() if is_block else contextlib.nullcontext() as used:
            compiled, flops = compile_part(part)
        if is_block and not used[0]:
            raise RuntimeError("the attention stub was not used; update _attention_core_as_sum")
        times = _time(lambda c=compiled, a=part.args: c(*a), args.repeats)
        rows.append({"part": part.name, "calls": part.calls, "s": _median(times), "flops": flops})
        print(f"  timed {part.name}: {_median(times) * 1e3:.1f} ms x {part.calls}", flush=True)

    forward = jax.jit(model_forward(config))
    forward_times = _time(lambda: forward(params, left, right), args.repeats)

    # Every attention implementation on the same local and global inputs.
    candidates = []
    for spec in args.candidates.split(","):
        name, _, block = spec.partition("@")
        fn = jax.jit(get_attention(name, int(block) if block else block_size))
        for kind, qkv in attention_inputs.items():
            times = _time(lambda f=fn, x=qkv: f(*x), args.repeats)
            flops = xla_flops(xla_attention, *qkv)
            faults = _minor_faults()
            jax.block_until_ready(fn(*qkv))
            candidates.append(
                {
                    "implementation": spec,
                    "kind": kind,
                    "s": _median(times),
                    "flops": flops,
                    "minor_faults_per_call": _minor_faults() - faults,
                }
            )
            print(f"  timed {spec} {kind}: {_median(times) * 1e3:.1f} ms", flush=True)
    mm = (mm_before + matmul_flops_per_s("float32")) / 2
    for r in rows + candidates:
        r["ratio_to_matmul"] = r["flops"] / r["s"] / mm
    return {
        "size": args.size,
        "resolution": [left.shape[1], left.shape[2]],
        "attention": args.attention,
        "malloc_tuned": applied(),
        "matmul_flops_per_s": mm,
        "forward_s": forward_times,
        "forward_median_s": _median(forward_times),
        "flops_forward": cost.flops_forward,
        "parts": rows,
        "attention_candidates": candidates,
    }


def print_breakdown(r: dict) -> None:
    mm = r["matmul_flops_per_s"]
    forward = r["forward_median_s"]
    h, w = r["resolution"]
    print(
        f"\nNBS-{r['size']} fp32 {w}x{h}, attention={r['attention']}, malloc tuned: "
        f"{r['malloc_tuned']}; fp32 matmul {mm / 1e9:.1f} GFLOP/s\n"
    )
    print("| part | calls | ms / call | s / forward | share | GFLOP / forward | x matmul |")
    print("|---|---:|---:|---:|---:|---:|---:|")
    total_s = total_flops = 0.0
    for p in r["parts"]:
        s, flops = p["s"] * p["calls"], p["flops"] * p["calls"]
        total_s += s
        total_flops += flops
        print(
            f"| {p['part']} | {p['calls']} | {p['s'] * 1e3:.1f} | {s:.2f} | {s / forward:.1%} | "
            f"{flops / 1e9:.1f} | {p['ratio_to_matmul']:.2f} |"
        )
    rest_s, rest_flops = forward - total_s, r["flops_forward"] - total_flops
    print(
        f"| rest (forward - parts) | | | {rest_s:.2f} | {rest_s / forward:.1%} | "
        f"{rest_flops / 1e9:.1f} | |"
    )
    print(
        f"| **forward** | 1 | | **{forward:.2f}** | 100% | {r['flops_forward'] / 1e9:.1f} | "
        f"**{r['flops_forward'] / forward / mm:.2f}** |"
    )
    print("\n| attention | shape | ms / call | x matmul | minor faults / call |")
    print("|---|---|---:|---:|---:|")
    for c in r["attention_candidates"]:
        print(
            f"| {c['implementation']} | {c['kind']} | {c['s'] * 1e3:.1f} | "
            f"{c['ratio_to_matmul']:.2f} | {c['minor_faults_per_call']} |"
        )


# --------------------------------------------------------------------------- memory


def child_memory(args: argparse.Namespace) -> dict:
    """XLA's own account of the forward's buffers (buffer assignment, dumped
    for the forward module only) and the measured RSS around one forward."""
    import jax

    from nbs_jax.inference.predictor import model_forward

    config, model, params, left, right = _build(args)
    rss_before_gb = status_kib("VmRSS") / 2**20

    inference = model_forward(config)

    def nbs_forward(p, a, b):  # the name selects the module XLA dumps
        return inference(p, a, b)

    compiled = jax.jit(nbs_forward).lower(params, left, right).compile()
    analysis = compiled.memory_analysis()
    rss_compiled_gb = status_kib("VmRSS") / 2**20
    release_free_memory()  # what initialisation and compilation freed
    rss_trimmed_gb = status_kib("VmRSS") / 2**20
    compiled(params, left, right).block_until_ready()
    rss_idle_gb = status_kib("VmRSS") / 2**20
    process_peak_gb = status_kib("VmHWM") / 2**20  # before the reset: init and compile
    reset_peak_rss()
    compiled(params, left, right).block_until_ready()
    forward_peak_gb = status_kib("VmHWM") / 2**20
    weights_gb = sum(x.nbytes for x in jax.tree.leaves(params)) / 2**30
    report = ""
    reports = sorted(Path(args.dump_dir).glob("*nbs_forward*memory-usage-report.txt"))
    if reports:
        # The first table is the largest allocation: the preallocated temp buffer.
        report = reports[-1].read_text().split("\n\n")[0]
    return {
        "size": args.size,
        "resolution": [left.shape[1], left.shape[2]],
        "attention": args.attention,
        "malloc_tuned": applied(),
        "weights_gb": weights_gb,
        "xla_temp_gb": analysis.temp_size_in_bytes / 2**30,
        "xla_argument_gb": analysis.argument_size_in_bytes / 2**30,
        "xla_output_gb": analysis.output_size_in_bytes / 2**30,
        "rss_before_compile_gb": rss_before_gb,
        "rss_after_compile_gb": rss_compiled_gb,
        "rss_after_release_gb": rss_trimmed_gb,
        "rss_after_first_forward_gb": rss_idle_gb,
        "forward_peak_rss_gb": forward_peak_gb,
        "peak_rss_gb": max(process_peak_gb, forward_peak_gb),
        "largest_buffers": report.splitlines()[:16],
    }


# --------------------------------------------------------------------------- driver


def run_child(mode: str, size: str, resolution: str, attention: str, repeats: int, **extra) -> dict:
    cmd = [sys.executable, __file__, "--child", mode, "--size", size]
    cmd += ["--resolution", resolution, "--attention", attention, "--repeats", str(repeats)]
    for item in extra.pop("overrides", ()):
        cmd += ["--set", item]
    env = os.environ.copy()
    if "malloc" in extra:
        env[ENV_VAR] = "1" if extra.pop("malloc") else "0"
    for key, value in extra.items():
        cmd += [f"--{key.replace('_', '-')}", str(value)]
    with tempfile.TemporaryDirectory(prefix="nbs_memory_") as dump:
        if mode == "memory":
            # XLA writes its buffer assignment for the forward module only.
            cmd += ["--dump-dir", dump]
            flags = f"--xla_dump_to={dump} --xla_dump_hlo_module_re=nbs_forward"
            env["XLA_FLAGS"] = f"{env.get('XLA_FLAGS', '')} {flags}".strip()
        out = subprocess.run(cmd, capture_output=True, text=True, env=env)
    if out.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed:\n{out.stderr[-3000:]}")
    *progress, last = out.stdout.strip().splitlines()
    if progress:
        print("\n".join(progress), flush=True)
    return json.loads(last)


def print_forward(r: dict) -> None:
    h, w = r["resolution"]
    print(
        f"{r['size']} {h}x{w:<4d} {r['attention']:5s} params {r['params'] / 1e6:6.1f} M  "
        f"XLA {r['flops_forward'] / 1e12:6.3f} TFLOP  "
        f"(matmuls outside attn {r['matmul_flops_outside_attention'] / 1e12:.3f}, "
        f"attn {r['attention_flops'] / 1e12:.3f})  "
        f"forward {r['forward_median_s']:7.2f} s  "
        f"{r['achieved_flops_per_s'] / 1e9:6.1f} GFLOP/s = {r['efficiency']:.2f} x matmul "
        f"({r['matmul_flops_per_s'] / 1e9:.1f} GFLOP/s)  "
        f"forward peak RSS {r['forward_peak_rss_gb']:.2f} GB  "
        f"minor faults/forward {r['minor_faults_per_forward']:.0f}  "
        f"malloc tuned {r['malloc_tuned']}",
        flush=True,
    )


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sizes", default="S,B,L")
    p.add_argument("--resolutions", default="546x966,280x490")
    p.add_argument("--attention", default="auto")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument(
        "--breakdown", action="store_true", help="per-part table for --size/--resolution"
    )
    p.add_argument(
        "--candidates",
        default="xla,rows,rows@512,blocked,fused_cpu",
        help="attention implementations the breakdown compares (name or name@block)",
    )
    p.add_argument("--malloc", action="store_true", help="forward with and without malloc tuning")
    p.add_argument("--memory-only", action="store_true")
    p.add_argument(
        "--memory-attention", default="xla,auto", help="attention implementations to profile"
    )
    p.add_argument("--child", choices=("forward", "breakdown", "memory"))
    p.add_argument("--size", default="L")
    p.add_argument("--resolution", default="546x966")
    p.add_argument("--dump-dir")
    p.add_argument(
        "--set", action="append", default=[], metavar="KEY=VALUE", help="config override"
    )
    args = p.parse_args()
    if args.child:
        tune_malloc()  # before jax is imported (the child imports it lazily)
        result = {"forward": child_forward, "breakdown": child_breakdown, "memory": child_memory}[
            args.child
        ](args)
        print(json.dumps(result))
        return

    print(f"CPU: {cpu_model()}; load average {os.getloadavg()}", flush=True)
    if args.breakdown:
        r = run_child(
            "breakdown",
            args.size,
            args.resolution,
            args.attention,
            args.repeats,
            candidates=args.candidates,
            overrides=args.set,
        )
        print_breakdown(r)
        print(json.dumps(r))
        return
    if args.malloc:
        rows = []
        for tuned in (True, False):
            rows.append(
                run_child(
                    "forward",
                    args.size,
                    args.resolution,
                    args.attention,
                    args.repeats,
                    malloc=tuned,
                    overrides=args.set,
                )
            )
            print_forward(rows[-1])
        on, off = rows
        print(
            f"malloc tuning: {off['forward_median_s']:.2f} s -> {on['forward_median_s']:.2f} s "
            f"per forward ({off['forward_median_s'] / on['forward_median_s']:.2f}x), minor faults "
            f"{off['minor_faults_per_forward']:.0f} -> {on['minor_faults_per_forward']:.0f}",
            flush=True,
        )
        print(json.dumps({"tuned": on, "untuned": off}))
        return

    rows = []
    if not args.memory_only:
        for size in args.sizes.split(","):
            for res in args.resolutions.split(","):
                rows.append(
                    run_child(
                        "forward", size, res, args.attention, args.repeats, overrides=args.set
                    )
                )
                print_forward(rows[-1])
    memory = []
    for attention in args.memory_attention.split(","):
        mem = run_child("memory", args.size, args.resolution, attention, 1, overrides=args.set)
        memory.append(mem)
        print(
            f"memory: ViT-{mem['size']} fp32 {args.resolution} attention={attention}: weights "
            f"{mem['weights_gb']:.2f} GB, XLA temp buffer {mem['xla_temp_gb']:.2f} GB; RSS "
            f"{mem['rss_before_compile_gb']:.2f} GB before compiling, "
            f"{mem['rss_after_compile_gb']:.2f} GB after, {mem['rss_after_release_gb']:.2f} GB "
            f"after malloc_trim, {mem['rss_after_first_forward_gb']:.2f} GB after the first "
            f"forward; the forward's "
            f"own peak {mem['forward_peak_rss_gb']:.2f} GB (target <= 2.5 GB); process peak "
            f"{mem['peak_rss_gb']:.2f} GB\n  largest buffers:\n    "
            + "\n    ".join(mem["largest_buffers"]),
            flush=True,
        )
    print(json.dumps({"rows": rows, "memory": memory}))


if __name__ == "__main__":
    main()
