"""Compile time of the forward and the train step, unrolled vs scanned layers.

    python benchmarks/compile_time.py                   # NBS-L at 966x546, 3 runs each (issue 15)
    python benchmarks/compile_time.py --size test       # a tiny model, seconds: checks the script
    python benchmarks/compile_time.py --set model.remat=true --set model.attention=blocked
    python benchmarks/compile_time.py --parts            # where the step's compile time goes

For `model.scan_layers` off and on, each in a fresh process (no compilation
cache, so neither run profits from the other), this lowers and compiles

- the forward, `model.apply` on one stereo pair, and
- the train step of `nbs_jax.train.step` (loss, gradients, Muon-AdamW,
  clipping) at batch 1 on one device,

from abstract inputs only (ShapeDtypeStructs from `jax.eval_shape`): no
parameter is allocated, nothing runs, so ViT-L needs no more memory than its
compilation. Lowering (tracing to StableHLO) and XLA compilation are timed
apart, and `compiled.memory_analysis()` gives the temporaries XLA allocates.
The table compares the two layouts; the last line is JSON. Compile times are
only comparable on an otherwise idle machine.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time

GB = 1024**3

# size -> (config, overrides, default resolution HxW)
SIZES = {
    "L": ("nbs_vitl_966x546", [], "546x966"),
    "B": ("nbs_base", [], "546x966"),
    "S": ("nbs_small", [], "546x966"),
    # Width 32, depth 8 with the decoder at (1, 2, 3, 7) and global layers 3,
    # 5, 7: scanned as 8 steps of one block whose scope varies, with taps inside.
    "test": (
        "nbs_tiny",
        [
            "model.size=test",
            "model.depth=8",
            "model.decoder.layers=(1,2,3,7)",
            "model.pos_grid=8",
            "model.decoder.features=16",
            "model.decoder.out_channels=(8,16,16,32)",
        ],
        "56x98",
    ),
}


def _timed(fn):
    t = time.perf_counter()
    out = fn()
    return out, time.perf_counter() - t


def _temp_bytes(compiled) -> int | None:
    analysis = compiled.memory_analysis()
    return None if analysis is None else int(analysis.temp_size_in_bytes)


def child(args: argparse.Namespace) -> dict:
    import jax
    import jax.numpy as jnp
    from train_step import Case

    from nbs_jax.config import parse_resolution
    from nbs_jax.model import abstract_params

    name, size_overrides, default_resolution = SIZES[args.size]
    h, w = parse_resolution(args.resolution or default_resolution)
    overrides = [
        *size_overrides,
        f"resolution=({h},{w})",
        "train.batch_size=1",
        *args.set,
        f"model.scan_layers={args.scan}",  # last: the one thing the two runs differ in
    ]
    case = Case(name, overrides)  # the real train step on one device, abstract inputs
    config, model, tx = case.config, case.model, case.tx
    row = {"scan_layers": args.scan}
    if args.scan:
        row["segments"] = [f"{s.name}: {s.length} blocks" for s in model.encoder.segments()]

    params = abstract_params(config, model)
    image = jax.ShapeDtypeStruct((1, h, w, 3), jnp.float32)
    forward = jax.jit(lambda p, left, right: model.apply({"params": p}, left, right))
    lowered, row["forward_lower_s"] = _timed(lambda: forward.lower(params, image, image))
    compiled, row["forward_compile_s"] = _timed(lowered.compile)
    row["forward_temp_bytes"] = _temp_bytes(compiled)

    lowered, row["step_lower_s"] = _timed(case.lower)
    with jax.set_mesh(case.mesh):
        compiled, row["step_compile_s"] = _timed(lowered.compile)
    if args.parts:
        # The step's two big pieces on their own: the model's forward and
        # backward (a plain mean of the output as the loss) and the optimizer.
        def loss(p, left, right):
            return model.apply({"params": p}, left, right).mean()

        grad = jax.jit(jax.grad(loss))
        lowered, row["grad_lower_s"] = _timed(lambda: grad.lower(params, image, image))
        _, row["grad_compile_s"] = _timed(lowered.compile)
        update = jax.jit(tx.update)
        opt_state = jax.eval_shape(tx.init, params)
        lowered, row["opt_lower_s"] = _timed(lambda: update.lower(params, opt_state, params))
        _, row["opt_compile_s"] = _timed(lowered.compile)
    row["step_temp_bytes"] = _temp_bytes(compiled)
    row["backend"] = f"jax {jax.__version__}, {jax.devices()[0].device_kind}"
    row["config"] = {
        "name": name,
        "resolution": [h, w],
        "remat": bool(config.model.remat),
        "remat_policy": config.model.remat_policy,
        "attention": config.model.attention,
        "dtype": config.model.dtype,
    }
    return row


# --parts: where a ViT-L step's compile time goes. The last row is not the
# paper's model: "4 layers" keeps the decoder, loss and optimizer but has
# almost no encoder, the part of the step that no layer layout changes.
PARTS = {
    "unrolled": (False, []),
    "scanned": (True, []),
    "4 layers, unrolled": (False, ["model.depth=4", "model.decoder.layers=(0,1,2,3)"]),
}


def _run_child(args: argparse.Namespace, scan: bool, extra: list[str] = ()) -> dict:
    cmd = [sys.executable, os.path.abspath(__file__), "--child", "--size", args.size]
    cmd += ["--scan", str(scan).lower()]
    if args.parts:
        cmd += ["--parts"]
    if args.resolution:
        cmd += ["--resolution", args.resolution]
    for item in [*args.set, *extra]:
        cmd += ["--set", item]
    # No persistent compilation cache: the second layout must not reuse anything.
    env = {**os.environ, "JAX_ENABLE_COMPILATION_CACHE": "false"}
    out = subprocess.run(cmd, env=env, check=True, capture_output=True, text=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def _gib(n: int | None) -> str:
    return "     n/a" if n is None else f"{n / GB:8.2f}"


def print_parts(args: argparse.Namespace) -> None:
    if args.size != "L":
        raise SystemExit("--parts is defined for --size L (its 4-layer row is a ViT-L probe)")
    print(f"load average {os.getloadavg()}; lower + compile seconds, fresh process per row")
    print(f"{'':22}| {'grad':>7} | {'optimizer':>9} | {'train step':>10}")
    rows = {}
    for label, (scan, extra) in PARTS.items():
        r = rows[label] = _run_child(args, scan, extra)
        total = {k: r[f"{k}_lower_s"] + r[f"{k}_compile_s"] for k in ("grad", "opt", "step")}
        r["totals"] = total
        print(f"{label:22}| {total['grad']:7.2f} | {total['opt']:9.2f} | {total['step']:10.2f}")
    step = {k: r["totals"]["step"] for k, r in rows.items()}
    print(
        f"train step unrolled / scanned {step['unrolled'] / step['scanned']:.2f}x; the 4-layer "
        f"step (decoder, loss, optimizer, almost no encoder): {step['4 layers, unrolled']:.1f} s"
    )
    print(json.dumps({"parts": rows}))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--size", choices=sorted(SIZES), default="L")
    parser.add_argument("--resolution", default=None, help="HxW (default: 546x966; test 56x98)")
    parser.add_argument(
        "--set", action="append", default=[], metavar="KEY=VALUE", help="config override"
    )
    parser.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument(
        "--scan", choices=("true", "false"), default="false", help=argparse.SUPPRESS
    )
    parser.add_argument(
        "--parts", action="store_true", help="ViT-L: grad, optimizer and step apart (PARTS)"
    )
    parser.add_argument(
        "--repeats", type=int, default=3, help="runs of each layout, alternating (medians)"
    )
    args = parser.parse_args()

    if args.child:
        args.scan = args.scan == "true"
        print(json.dumps(child(args)))
        return
    if args.parts:
        print_parts(args)
        return

    # Alternating layouts, so that a slow spell of a shared machine hits both.
    runs = [[_run_child(args, scan) for scan in (False, True)] for _ in range(args.repeats)]
    c = runs[0][0]["config"]
    h, w = c["resolution"]
    print(
        f"{c['name']} (size {args.size}) at {w}x{h}, batch 1, {c['dtype']}, attention "
        f"{c['attention']}, remat {c['remat']} ({c['remat_policy']}); {runs[0][0]['backend']}; "
        f"load average {os.getloadavg()}"
    )
    print(f"scanned segments: {', '.join(runs[0][1]['segments'])}")
    print(f"{'':12}|{'forward':^30}|{'train step':^30}")
    print(f"{'scan_layers':12}|" + f"{'lower s':>9} {'compile s':>10} {'temp GiB':>9}|" * 2)
    for pair in runs:
        for r in pair:
            print(
                f"{'on' if r['scan_layers'] else 'off':12}|"
                f"{r['forward_lower_s']:9.2f} {r['forward_compile_s']:10.2f} "
                f"{_gib(r['forward_temp_bytes']):>9}|"
                f"{r['step_lower_s']:9.2f} {r['step_compile_s']:10.2f} "
                f"{_gib(r['step_temp_bytes']):>9}|"
            )

    def total(r: dict, key: str) -> float:
        return r[f"{key}_lower_s"] + r[f"{key}_compile_s"]

    def median(key: str, scanned: bool) -> float:
        return statistics.median(total(pair[scanned], key) for pair in runs)

    for key, label in (("forward", "forward"), ("step", "train step")):
        off, on = median(key, False), median(key, True)
        ratios = ", ".join(f"{total(a, key) / total(b, key):.2f}" for a, b in runs)
        print(
            f"{label}, median lower + compile: unrolled {off:.2f} s, scanned {on:.2f} s, "
            f"{off / on:.2f}x (per run: {ratios})"
        )
    print(json.dumps({"runs": runs}))


if __name__ == "__main__":
    main()
