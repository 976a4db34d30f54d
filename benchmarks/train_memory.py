"""Compiled memory of the ViT-L train step per device, at the paper's resolutions and past them.

    python benchmarks/train_memory.py                          # the full table (long)
    python benchmarks/train_memory.py --resolutions 1932x1330 --devices 1
    python benchmarks/train_memory.py --set model.scan_layers=true --set model.remat=true
    python benchmarks/train_memory.py --sequence 8:1,16:1      # FSDP only, no sequence axis

Sizes that are no multiple of the 14-px patch are padded up to one (3840x2160
runs as 3850x2170), as `nbs_jax.data.sizing` pads an input. Nothing runs:
each case lowers and compiles the real train step of `nbs_jax.train.step`
(loss, Muon-AdamW, clipping, donation) for abstract
inputs and reads XLA's `memory_analysis()` of the compiled, partitioned
program, i.e. per device. Peak = arguments + outputs + temporaries - donated
aliases, so params, grads and optimizer state are included.

The base config is `stage2_highres_1932x1330` (the paper's last high-resolution
stage: bf16 compute, blocked attention, PE grid 296) at batch 1 per device;
`--set` overrides apply on top, and the row names the remat and scan
settings that were used. N devices are simulated CPU devices
(`--xla_force_host_platform_device_count`), one subprocess per case, laid out
as `mesh.sequence` = S (`--sequence N:S`, default 4 for 8 and 16 devices) times
`mesh.fsdp` = N / S: the tokens of each view are split S ways in every layer
(sequence parallelism, nbs_jax.model.sequence_parallel) and parameters, gradients
and optimizer state N / S ways, with one pair per fsdp shard (batch N / S).
Each row names its mesh.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

from _common import append_jsonl, emit_row, padded_wh, run_child

GIB = 1024**3
BASE = "stage2_highres_1932x1330"
RESOLUTIONS = ("966x546", "1932x1330", "2872x1984", "3840x2160")
SEQUENCE = "8:4,16:4"  # devices:sequence shards; other device counts get 1


def _sequence(text: str, devices: int) -> int:
    shards = dict(item.split(":") for item in text.split(",") if item)
    return int(shards.get(str(devices), 1))


def child(args: argparse.Namespace) -> None:
    import jax
    from train_step import Case

    from nbs_jax.config import load_config

    # Sizes that are no multiple of the patch (2872x1984, 3840x2160) are padded
    # up to one, as nbs_jax.data.sizing pads an input image.
    p = int(load_config(args.config, args.set).model.patch_size)
    w, h = padded_wh(args.resolution, p)
    devices = args.devices
    sequence = _sequence(args.sequence, devices)
    mesh = [f"mesh.fsdp={devices // sequence}", f"mesh.sequence={sequence}"]
    batch = f"train.batch_size={devices // sequence}"  # one pair per fsdp shard
    overrides = [f"resolution=({h},{w})", batch, *mesh, *args.set]
    t0 = time.perf_counter()
    case = Case(args.config, overrides, devices=devices)
    m = case.compile().memory_analysis()
    compile_s = time.perf_counter() - t0
    c = case.config.model
    peak = (
        m.argument_size_in_bytes
        + m.output_size_in_bytes
        + m.temp_size_in_bytes
        - m.alias_size_in_bytes
    )
    row = {
        "resolution": args.resolution,
        "padded_to": f"{w}x{h}",
        "devices": devices,
        "mesh": dict(case.mesh.shape),
        "batch": int(case.config.train.batch_size),
        "backend": jax.devices()[0].platform,
        "remat": bool(c.remat),
        "remat_policy": str(c.get("remat_policy", "")),
        "scan_layers": bool(c.get("scan_layers", False)),
        "attention": str(c.attention),
        "dtype": str(c.dtype),
        "state_gib": m.argument_size_in_bytes / GIB,
        "temporaries_gib": m.temp_size_in_bytes / GIB,
        "peak_gib": peak / GIB,
        "compile_s": compile_s,
    }
    emit_row(row)


def run_case(resolution: str, devices: int, args: argparse.Namespace) -> dict | None:
    env = dict(
        os.environ,
        JAX_PLATFORMS="cpu",
        XLA_FLAGS=f"--xla_force_host_platform_device_count={devices}",
    )
    cmd = [sys.executable, __file__, "--child", "--config", args.config,
           "--resolution", resolution, "--devices", str(devices),
           "--sequence", args.sequence]  # fmt: skip
    for item in args.set:
        cmd += ["--set", item]
    return run_child(cmd, env, f"{resolution:>10} {devices:>3} devices")


def print_row(r: dict) -> None:
    mesh = " ".join(f"{k}={v}" for k, v in r["mesh"].items() if v > 1) or "one device"
    settings = f"remat={r['remat']}" + (f"({r['remat_policy']})" if r["remat"] else "")
    settings += f" scan={r['scan_layers']} {r['attention']} {r['dtype']} batch={r['batch']}"
    print(
        f"{r['resolution']:>10} {r['devices']:>3} {mesh:<22} {r['peak_gib']:9.1f} "
        f"{r['temporaries_gib']:9.1f} {r['state_gib']:8.2f} {r['compile_s']:8.0f}  {settings}",
        flush=True,
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", default=BASE)
    parser.add_argument("--resolutions", default=",".join(RESOLUTIONS))
    parser.add_argument("--devices", default="1,8,16", help="comma-separated device counts")
    parser.add_argument(
        "--sequence",
        default=SEQUENCE,
        help=f"devices:mesh.sequence pairs (default {SEQUENCE}); the rest of a case's devices "
        "are fsdp, and device counts not named get sequence 1",
    )
    parser.add_argument("--set", action="append", default=[], help="config override a.b=value")
    parser.add_argument("--json", help="append every row to this JSONL file")
    parser.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--resolution", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        args.devices = int(args.devices)
        child(args)
        return

    print(f"train-step memory per device, config {args.config}, overrides {args.set or 'none'}")
    print(f"{'WxH':>10} {'dev':>3} {'mesh':<22} {'peak GiB':>9} {'temp GiB':>9} "
          f"{'state':>8} {'compile':>8}  settings")  # fmt: skip
    for resolution in args.resolutions.split(","):
        for devices in (int(d) for d in args.devices.split(",")):
            row = run_case(resolution, devices, args)
            if row is None:
                continue
            print_row(row)
            append_jsonl(args.json, row)


if __name__ == "__main__":
    main()
