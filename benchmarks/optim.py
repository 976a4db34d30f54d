"""Cost of one Muon-AdamW optimizer step relative to one AdamW step.

The parameter tree is the real NBS model's at a given encoder size (ViT-B by
default), taken with `jax.eval_shape` and filled with random values; the
gradient is random too (the optimizer's cost does not depend on its values).
Both optimizers come from `build_optimizer` with the same config except
`optim.optimizer`, so clipping, weight decay and the schedule are included
in both. Each measurement is the jitted `update + apply_updates` with donated
buffers; runs alternate between the two so that load on a shared machine hits
both alike. Prints XLA's FLOP count of each step, each one's median step
time and the ratio of the medians.

    python benchmarks/optim.py                     # ViT-B, NS in float32 on CPU
    python benchmarks/optim.py --repeats 0 --context   # FLOP counts only, no timing
    python benchmarks/optim.py --size S --repeats 7
"""

from __future__ import annotations

import argparse
import statistics
import time

import flax.linen as nn
import jax
import numpy as np
import optax

from nbs_jax.config import base_config
from nbs_jax.model import abstract_params
from nbs_jax.optim import build_optimizer, param_labels


def random_like(shapes, seed):
    leaves, treedef = jax.tree.flatten(shapes)
    keys = jax.random.split(jax.random.key(seed), len(leaves))
    return treedef.unflatten(
        [0.02 * jax.random.normal(k, x.shape, x.dtype) for k, x in zip(keys, leaves, strict=True)]
    )


def _flops(compiled) -> float:
    analysis = compiled.cost_analysis()
    if isinstance(analysis, (list, tuple)):
        analysis = analysis[0]
    return float(analysis["flops"])


def make_step(config, params):
    tx, _ = build_optimizer(config, params)

    def step(params, state, grads):
        updates, state = tx.update(grads, state, params)
        return optax.apply_updates(params, updates), state

    return jax.jit(tx.init), jax.jit(step, donate_argnums=(0, 1))


def time_step(step, params, state, grads, iters):
    params, state = step(params, state, grads)  # compiled already; one warm step
    jax.block_until_ready(params)
    start = time.perf_counter()
    for _ in range(iters):
        params, state = step(params, state, grads)
    jax.block_until_ready((params, state))
    return (time.perf_counter() - start) / iters, params, state


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--size", default="B", help="encoder size (nbs_jax.model.config.VIT_SIZES)")
    parser.add_argument(
        "--repeats", type=int, default=3, help="timed runs per optimizer (0: FLOP counts only)"
    )
    parser.add_argument("--iters", type=int, default=1, help="steps per timed run")
    parser.add_argument("--ns-dtype", default="auto", help="optim.muon.ns_dtype")
    parser.add_argument(
        "--context", action="store_true", help="also cost one training sample (XLA count)"
    )
    args = parser.parse_args()

    config = base_config()
    config.resolution = (28, 28)  # parameter shapes do not depend on it
    config.model.size = args.size
    config.optim.muon.ns_dtype = args.ns_dtype
    shapes = nn.unbox(abstract_params(config))
    labels = jax.tree.leaves(param_labels(shapes))
    sizes = [int(np.prod(x.shape)) for x in jax.tree.leaves(shapes)]
    n_muon = sum(s for s, lab in zip(sizes, labels, strict=True) if lab == "muon")
    print(
        f"device: {jax.devices()[0].device_kind} x{len(jax.devices())}; NBS ViT-{args.size}: "
        f"{sum(sizes) / 1e6:.1f} M params in {len(sizes)} leaves, "
        f"{n_muon / 1e6:.1f} M on Muon in {labels.count('muon')} matrices"
    )

    flops = {}
    for name in ("adamw", "muon_adamw"):
        config.optim.optimizer = name
        init, step = make_step(config, shapes)
        flops[name] = _flops(step.lower(shapes, jax.eval_shape(init, shapes), shapes))
        print(f"{name:>10}: {flops[name] / 1e9:8.1f} GFLOP/step (XLA count)")
    extra = flops["muon_adamw"] - flops["adamw"]
    print(f"Muon's extra work (Newton-Schulz): {extra / 1e9:.0f} GFLOP per optimizer step")
    if args.context:
        from nbs_jax.cost import forward_cost

        config.resolution = (546, 966)
        fwd = forward_cost(config).flops_forward
        print(
            f"for scale: one training sample at 546x966 costs ~3 x {fwd / 1e12:.2f} TFLOP "
            f"(forward + backward), so NS adds {100 * extra / (3 * fwd):.0f}% of one sample's "
            "compute per step wherever it is not split across devices"
        )
    if args.repeats > 0:
        time_both(config, shapes, args)


def time_both(config, shapes, args) -> None:
    grads = random_like(shapes, seed=1)
    runs = {}
    for name in ("adamw", "muon_adamw"):
        config.optim.optimizer = name
        params = random_like(shapes, seed=0)
        init, step = make_step(config, params)
        state = init(params)
        t0 = time.perf_counter()
        step = step.lower(params, state, grads).compile()
        print(f"{name}: compiled in {time.perf_counter() - t0:.1f} s")
        runs[name] = {"step": step, "params": params, "state": state, "times": []}

    for r in range(args.repeats):
        for name, run in runs.items():
            t, run["params"], run["state"] = time_step(
                run["step"], run["params"], run["state"], grads, args.iters
            )
            run["times"].append(t)
            print(f"  run {r + 1}/{args.repeats} {name}: {1e3 * t:.0f} ms/step", flush=True)

    med = {name: statistics.median(run["times"]) for name, run in runs.items()}
    for name, run in runs.items():
        times = ", ".join(f"{1e3 * t:.0f}" for t in run["times"])
        print(f"{name:>10}: median {1e3 * med[name]:8.1f} ms/step  (runs: {times} ms)")
    ratios = [
        m / a for m, a in zip(runs["muon_adamw"]["times"], runs["adamw"]["times"], strict=True)
    ]
    print(
        f"Muon-AdamW / AdamW step time: {med['muon_adamw'] / med['adamw']:.2f}x "
        f"(ratio of medians; per-run ratios {min(ratios):.2f}-{max(ratios):.2f}x)"
    )


if __name__ == "__main__":
    main()
