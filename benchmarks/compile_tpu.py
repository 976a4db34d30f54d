"""The recipe compiled for TPU slices from this host (`nbs compile`), as a table.

    python benchmarks/compile_tpu.py --rows stage1_v5p [--out runs/compile_tpu.jsonl]
    python benchmarks/compile_tpu.py --table runs/compile_tpu.jsonl   # print what was measured

Each row is one `nbs compile --json` in a fresh process (a ViT-L train step
takes 10-20 minutes of XLA:TPU compile on 2 cores, so build the table over
several sittings: rows append to `--out`, one JSON object per function). The
printed table has, per row: peak HBM per chip and whether it fits, compiled
over ideal FLOPs, collective GiB per chip, the roofline bound and its MFU,
and the compile time. Needs libtpu (`pip install -e '.[tpu]'`).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

# Scanned layers: one block to compile (an unrolled ViT-L step takes far longer).
SCAN = ["model.scan_layers=true"]
PALLAS = [*SCAN, "model.attention=pallas_tpu"]
REPLICATED_NS = [*PALLAS, "optim.muon.distributed=false"]
# At the paper's global batch of 128 pairs (stage 2's configs train 64 or 32).
B128 = ["train.batch_size=128"]
# Past the paper: the final config at 2870x1988 and 3836x2156 (multiples of
# the 14-pixel patch), its 32 pairs with each pair's tokens split over a
# sequence axis of 2: fsdp 8 x data 4 x sequence 2. Blocked attention: the
# Pallas kernels do not run under the sequence axis (nbs_jax.model.sequence_parallel).
# Without its two memory options a step needs >= 198 GiB per chip at 2870x1988
# and >= 410 at 3836x2156 (the compiler's refusal): the blocked attention's
# per-query-block remat and the decoder's remat.
SEQUENCE = [*SCAN, "model.attention=blocked", "mesh.data=4", "mesh.sequence=2",
            "model.attention_remat_queries=true", "model.decoder.remat=true"]  # fmt: skip
# name -> (config, topology, overrides). The configs' global batch is 128 pairs.
ROWS = {
    "stage1_v5p": ("stage1_base", "v5p:4x4x4", PALLAS),
    "stage1_v5p_replicated_ns": ("stage1_base", "v5p:4x4x4", REPLICATED_NS),
    "stage1_v5p_fsdp": ("stage1_base", "v5p:4x4x4", [*PALLAS, "mesh.data=1", "mesh.fsdp=-1"]),
    "stage1_v5p_fsdp_replicated_ns": ("stage1_base", "v5p:4x4x4",
                                      [*REPLICATED_NS, "mesh.data=1", "mesh.fsdp=-1"]),
    "stage1_v5p_blocked": ("stage1_base", "v5p:4x4x4", [*SCAN, "model.attention=blocked"]),
    # 256 chips and 128 pairs: data 128 x tensor 2 (heads split in two).
    "stage1_v5e": ("stage1_base", "v5e:16x16", [*PALLAS, "mesh.data=128", "mesh.tensor=2"]),
    "stage2_1288_v5p": ("stage2_highres_1288x882", "v5p:4x4x4", [*PALLAS, *B128]),
    "stage2_1610_v5p": ("stage2_highres_1610x1106", "v5p:4x4x4", [*PALLAS, *B128]),
    # 128 pairs over 64 chips: the config's fsdp 8 x data 8.
    "stage2_1932_v5p": ("stage2_highres_1932x1330", "v5p:4x4x4", [*PALLAS, *B128]),
    "stage2_polish_v5p": ("stage2_highres_polish_fp32", "v5p:4x4x4", [*PALLAS, *B128]),
    "stage3_v5p": ("stage3_finetune", "v5p:4x4x4", PALLAS),
    "stage2_2870_v5p": ("stage2_highres_1932x1330", "v5p:4x4x4",
                        [*SEQUENCE, "resolution=(1988,2870)"]),
    "stage2_3836_v5p": ("stage2_highres_1932x1330", "v5p:4x4x4",
                        [*SEQUENCE, "resolution=(2156,3836)"]),
}  # fmt: skip


def run_row(name: str, functions: str, out: Path) -> list[dict]:
    config, topo, overrides = ROWS[name]
    sets = [a for o in overrides for a in ("--set", o)]
    hlo = out.parent / "hlo" / name  # kept, so a better reader can re-read a row
    cmd = [sys.executable, "-m", "nbs_jax", "compile", "--config", config, "--topology", topo,
           *sets, "--functions", functions, "--json", "--hlo", str(hlo)]  # fmt: skip
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode:  # a failed row is reported, and the next one runs
        print(f"{name}: nbs compile failed ({proc.returncode}):\n{proc.stderr[-4000:]}",
              file=sys.stderr, flush=True)  # fmt: skip
        return []
    rows = [json.loads(line) for line in proc.stdout.splitlines() if line.startswith("{")]
    for r in rows:
        r.update(row=name, command=" ".join(cmd[1:]), wall_s=time.perf_counter() - t0)
    with out.open("a") as f:
        for r in rows:
            f.write(json.dumps(r) + "\n")
    return rows


def _mesh(mesh: dict) -> str:
    used = [f"{axis} {n}" for axis, n in mesh.items() if n > 1]
    return " x ".join(used) or "1 device"


def table(rows: list[dict]) -> str:
    """The newest result of each row and function, in the order first seen."""
    newest = {(r.get("row", r["config"]), r["function"]): r for r in rows}
    head = ("| row | function | config, mesh, attention | peak GiB / HBM | fits "
            "| compiled / ideal TFLOP per chip | collectives GiB per chip "
            "| roofline ms (compute, HBM, ICI) | MFU bound | compile s |")  # fmt: skip
    lines = [head, "|" + "---|" * 10]
    for (name, function), r in newest.items():
        where = f"{r['config']}, {r['topology']} {_mesh(r['mesh'])}, {r['attention']}"
        if "error" in r:  # the compiler ran out of HBM
            need = "?" if r["peak_gib"] is None else f">= {r['peak_gib']:.1f}"
            hbm = f"{need} / {r['hbm_per_chip_gib']:.0f}"
            lines.append(f"| {name} | {function} | {where} | {hbm} | NO | | | | | "
                         f"{r['compile_s']:.0f} |")  # fmt: skip
            continue
        coll = sum(c["bytes"] for c in r["collectives"].values()) / 1024**3
        t = {k: v * 1e3 for k, v in r["roofline_s"].items()}
        lines.append(
            f"| {name} | {function} | {where} | {r['peak_gib']:.1f} / {r['hbm_per_chip_gib']:.0f} "
            f"| {'yes' if r['fits'] else 'NO'} | {r['flops_per_chip'] / 1e12:.1f} / "
            f"{r['ideal_flops_per_chip'] / 1e12:.1f} ({r['flops_ratio']:.3f}) | {coll:.2f} | "
            f"{r['roofline_step_s'] * 1e3:.0f} ({t['compute']:.0f}, {t['hbm']:.0f}, "
            f"{t['ici']:.0f}) | {r['mfu_bound']:.2f} | {r['compile_s']:.0f} |"
        )
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rows", default="", help=f"comma-separated names of {list(ROWS)}")
    parser.add_argument("--functions", default="train_step")
    parser.add_argument("--out", default="runs/compile_tpu.jsonl")
    parser.add_argument("--table", help="print the table of a JSONL file and exit")
    args = parser.parse_args()
    if args.table:
        print(table([json.loads(x) for x in Path(args.table).read_text().splitlines() if x]))
        return
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    rows = []
    for name in filter(None, args.rows.split(",")):
        if name not in ROWS:
            raise SystemExit(f"unknown row {name!r}; rows: {', '.join(ROWS)}")
        rows += run_row(name, args.functions, out)
        print(table(rows), flush=True)


if __name__ == "__main__":
    main()
