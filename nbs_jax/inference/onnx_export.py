"""`nbs export --format onnx`: the forward pass as an ONNX graph, through jax2onnx.

    nbs export --checkpoint DIR --format onnx -o model.onnx [--dtype fp16] [--verify]

The graph maps `left`, `right`: float32 (batch, H, W, 3) RGB in [0, 1] to
`disparity`: float32 (batch, H, W) in pixels of the left view. The batch is
dynamic (`batch`), or fixed with `batch=`; H and W are fixed, because the model
is resolution-specific (resizing to it is the caller's job, as for the
StableHLO bundle). The weights are initializers of the graph; with fp16 they
are stored as fp16 and the graph computes as the JAX model does with
`dtype=float16` (softmax and normalisation statistics in fp32), while its
inputs and output stay float32.

What the conversion needs from the model:

- the positional grid. The encoder resamples its learned grid to the token grid
  with antialiased bicubic interpolation in every forward pass; jax2onnx has no
  lowering for antialiased resizes. An export serves one resolution, so the
  resampled grid is a constant: it is computed once here, in JAX, and the graph
  holds the result (`nbs_jax.model.pos_embed.fixed_grids`).
- the products. Every dot_general and einsum is rewritten, on the jaxpr, into
  a (batched) matrix product (`with_matmuls`), which jax2onnx maps to MatMul.
  Left alone, the projections ('...d,dhk->...hk') and the patch embedding
  become ONNX Einsums with the weights broadcast to the activations' rank:
  ~7x slower in onnxruntime, and outside what TensorRT's Einsum accepts.
- attention. The graph uses the einsum ("xla") attention whatever kernel the
  checkpoint was trained with (they are the same function); runtimes such as
  TensorRT fuse the pattern themselves.

Everything else (convolutions, the DPT's 2-tap gather resizes, exact GELU,
LayerNorm) converts as it is. The default dtype is fp32 whatever the
checkpoint trained in (ONNX runtimes have few bf16 kernels). `verify` runs
the file in onnxruntime and returns the largest difference from the JAX
forward pass on random pairs.
"""

from __future__ import annotations

import contextlib
import functools
import json
import logging
import math
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.extend import core as jex_core

from nbs_jax.config import ConfigDict, config_to_dict, model_only_config, parse_resolution
from nbs_jax.errors import ConfigError, InputError
from nbs_jax.inference.predictor import check_resolution, model_forward
from nbs_jax.model.pos_embed import fixed_grids, resample_grid
from nbs_jax.storage import run_path

FORMAT = "nbs-onnx/1"
DTYPES = {"fp32": jnp.float32, "float32": jnp.float32, "fp16": jnp.float16, "float16": jnp.float16}
DEFAULT_OPSET = 17  # Gelu/LayerNormalization are decomposed; TensorRT 8.6+ reads opset 17
INPUT_NAMES = ("left", "right")
OUTPUT_NAME = "disparity"
BATCH_DIM = "batch"
PROTOBUF_LIMIT = 2**31 - 1  # larger models keep their weights in <name>.onnx.data
# While it converts, jax2onnx replaces jnp.einsum by a primitive of this name that
# it lowers to an ONNX Einsum; we expand it with the real jnp.einsum (taken here,
# at import, before any conversion patches it) into dot_generals instead.
JAX2ONNX_EINSUM = "jax.numpy.einsum"
_JNP_EINSUM = jnp.einsum


def _require_converter() -> Any:
    try:
        import jax2onnx
    except ImportError as e:
        raise ConfigError(
            "ONNX export needs jax2onnx, onnx and onnxruntime: pip install -e '.[onnx]'"
        ) from e
    return jax2onnx


def _dtype_name(dtype: str | None) -> str:
    name = dtype or "fp32"
    if name not in DTYPES:
        raise ConfigError(f"ONNX export supports --dtype fp32 or fp16, got {name!r}")
    return "fp16" if DTYPES[name] == jnp.float16 else "fp32"


@contextlib.contextmanager
def _quiet_converter() -> Iterator[None]:
    """jax2onnx's IR serializer warns once per shape tensor whose type it left
    unset (hundreds of lines for a ViT-L); the graph is right without them."""
    logger = logging.getLogger("onnx_ir")
    level = logger.level
    logger.setLevel(logging.ERROR)
    try:
        yield
    finally:
        logger.setLevel(level)


def _as_matmul(
    lhs: jax.Array,
    rhs: jax.Array,
    *,
    dimension_numbers,
    precision=None,
    preferred_element_type=None,
    **_: Any,
) -> jax.Array:
    """`lax.dot_general` as one (batched) matrix product: batch dims first, then
    the free dims of each side merged into one, and the contracted dims into one.

    jax2onnx lowers that form to MatMul. Any other (a projection
    '...d,dhk->...hk', the patch embedding) it lowers to an Einsum with the
    weight broadcast to the activations' rank, which onnxruntime runs ~7x
    slower and TensorRT may refuse (its Einsum has no ellipsis).
    """
    (lc, rc), (lb, rb) = dimension_numbers
    lfree = [i for i in range(lhs.ndim) if i not in lc and i not in lb]
    rfree = [i for i in range(rhs.ndim) if i not in rc and i not in rb]
    batch = tuple(lhs.shape[i] for i in lb)
    lf, rf = tuple(lhs.shape[i] for i in lfree), tuple(rhs.shape[i] for i in rfree)
    k = math.prod(lhs.shape[i] for i in lc)
    # Without batch dims, a unit one: jax2onnx lowers the 2-D form to a Gemm whose
    # zero bias it makes fp32 whatever the operands' dtype (invalid for fp16).
    unit = () if batch else (1,)
    lhs = jax.lax.transpose(lhs, (*lb, *lfree, *lc)).reshape(*batch, *unit, math.prod(lf), k)
    rhs = jax.lax.transpose(rhs, (*rb, *rc, *rfree)).reshape(*batch, *unit, k, math.prod(rf))
    nb = len(batch) + len(unit)
    # The product in the operands' dtype, then cast: ONNX's MatMul/Gemm have one type
    # for inputs and output (an fp16 product accumulating to fp32 has no ONNX form).
    out = jax.lax.dot_general(
        lhs, rhs, (((nb + 1,), (nb,)), (tuple(range(nb)), tuple(range(nb)))),
        precision=precision,
    )  # fmt: skip
    out = out.reshape(*batch, *lf, *rf)
    return out if preferred_element_type is None else out.astype(preferred_element_type)


def _eval_with_matmuls(jaxpr: Any, consts: Sequence[Any], *args: Any) -> list[Any]:
    """Evaluates `jaxpr` (inlining nested jits) with every dot_general, and every
    einsum, as `_as_matmul`; anything else is bound as it is."""
    env: dict[Any, Any] = {}

    def read(var: Any) -> Any:
        return var.val if isinstance(var, jex_core.Literal) else env[var]

    env.update(zip(jaxpr.constvars, consts, strict=True))
    env.update(zip(jaxpr.invars, args, strict=True))
    for eqn in jaxpr.eqns:
        invals = [read(v) for v in eqn.invars]
        if eqn.primitive.name == "dot_general":
            outvals = [_as_matmul(*invals, **eqn.params)]
        elif eqn.primitive.name == JAX2ONNX_EINSUM:  # jax2onnx's stand-in for jnp.einsum
            equation = eqn.params["equation"]
            inner = jax.make_jaxpr(lambda *xs, eq=equation: _JNP_EINSUM(eq, *xs))(*invals)
            outvals = _eval_with_matmuls(inner.jaxpr, inner.consts, *invals)
        elif eqn.primitive.name in ("jit", "pjit"):
            inner = eqn.params["jaxpr"]
            outvals = _eval_with_matmuls(inner.jaxpr, inner.consts, *invals)
        else:
            outvals = eqn.primitive.bind(*invals, **eqn.primitive.get_bind_params(eqn.params))
            outvals = outvals if eqn.primitive.multiple_results else [outvals]
        env.update(zip(eqn.outvars, outvals, strict=True))
    return [read(v) for v in jaxpr.outvars]


def with_matmuls(fn: Any) -> Any:
    """`fn` with its dot_generals and einsums in MatMul form (see `_as_matmul`),
    evaluated on the tracers it is called with; the same function."""

    def wrapped(*args: Any) -> Any:
        closed = jax.make_jaxpr(fn)(*args)
        out = _eval_with_matmuls(closed.jaxpr, closed.consts, *args)
        return out[0] if len(out) == 1 else tuple(out)

    return wrapped


def fixed_pos_grid(config: ConfigDict, params: Any, resolution: tuple[int, int]) -> dict:
    """{token grid: the positional grid resampled to it}, for `fixed_grids`."""
    p = config.model.patch_size
    grid = (resolution[0] // p, resolution[1] // p)
    if "pos_embed" not in params["encoder"]:  # model.absolute_pos=false: RoPE only
        return {}
    table = np.asarray(params["encoder"]["pos_embed"], np.float32)
    return {grid: np.asarray(resample_grid(jnp.asarray(table), grid), np.float32)}


def to_onnx_model(
    config: ConfigDict,
    params: Any,
    *,
    resolution: tuple[int, int] | str | None = None,
    dtype: str | None = None,
    batch: int | None = None,
    opset: int = DEFAULT_OPSET,
    metadata: dict[str, str] | None = None,
) -> Any:
    """The ONNX `ModelProto` of `(left, right) -> disparity` at `resolution`
    (default: the config's), batch dynamic unless `batch` is given."""
    jax2onnx = _require_converter()
    dtype = _dtype_name(dtype)
    h, w = check_resolution(resolution or tuple(config.resolution), config.model.patch_size)
    if batch is not None and batch < 1:
        raise ConfigError(f"--batch must be at least 1, got {batch}")
    forward = model_forward(config, dtype=dtype, attention="xla")
    pos_grid = fixed_pos_grid(config, params, (h, w))
    fn = with_matmuls(functools.partial(forward, jax.tree.map(jnp.asarray, params)))
    shape = (BATCH_DIM if batch is None else batch, h, w, 3)
    with fixed_grids(pos_grid), _quiet_converter():
        try:
            model = jax2onnx.to_onnx(
                fn,
                inputs=[shape, shape],  # float32
                model_name="nbs",
                opset=opset,
                input_names=list(INPUT_NAMES),
                output_names=[OUTPUT_NAME],
            )
        except NotImplementedError as e:  # a primitive jax2onnx cannot lower
            raise ConfigError(f"jax2onnx cannot convert this model (opset {opset}): {e}") from e
    fold_initializer_casts(model)
    info = {
        "format": FORMAT,
        "height": str(h),
        "width": str(w),
        "batch": BATCH_DIM if batch is None else str(batch),
        "dtype": dtype,
        "inputs": "left, right: float32 (batch, height, width, 3) RGB in [0, 1]",
        "output": "disparity: float32 (batch, height, width), pixels of the left view",
        "config": json.dumps(config_to_dict(model_only_config(config)), sort_keys=True),
        "jax_version": jax.__version__,
        "jax2onnx_version": getattr(jax2onnx, "__version__", "?"),
        **(metadata or {}),
    }
    for key, value in info.items():
        entry = model.metadata_props.add()
        entry.key, entry.value = key, value
    return model


def _consumed_names(graph: Any) -> set[str]:
    names = {o.name for o in graph.output}
    for node in graph.node:
        names.update(node.input)
        for attribute in node.attribute:  # Loop / If / Scan bodies
            for sub in [attribute.g, *attribute.graphs]:
                names |= _consumed_names(sub)
    return names


def fold_initializer_casts(model: Any) -> int:
    """Replaces every `Cast(initializer)` by the cast initializer; returns how many.

    With --dtype fp16 the JAX model keeps fp32 parameters and casts them where
    it uses them, so the graph holds fp32 weights behind Cast nodes. Folding
    stores them as fp16 (half the file) and is exact: both round to nearest.
    """
    import onnx
    from onnx import numpy_helper

    graph = model.graph
    initializers = {i.name: i for i in graph.initializer}
    folded = []
    for node in graph.node:
        if node.op_type != "Cast" or node.input[0] not in initializers:
            continue
        to = next(a.i for a in node.attribute if a.name == "to")
        value = numpy_helper.to_array(initializers[node.input[0]])
        value = value.astype(onnx.helper.tensor_dtype_to_np_dtype(to))
        graph.initializer.append(numpy_helper.from_array(value, name=node.output[0]))
        folded.append(node)
    for node in folded:
        graph.node.remove(node)
    used = _consumed_names(graph)
    for name, initializer in initializers.items():
        if name not in used:
            graph.initializer.remove(initializer)
    return len(folded)


def save_onnx(model: Any, path: str | Path) -> list[Path]:
    """Writes `model` to `path`, one file if protobuf allows it (< 2 GiB), else the
    weights go to `<name>.data` beside it. Returns the files written."""
    import onnx

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    data = path.with_name(path.name + ".data")
    data.unlink(missing_ok=True)  # a stale sidecar of an earlier, larger export
    if model.ByteSize() < PROTOBUF_LIMIT:
        onnx.save_model(model, str(path))
        return [path]
    onnx.save_model(
        model, str(path), save_as_external_data=True, all_tensors_to_one_file=True,
        location=data.name, size_threshold=1024,
    )  # fmt: skip
    return [path, data]


def onnx_metadata(path: str | Path) -> dict[str, str]:
    """The metadata an export stored in the file (format, height, width, dtype, ...)."""
    import onnx

    model = onnx.load(str(path), load_external_data=False)
    return {p.key: p.value for p in model.metadata_props}


def ort_session(path: str | Path, threads: int | None = None) -> Any:
    """An onnxruntime CPU session for `path`, with its warnings off (fp16 graphs
    log one per node it cannot constant-fold on the CPU)."""
    import onnxruntime as ort

    options = ort.SessionOptions()
    options.log_severity_level = 3
    if threads:
        options.intra_op_num_threads = threads
    return ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])


def verify(
    path: str | Path,
    config: ConfigDict,
    params: Any,
    *,
    batch: int = 2,
    seed: int = 0,
) -> dict[str, float]:
    """Max abs difference (pixels) between onnxruntime on `path` and the JAX
    forward pass, on `batch` random pairs at the file's resolution: `jax` against
    JAX at the export's dtype, for fp16 also `jax_fp32` against fp32 JAX, and
    `max_disparity`, the largest |disparity| JAX gave (fp32 resolves about 1e-7
    of it, and twelve or more layers add up a few such roundings)."""
    meta = onnx_metadata(path)
    if meta.get("format") != FORMAT:
        raise InputError(f"{path} is not an nbs ONNX export (format {meta.get('format')!r})")
    h, w, dtype = int(meta["height"]), int(meta["width"]), meta["dtype"]
    if meta["batch"] != BATCH_DIM:
        batch = int(meta["batch"])
    rng = np.random.default_rng(seed)
    left, right = rng.uniform(0, 1, (2, batch, h, w, 3)).astype(np.float32)
    got = ort_session(path).run([OUTPUT_NAME], {"left": left, "right": right})[0]
    diffs = {}
    for name, compute in (("jax", dtype), ("jax_fp32", "fp32")):
        if name == "jax_fp32" and dtype == "fp32":
            continue
        forward = jax.jit(model_forward(config, dtype=compute, attention="xla"))
        expected = np.asarray(forward(params, left, right))
        diffs[name] = float(np.abs(got.astype(np.float64) - expected).max())
    diffs["max_disparity"] = float(np.abs(expected).max())
    return diffs


def export_onnx(
    config: ConfigDict,
    params: Any,
    output: str | Path,
    *,
    resolution: str | tuple[int, int] | None = None,
    dtype: str | None = None,
    batch: int | None = None,
    opset: int = DEFAULT_OPSET,
    checkpoint: str | Path | None = None,
) -> list[Path]:
    """`to_onnx_model` written to `output` (see `save_onnx`); returns the files written."""
    hw = parse_resolution(resolution) if resolution is not None else tuple(config.resolution)
    source = {} if checkpoint is None else {"checkpoint": str(run_path(checkpoint))}
    model = to_onnx_model(
        config, params, resolution=hw, dtype=dtype, batch=batch, opset=opset, metadata=source
    )
    return save_onnx(model, output)
