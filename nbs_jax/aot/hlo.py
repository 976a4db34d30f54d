"""What a compiled program does, read from its optimized HLO text.

XLA's `cost_analysis()` counts a loop body once, so for a scanned layer stack
or Newton-Schulz's `fori_loop` it reports a fraction of the work. Here every
computation is weighted by how often it runs: a while loop's body by its
`known_trip_count` (the number XLA attaches to loops of static length; where
it is missing, the N of its condition `i < N`), a fusion or call by its
caller's count, and the branches of a conditional by how often each is
taken: where the branch index is a loop step's element of a constant the
loop carries (the scanned encoder's local/global flags), by the constant's
counts; otherwise 1 / (number of branches) each.

- FLOPs: 2 x output elements x contracted size for every `dot`, the same for
  every `convolution` (input features x the kernel taps that land on real
  input), and the `flops` of a custom call's cost estimate where it carries
  one (Pallas flash attention's forward); the Pallas attention kernels
  without one (flash's backward, splash's forward and backward) are counted
  from their shapes; elementwise work is not counted.
- Collectives: count and bytes by kind (all-gather, reduce-scatter,
  all-reduce, all-to-all, permute), the bytes being the larger of the
  operand and the result (what a device sends or receives), and by the mesh
  axes their replica groups span.
- Buffers: the arrays the program materialises (results of instructions
  outside fused computations), so that a (tokens x tokens) score buffer can
  be looked for.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import re
from collections import defaultdict
from collections.abc import Iterator, Sequence
from typing import Any

import numpy as np

_BYTES = {"pred": 1, "s8": 1, "u8": 1, "s16": 2, "u16": 2, "f16": 2, "bf16": 2,
          "s32": 4, "u32": 4, "f32": 4, "s64": 8, "u64": 8, "f64": 8, "c64": 8,
          "c128": 16, "s4": 0.5, "u4": 0.5}  # fmt: skip
_ARRAY = re.compile(r"\b([a-z]+\d*(?:e\d+m\d+\w*)?)\[([\d,]*)\]")
_HEADER = re.compile(r"^(ENTRY\s+)?%?([\w.\-]+)\s.*\{\s*$")
_INSTR = re.compile(r"^\s*(?:ROOT\s+)?%?([\w.\-]+)\s*=\s*")
_CALLS = re.compile(
    r"\b(calls|to_apply|body|condition|true_computation|false_computation)=%?([\w.\-]+)"
)
_BRANCHES = re.compile(r"branch_computations=\{([^}]*)\}")
_TRIP = re.compile(r'"known_trip_count"\s*:\s*\{\s*"n"\s*:\s*"?(\d+)')

# Instructions that move no data of their own (control flow passes buffers;
# an asynchronous copy's traffic is counted at its copy-done).
_NO_TRAFFIC = {"parameter", "constant", "tuple", "get-tuple-element", "bitcast", "while",
               "conditional", "call", "after-all", "partition-id", "replica-id",
               "copy-start"}  # fmt: skip

KINDS = {
    "all-gather": "all-gather",
    "all-gather-start": "all-gather",
    "reduce-scatter": "reduce-scatter",
    "all-reduce": "all-reduce",
    "all-reduce-start": "all-reduce",
    "all-to-all": "all-to-all",
    "ragged-all-to-all": "all-to-all",
    "collective-permute": "permute",
    "collective-permute-start": "permute",
}


def compiled_text(compiled: Any) -> str:
    """The optimized HLO of a `jax.stages.Compiled`, with every constant
    printed whole: `as_text()` elides arrays past a few elements as '{...}',
    and the encoder's per-layer schedule is one such constant."""
    try:
        from jaxlib import _hlo  # jaxlib's HLO bindings: no public path to the print options

        (module,) = compiled.runtime_executable().hlo_modules()
    except (ImportError, AttributeError, ValueError):  # then the elided text
        return compiled.as_text()
    options = _hlo.HloPrintOptions()
    options.print_large_constants = True
    return module.to_string(options)


@dataclasses.dataclass
class Instruction:
    name: str
    shape: str  # the result shape's text
    opcode: str
    operands: str  # the operands' shapes, space-separated (resolved by name)
    attributes: str  # the rest of the line
    raw_operands: str = ""  # the operands as written (names)


def _top_level_split(text: str) -> list[str]:
    """Splits at commas outside brackets: 'f32[2,3] %a, %b' -> ['f32[2,3] %a', ' %b']."""
    parts, depth, start = [], 0, 0
    for i, ch in enumerate(text):
        depth += ch in "([{"
        depth -= ch in ")]}"
        if ch == "," and depth == 0:
            parts.append(text[start:i])
            start = i + 1
    parts.append(text[start:])
    return [p for p in parts if p.strip()]


def _split_shape(rest: str) -> tuple[str, str]:
    """'f32[2]{0} dot(...)' or '(f32[2], s32[]) while(...)' -> (shape, the rest)."""
    if rest.startswith("("):
        depth = 0
        for i, ch in enumerate(rest):
            depth += ch == "("
            depth -= ch == ")"
            if depth == 0:
                return rest[: i + 1], rest[i + 1 :].lstrip()
    shape, _, tail = rest.partition(" ")
    return shape, tail


def _split_call(text: str) -> tuple[str, str, str]:
    """'dot(a, b), lhs_contracting_dims={1}' -> ('dot', 'a, b', ', lhs_...')."""
    opcode, _, rest = text.partition("(")
    depth = 1
    for i, ch in enumerate(rest):
        depth += ch == "("
        depth -= ch == ")"
        if depth == 0:
            return opcode.strip(), rest[:i], rest[i + 1 :]
    return opcode.strip(), rest, ""


def parse(text: str) -> dict[str, list[Instruction]]:
    """Computation name -> its instructions; the entry computation is 'ENTRY'.
    Computations start at column 0 and end with a lone '}'; instructions are
    indented."""
    computations: dict[str, list[Instruction]] = {}
    current: list[Instruction] | None = None
    for line in text.splitlines():
        if line and not line[0].isspace() and line.rstrip().endswith("{"):
            header = _HEADER.match(line)
            if header and not line.startswith("HloModule"):
                key = "ENTRY" if header.group(1) else header.group(2)
                current = computations.setdefault(key, [])
            continue
        if line.strip() == "}":
            current = None
            continue
        m = _INSTR.match(line)
        if m is None or current is None:
            continue
        shape, rest = _split_shape(line[m.end() :])
        opcode, operands, attributes = _split_call(rest)
        current.append(Instruction(m.group(1), shape, opcode, operands, attributes))
    for instrs in computations.values():  # operands by name -> their shapes
        shapes = {i.name: i.shape for i in instrs}
        for instr in instrs:
            instr.raw_operands = instr.operands
            if instr.opcode in ("constant", "parameter"):
                continue  # their "operands" are a value or an index
            resolved = []
            for operand in _top_level_split(instr.operands):
                if _ARRAY.search(operand):  # printed with its shape
                    resolved.append(operand)
                else:
                    resolved.append(shapes.get(operand.strip().lstrip("%"), ""))
            instr.operands = " ".join(resolved)
    return computations


def arrays(shape: str) -> list[tuple[str, tuple[int, ...]]]:
    """The (dtype, dims) of every array in a shape's text (tuples flattened)."""
    return [
        (dtype, tuple(int(d) for d in dims.split(",") if d))
        for dtype, dims in _ARRAY.findall(shape)
        if dtype in _BYTES or dtype.startswith("f8")
    ]


def nbytes(shape: str) -> float:
    return sum(_BYTES.get(t, 1) * math.prod(d) for t, d in arrays(shape))


def _condition_bound(instrs: Sequence[Instruction]) -> int | None:
    """The N of a loop condition `i < N` (an integer constant compared LT), for
    loops XLA gave no known_trip_count: counting from 0 by 1, as scans do."""
    consts = [
        int(m.group(1))
        for i in instrs
        if i.opcode == "constant" and (m := re.fullmatch(r"\s*(-?\d+)\s*", i.operands))
        and re.match(r"[su](8|16|32|64)\[\]", i.shape)
    ]  # fmt: skip
    compares = [i for i in instrs if "direction=LT" in i.attributes]
    return consts[0] if len(consts) == 1 and consts[0] > 0 and compares else None


def _trip_count(instr: Instruction, computations: dict[str, list[Instruction]]) -> float | None:
    trip = _TRIP.search(instr.attributes)
    if trip:
        return float(trip.group(1))
    cond = re.search(r"\bcondition=%?([\w.\-]+)", instr.attributes)
    if cond is None:
        return None
    instrs = list(computations.get(cond.group(1), []))
    for i in list(instrs):  # the compare is often inside a fusion of the condition
        for callee in re.findall(r"\bcalls=%?([\w.\-]+)", i.attributes):
            instrs += computations.get(callee, [])
    bound = _condition_bound(instrs)
    return None if bound is None else float(bound)


# Ops that pass a branch index through unchanged in value.
_PASS_THROUGH = {"convert", "bitcast", "reshape", "copy", "bitcast-convert"}


def _constant_values(instr: Instruction) -> list[int] | None:
    """The integers of a 1-D integer or pred constant: '{0, 1, 0}' -> [0, 1, 0]."""
    if instr.opcode != "constant" or not re.match(r"(pred|[su]\d+)\[\d+\]", instr.shape):
        return None
    text = instr.raw_operands.strip()
    if not (text.startswith("{") and text.endswith("}")):
        return None
    words = [w.strip() for w in text[1:-1].split(",") if w.strip()]
    table = {"true": 1, "false": 0}
    try:
        return [table[w] if w in table else int(w) for w in words]
    except ValueError:
        return None


def _trace(
    name: str,
    computation: str,
    computations: dict[str, list[Instruction]],
    frames: list[tuple[str, Instruction]],
) -> tuple[Instruction, str] | None:
    """The instruction that makes the value `name`, looking through ops that
    pass it on unchanged and through fusions (into the fused root, and from a
    fused parameter back to the fusion's operand); with the computation it
    is in. `frames` holds the fusions entered and not yet left."""
    by_name = {i.name: i for i in computations.get(computation, [])}
    node = by_name.get(name)
    while node is not None:
        if node.opcode in _PASS_THROUGH:
            node = by_name.get(_operand_names(node)[0])
        elif node.opcode == "fusion" and (
            callee := re.search(r"\bcalls=%?([\w.\-]+)", node.attributes)
        ):
            frames.append((computation, node))
            computation = callee.group(1)
            by_name = {i.name: i for i in computations.get(computation, [])}
            node = computations[computation][-1] if computations.get(computation) else None
        elif node.opcode == "parameter" and frames:
            computation, fusion = frames.pop()
            by_name = {i.name: i for i in computations[computation]}
            node = by_name.get(_operand_names(fusion)[int(node.raw_operands)])
        else:
            return node, computation
    return None


def _branch_frequencies(
    instr: Instruction,
    computation: str,
    computations: dict[str, list[Instruction]],
    loops: dict[str, tuple[str, Instruction]],
) -> list[float] | None:
    """The fraction of a loop's steps that take each branch of `instr`, where
    the branch index is a step's element of a constant (a scan over a static
    schedule: the encoder's local/global flags), held in the loop body or
    carried into it; None where the index cannot be traced to one, or the
    constant is not one element per step."""
    branches = _BRANCHES.search(instr.attributes)
    if branches is None or computation not in loops:
        return None
    n = len([b for b in branches.group(1).split(",") if b.strip()])
    frames: list[tuple[str, Instruction]] = []
    found = _trace(_operand_names(instr)[0], computation, computations, frames)
    if found is None or found[0].opcode != "dynamic-slice":
        return None
    found = _trace(_operand_names(found[0])[0], found[1], computations, frames)
    if found is not None and found[0].opcode == "get-tuple-element" and found[1] in loops:
        # Carried by the loop: the loop's initial tuple holds it.
        caller, loop = loops[found[1]]
        element = re.search(r"index=(\d+)", found[0].attributes)
        init = _trace(_operand_names(loop)[0], caller, computations, [])
        if element is None or init is None or init[0].opcode != "tuple":
            return None
        operands = _operand_names(init[0])
        if int(element.group(1)) >= len(operands):
            return None
        found = _trace(operands[int(element.group(1))], caller, computations, [])
    values = None if found is None else _constant_values(found[0])
    if not values or len(values) != _trip_count(loops[computation][1], computations):
        return None
    # Out-of-range indices run the last branch, as XLA's conditional does.
    picks = [v if 0 <= v < n else n - 1 for v in values]
    return [picks.count(b) / len(picks) for b in range(n)]


def _callees(
    instr: Instruction,
    computations: dict[str, list[Instruction]],
    frequencies: list[float] | None = None,
) -> Iterator[tuple[str, float]]:
    """(computation, runs per run of `instr`); a conditional's branches by
    `frequencies` where known, else 1 / (number of branches) each."""
    trip = _trip_count(instr, computations) if instr.opcode == "while" else None
    times = trip or 1.0
    for key, name in _CALLS.findall(instr.attributes):
        yield name, times if key in ("body", "condition") else 1.0
    branches = _BRANCHES.search(instr.attributes)
    if branches:
        names = [b.strip().lstrip("%") for b in branches.group(1).split(",") if b.strip()]
        for b, name in enumerate(names):
            yield name, frequencies[b] if frequencies else 1.0 / len(names)


def weights(computations: dict[str, list[Instruction]]) -> tuple[dict[str, float], set[str]]:
    """Runs of each computation per run of the entry, and the fused computations."""
    runs: dict[str, float] = defaultdict(float)
    fused: set[str] = set()
    runs["ENTRY"] = 1.0
    edges: dict[str, list[tuple[str, float]]] = {}
    loops = {  # a while body -> (its caller, the while)
        body.group(1): (caller, instr)
        for caller, instrs in computations.items()
        for instr in instrs
        if instr.opcode == "while" and (body := re.search(r"\bbody=%?([\w.\-]+)", instr.attributes))
    }
    for name, instrs in computations.items():
        out = []
        for instr in instrs:
            frequencies = None
            if instr.opcode == "conditional":
                frequencies = _branch_frequencies(instr, name, computations, loops)
            callees = list(_callees(instr, computations, frequencies))
            if instr.opcode == "conditional" and not _BRANCHES.search(instr.attributes):
                callees = [(c, 0.5) for c, _ in callees]
            if instr.opcode == "fusion":
                fused.update(c for c, _ in callees)
            out.extend(callees)
        edges[name] = out
    pending: dict[str, int] = defaultdict(int)  # callers not yet ordered
    for callees in edges.values():
        for c, _ in callees:
            pending[c] += 1
    # Kahn's order from the entry (the call graph is a DAG): callers first.
    queue, order = ["ENTRY"], []
    while queue:
        name = queue.pop()
        order.append(name)
        for c, _ in edges.get(name, []):
            pending[c] -= 1
            if pending[c] == 0:
                queue.append(c)
    for name in order:
        for c, w in edges.get(name, []):
            runs[c] += runs[name] * w
    # Fused computations inherit: a computation called by a fusion is fused too.
    for name in order:
        if name in fused:
            fused.update(c for c, _ in edges.get(name, []))
    return dict(runs), fused


def _dims(attrs: str, key: str) -> tuple[int, ...]:
    m = re.search(rf"{key}=\{{([\d,]*)\}}", attrs)
    return tuple(int(d) for d in m.group(1).split(",") if d) if m else ()


def _dot_flops(instr: Instruction) -> float:
    out = arrays(instr.shape)
    lhs = arrays(instr.operands)
    if not out or not lhs:
        return 0.0
    contracted = math.prod(lhs[0][1][d] for d in _dims(instr.attributes, "lhs_contracting_dims"))
    return 2.0 * math.prod(out[0][1]) * contracted


def _window(attrs: str, key: str, n: int, default: int) -> list[int]:
    m = re.search(rf"\b{key}=([-\d_x]+)", attrs)
    if m is None:
        return [default] * n
    return [int(v) for v in m.group(1).split("x")]


def _mean_taps(
    length: int, size: int, lo: int, hi: int, stride: int, ldil: int, rdil: int
) -> float:
    """Kernel taps per output position that land on real (not padding, not
    dilation-hole) input along one spatial dimension."""
    span = (length - 1) * ldil + 1
    out = (span + lo + hi - ((size - 1) * rdil + 1)) // stride + 1
    if out < 1:
        return 0.0
    pos = np.arange(out)[:, None] * stride + np.arange(size)[None, :] * rdil - lo
    real = (pos >= 0) & (pos < span) & (pos % ldil == 0)
    return float(real.sum()) / out


def _conv_flops(instr: Instruction) -> float:
    """2 x output elements x (input features per group x kernel taps on real
    input). XLA:TPU writes many dots as convolutions whose window slides over a
    padded size-1 dimension (a broadcast): only one of its taps is real, so
    taps are counted where they land on input, not over the window."""
    out, ins = arrays(instr.shape), arrays(instr.operands)
    labels = re.search(r"dim_labels=(\w+)_(\w+)->(\w+)", instr.attributes)
    if not out or len(ins) < 2 or labels is None:
        return 0.0
    lhs_labels, kernel_labels = labels.group(1), labels.group(2)
    lhs, kernel = ins[0][1], ins[1][1]
    spatial = sorted(c for c in lhs_labels if c.isdigit())
    n = len(spatial)
    size = _window(instr.attributes, "size", n, 1)
    pads = re.search(r"\bpad=([-\d_x]+)", instr.attributes)
    pad = (
        [tuple(int(v) for v in p.split("_")) for p in pads.group(1).split("x")]
        if pads
        else [(0, 0)] * n
    )
    stride = _window(instr.attributes, "stride", n, 1)
    ldil = _window(instr.attributes, "lhs_dilate", n, 1)
    rdil = _window(instr.attributes, "rhs_dilate", n, 1)
    taps = 1.0
    for i, d in enumerate(spatial):
        length = lhs[lhs_labels.index(d)]
        taps *= _mean_taps(length, size[i], *pad[i], stride[i], ldil[i], rdil[i])
    features = kernel[kernel_labels.index("i")] if "i" in kernel_labels else 1
    return 2.0 * math.prod(out[0][1]) * features * taps


# Pallas TPU attention kernels that carry no cost estimate, counted from their
# shapes: FLOPs per (B, H, Lq, Lk, D), 2 per multiply-add of the matmuls each
# runs. Forward: S = QK^T, O = PV. Flash's backward is two kernels (dK/dV: S,
# dV = P^T dO, dP = dO V^T, dK = dS^T Q; dQ: S, dP, dQ = dS K); splash's fused
# dkv kernel also computes dQ (its outputs include the (B, kv blocks, H, Lq,
# D) partial dQ), its unfused one does not.
_KERNEL_FLOPS = {
    "flash_mha_bwd_dkv": 8.0,
    "flash_mha_bwd_dq": 6.0,
    "splash_mha_fwd": 4.0,
    "splash_mha_dq": 6.0,
    "splash_mha_dkv": 8.0,
}
_FUSED_DQ = 2.0  # splash's fused dkv kernel: dQ = dS K on top of the dK/dV kernel


def _custom_flops(instr: Instruction) -> float:
    m = re.search(r'"flops"\s*:\s*"?(\d+)', instr.attributes)
    if m:
        return float(m.group(1))
    for prefix, per in _KERNEL_FLOPS.items():
        if not instr.name.startswith(prefix):
            continue
        # q and k are the first two float operands, (B, H, L, D), or (H, L, D)
        # where XLA dropped a batch of one.
        shapes = [d for t, d in arrays(instr.operands) if t.startswith(("f", "bf")) and len(d) >= 3]
        if len(shapes) < 2 or len(shapes[0]) != len(shapes[1]) or len(shapes[0]) > 4:
            return 0.0
        (b, h, lq, d), lk = (1,) * (4 - len(shapes[0])) + shapes[0], shapes[1][-2]
        if prefix == "splash_mha_dkv" and any(len(d) == 5 for _, d in arrays(instr.shape)):
            per += _FUSED_DQ
        return per * b * h * lq * lk * d
    return 0.0


@dataclasses.dataclass
class Analysis:
    flops: float
    collectives: dict[str, dict[str, float]]  # kind -> {count, bytes}
    collectives_by_axes: dict[str, dict[str, float]]  # "data+fsdp" -> {count, bytes}
    custom_calls: list[str]  # distinct custom-call targets
    buffers: list[tuple[str, tuple[int, ...]]]  # materialised arrays (dtype, dims), distinct
    hbm_bytes: float  # operands read + results written by unfused instructions
    unknown_trip_counts: int  # while loops without a known trip count (counted once)

    def largest_square(self) -> int:
        """The largest n of a materialised floating-point (..., n, n) array (an
        attention score buffer has this shape), 0 if none."""
        return max(
            (d[-1] for t, d in self.buffers if t[0] in "fb" and len(d) >= 2 and d[-1] == d[-2]),
            default=0,
        )


_MESH_GROUPS = re.compile(r"replica_groups=mesh\[([^\]]*)\]\s*\{([^}]*)\}")


def _replica_groups(attrs: str) -> list[list[int]] | None:
    """A collective's device groups, from any of HLO's spellings: explicit
    lists, iota tiles (`[2,4]<=[8]`, `[4,2]<=[2,4]T(1,0)`), mesh axes
    (`mesh['axis_0'=2,'axis_1'=4] {'axis_1'}`: devices in row-major order over
    those sizes, grouped along the named axes), or a permute's pairs."""
    m = _MESH_GROUPS.search(attrs)
    if m:
        sizes = [int(s) for s in re.findall(r"'axis_\d+'=(\d+)", m.group(1))]
        used = {int(i) for i in re.findall(r"'axis_(\d+)'", m.group(2))}
        ids = np.arange(math.prod(sizes)).reshape(sizes)
        axes = [i for i in range(len(sizes)) if i in used]
        rest = [i for i in range(len(sizes)) if i not in used]
        size = math.prod(sizes[i] for i in axes)
        return ids.transpose(rest + axes).reshape(-1, size).tolist()
    m = re.search(r"replica_groups=\{((?:\{[\d,]*\},?)*)\}", attrs)
    if m:
        groups = re.findall(r"\{([\d,]*)\}", m.group(1))
        return [[int(x) for x in g.split(",") if x] for g in groups]
    m = re.search(r"replica_groups=\[([\d,]+)\]<=\[([\d,]+)\](?:T\(([\d,]+)\))?", attrs)
    if m:
        shape = [int(x) for x in m.group(1).split(",")]
        dims = [int(x) for x in m.group(2).split(",")]
        ids = np.arange(math.prod(dims)).reshape(dims)
        if m.group(3):
            ids = ids.transpose([int(x) for x in m.group(3).split(",")])
        return ids.reshape(shape).tolist()
    m = re.search(r"source_target_pairs=\{((?:\{\d+,\d+\},?)*)\}", attrs)
    if m:
        return [[int(a), int(b)] for a, b in re.findall(r"\{(\d+),(\d+)\}", m.group(1))]
    return None


def mesh_axes_of(groups: Sequence[Sequence[int]], mesh_shape: dict[str, int], permute: bool) -> str:
    """The mesh axes a collective's groups span ('data+fsdp'), '?' if none fits.
    Device ids are positions in the mesh's flattened device array."""
    names = list(mesh_shape)
    sizes = [mesh_shape[n] for n in names]
    coords = np.stack(np.unravel_index(np.arange(math.prod(sizes)), sizes), -1)
    if permute:
        varying = set()
        for a, b in groups:
            if a < len(coords) and b < len(coords):
                varying |= {names[i] for i in np.nonzero(coords[a] != coords[b])[0]}
        return "+".join(n for n in names if n in varying) or "?"
    want = {frozenset(g) for g in groups if len(g) > 1}
    if not want:
        return "none"
    live = [n for n, s in zip(names, sizes, strict=True) if s > 1]
    for r in range(1, len(live) + 1):
        for axes in itertools.combinations(live, r):
            keep = [i for i, n in enumerate(names) if n not in axes]
            found: dict[tuple[int, ...], set[int]] = defaultdict(set)
            for i, c in enumerate(coords):
                found[tuple(c[keep])].add(i)
            if {frozenset(s) for s in found.values()} == want:
                return "+".join(axes)
    return "?"


def _operand_names(instr: Instruction) -> list[str]:
    names = []
    for operand in _top_level_split(re.sub(r"/\*.*?\*/", "", instr.raw_operands)):
        m = re.search(r"%?([\w.\-]+)\s*$", operand.strip())
        names.append(m.group(1) if m else "")
    return names


def _read_of_param(
    body: list[Instruction],
    index: int,
    full: float,
    computations: dict[str, list[Instruction]],
    depth: int = 0,
) -> float:
    """Bytes a fused computation reads of its parameter `index` (whole: `full`):
    only the slices where every use is a dynamic-slice (or, inside a nested
    fusion, such a use there), none where it is updated in place."""
    name = next(
        (i.name for i in body if i.opcode == "parameter" and i.operands.strip() == str(index)),
        None,
    )
    uses = [i for i in body if name is not None and name in _operand_names(i)]
    if not uses or depth > 4:
        return full
    read = 0.0
    for use in uses:
        if use.opcode == "dynamic-slice":
            read += nbytes(use.shape)
        elif use.opcode == "dynamic-update-slice" and _operand_names(use)[0] == name:
            continue  # updated in place
        elif use.opcode == "fusion":
            callee = re.search(r"\bcalls=%?([\w.\-]+)", use.attributes)
            inner = computations.get(callee.group(1), []) if callee else []
            position = _operand_names(use).index(name)
            read += _read_of_param(inner, position, full, computations, depth + 1)
        else:
            return full
    return min(read, full)


def _fused_traffic(instr: Instruction, computations: dict[str, list[Instruction]]) -> float:
    """Bytes a fusion moves: each operand read whole, except one the fused
    computation only slices (a scan step's layer of stacked parameters or
    residuals: the slice is read) or updates in place, and the result
    written whole, except an in-place dynamic-update-slice (the update is)."""
    callee = re.search(r"\bcalls=%?([\w.\-]+)", instr.attributes)
    body = computations.get(callee.group(1), []) if callee else []
    if not body:
        return nbytes(instr.shape) + nbytes(instr.operands)
    shapes = re.findall(r"\S+\[[\d,]*\]\S*", instr.operands)
    read = sum(
        _read_of_param(body, index, nbytes(shape), computations)
        for index, shape in enumerate(shapes)
    )
    root = body[-1]
    written = nbytes(instr.shape)
    if root.opcode == "dynamic-update-slice":
        update = _operand_names(root)[1:2]
        written = next((nbytes(i.shape) for i in body if update and i.name == update[0]), written)
    return read + written


def analyse(text: str, mesh_shape: dict[str, int] | None = None) -> Analysis:
    computations = parse(text)
    runs, fused = weights(computations)
    flops = 0.0
    collectives: dict[str, dict[str, float]] = {
        k: {"count": 0.0, "bytes": 0.0} for k in dict.fromkeys(KINDS.values())
    }
    by_axes: dict[str, dict[str, float]] = defaultdict(lambda: {"count": 0.0, "bytes": 0.0})
    custom: list[str] = []
    buffers: set[tuple[str, tuple[int, ...]]] = set()
    traffic = 0.0
    unknown = 0
    for name, instrs in computations.items():
        w = runs.get(name, 0.0)
        if w == 0.0:
            continue
        for instr in instrs:
            op = instr.opcode
            if op == "dot":
                flops += w * _dot_flops(instr)
            elif op == "convolution":
                flops += w * _conv_flops(instr)
            elif op == "custom-call":
                flops += w * _custom_flops(instr)
                target = re.search(r'custom_call_target="([^"]+)"', instr.attributes)
                if target and target.group(1) not in custom:
                    custom.append(target.group(1))
            elif op == "while" and _trip_count(instr, computations) is None:
                unknown += 1
            if op in KINDS:
                size = max(nbytes(instr.shape), nbytes(instr.operands))
                if op.endswith("-start"):  # a tuple of (operands, results)
                    size = max((_BYTES.get(t, 1) * math.prod(d) for t, d in arrays(instr.shape)),
                               default=0.0)  # fmt: skip
                kind = KINDS[op]
                collectives[kind]["count"] += w
                collectives[kind]["bytes"] += w * size
                if mesh_shape:
                    groups = _replica_groups(instr.attributes)
                    permute = kind == "permute"
                    axes = "?" if groups is None else mesh_axes_of(groups, mesh_shape, permute)
                    by_axes[f"{kind} over {axes}"]["count"] += w
                    by_axes[f"{kind} over {axes}"]["bytes"] += w * size
            if name not in fused and op not in _NO_TRAFFIC:
                buffers.update(arrays(instr.shape))
                if op == "fusion":
                    traffic += w * _fused_traffic(instr, computations)
                else:
                    traffic += w * (nbytes(instr.shape) + nbytes(instr.operands))
    return Analysis(
        flops=flops,
        collectives=collectives,
        collectives_by_axes=dict(by_axes),
        custom_calls=custom,
        buffers=sorted(buffers),
        hbm_bytes=traffic,
        unknown_trip_counts=unknown,
    )
