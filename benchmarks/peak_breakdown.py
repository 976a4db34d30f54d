"""What is live at the peak of a compiled train step, by part of the model.

    XLA_FLAGS="--xla_force_host_platform_device_count=1 --xla_dump_to=/tmp/tm_dump \\
        --xla_dump_hlo_as_text --xla_dump_hlo_module_re=jit_step" JAX_PLATFORMS=cpu \\
        PYTHONPATH=.:benchmarks python benchmarks/train_memory.py --child \\
        --config stage2_highres_1932x1330 --resolution 1932x1330 --devices 1 \\
        --sequence 8:4,16:4 --set model.scan_layers=true --set model.remat=true
    python benchmarks/peak_breakdown.py /tmp/tm_dump [--top 25]

Reads XLA's `*jit_step.cpu_after_optimizations-live-range.txt` ("Live ranges
at N (peak)": every value live at the heap simulator's peak) and the optimized
HLO, and sums the values by the `op_name` metadata of the instruction that
defines them (for a copy or fusion without one, of the nearest operand with
one): forward (`jvp(NBS)`) or backward (`transpose(jvp(NBS))`), encoder
(blocked attention's loop carries apart) or decoder, loss, state. The live
set is what the program holds at its peak; `memory_analysis()`'s peak is the
state arguments plus the temporary buffer those values are packed into, so
the two differ by the state not live at that point and by packing.
"""

from __future__ import annotations

import argparse
import collections
import glob
import re

GIB = 1024**3


def _live_at_peak(path: str) -> tuple[str, list[tuple[str, str, int]]]:
    text = open(path).read()
    head, rest = text.split("(peak):\n", 1)
    point = head.rsplit("Live ranges at ", 1)[1].strip()
    live = []
    for line in rest.split("  Stack trace", 1)[0].splitlines():
        m = re.match(r"\s+(\S+?)(\{[0-9,]*\})?: (\d+) bytes", line)
        if m:
            live.append((m.group(1), m.group(2) or "", int(m.group(3))))
    return point, live


def _instructions(path: str) -> tuple[dict, dict, dict]:
    meta, shape, operands = {}, {}, {}
    pattern = re.compile(r"\s*(?:ROOT )?%?([\w.\-]+) = (\(.*?\)|\S+) [\w\-]+\((.*?)\)")
    for line in open(path):
        m = pattern.match(line)
        if not m:
            continue
        name = m.group(1)
        op = re.search(r'op_name="([^"]*)"', line)
        meta.setdefault(name, op.group(1) if op else "")
        shape.setdefault(name, m.group(2).split("{")[0][:48])
        operands.setdefault(name, re.findall(r"%([\w.\-]+)", m.group(3)))
    return meta, shape, operands


def _op_name(name: str, meta: dict, operands: dict, depth: int = 6) -> str:
    """The op_name of `name`, or of its nearest operand that has one."""
    seen, frontier = {name}, [name]
    for _ in range(depth):
        following = []
        for n in frontier:
            if meta.get(n):
                return meta[n]
            for o in operands.get(n, ()):
                if o not in seen:
                    seen.add(o)
                    following.append(o)
        frontier = following
    return ""


def part(name: str, op: str) -> str:
    if name.startswith("state"):
        return "state: params + optimizer (the part live at the peak)"
    if name.startswith("batch"):
        return "batch"
    backward = "transpose(" in op
    if "/encoder/" in op:
        if backward and "/attn/" in op:
            return "encoder backward: blocked attention (key-loop carries)"
        if backward:
            return "encoder backward: recomputed blocks, cotangents"
        return "encoder forward: saved layer inputs, decoder taps"
    if "/decoder/" in op:
        return "DPT backward" if backward else "DPT forward: saved activations"
    if "loss" in op:
        return "loss"
    return "other (no op_name: loop tuples, layout copies)"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("dump", help="the --xla_dump_to folder")
    parser.add_argument("--module", default="jit_step")
    parser.add_argument("--top", type=int, default=20, help="also list the largest values")
    args = parser.parse_args()
    stem = f"{args.dump}/*{args.module}.cpu_after_optimizations"
    point, live = _live_at_peak(glob.glob(f"{stem}-live-range.txt")[0])
    meta, shape, operands = _instructions(glob.glob(f"{stem}.txt")[0])
    totals, rows = collections.Counter(), []
    for name, index, size in live:
        op = _op_name(name, meta, operands)
        totals[part(name, op)] += size
        rows.append((size, name + index, shape.get(name, "?"), op))
    total = sum(size for *_, size in live)
    print(f"live at the peak (program point {point}): {total / GIB:.2f} GiB in {len(live)} values")
    print("| part | GiB |\n|---|---:|")
    for name, size in totals.most_common():
        print(f"| {name} | {size / GIB:.2f} |")
    for size, name, shp, op in sorted(rows, reverse=True)[: args.top]:
        print(f"{size / GIB:6.2f}  {name[:36]:36} {shp:44} {op[-120:]}")


if __name__ == "__main__":
    main()
