"""`nbs export --format onnx`: the file runs in onnxruntime in a fresh interpreter
(no jax, no nbs_jax) and equals the JAX forward pass; fp16, fixed batch, errors."""

import contextlib
import io
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import EXPORT_NATIVE

pytest.importorskip("jax2onnx")
onnx = pytest.importorskip("onnx")
pytest.importorskip("onnxruntime")

from nbs_jax.cli import main  # noqa: E402
from nbs_jax.errors import InputError  # noqa: E402
from nbs_jax.inference import onnx_export  # noqa: E402
from nbs_jax.inference.predictor import model_forward  # noqa: E402
from nbs_jax.model.pos_embed import fixed_grids, resample_grid  # noqa: E402

NATIVE = EXPORT_NATIVE


@pytest.fixture(scope="module")
def fp32_file(tiny_checkpoint, tmp_path_factory):
    """`nbs export --format onnx --verify`, dynamic batch, and what it printed."""
    out = tmp_path_factory.mktemp("onnx") / "model.onnx"
    argv = ["export", "--checkpoint", str(tiny_checkpoint[0]), "--format", "onnx", "-o", str(out),
            "--verify"]  # fmt: skip
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        assert main(argv) == 0
    return out, printed.getvalue()


def live(config, params, left, right, dtype=None):
    return np.asarray(jax.jit(model_forward(config, dtype=dtype))(params, left, right))


def pairs(n, seed=1):
    return np.random.default_rng(seed).uniform(0, 1, (2, n, *NATIVE, 3)).astype(np.float32)


@pytest.mark.slow  # pays for the first conversion (the fixture): ~15 s on 2 cores
def test_onnx_runs_in_a_fresh_interpreter_and_equals_jax(tiny_checkpoint, fp32_file, tmp_path):
    """onnxruntime alone, in a new process, at batch 1 and 3 of one file."""
    _, config, params = tiny_checkpoint
    path, _ = fp32_file
    inputs = {n: pairs(n, seed=n) for n in (1, 3)}
    for n, (left, right) in inputs.items():
        np.save(tmp_path / f"left{n}.npy", left)
        np.save(tmp_path / f"right{n}.npy", right)
    script = f"""
import sys
import numpy as np
import onnxruntime as ort
session = ort.InferenceSession({str(path)!r}, providers=["CPUExecutionProvider"])
print([(i.name, i.shape) for i in session.get_inputs()], session.get_outputs()[0].name)
root = {str(tmp_path)!r}
for n in (1, 3):
    feed = {{side: np.load(f"{{root}}/{{side}}{{n}}.npy") for side in ("left", "right")}}
    np.save(f"{{root}}/out{{n}}.npy", session.run(["disparity"], feed)[0])
print(sorted(m for m in sys.modules if m.split(".")[0] in ("jax", "nbs_jax", "flax")))
"""
    run = subprocess.run(
        [sys.executable, "-c", script], capture_output=True, text=True, check=True, timeout=300
    )
    signature, modules = run.stdout.strip().splitlines()
    assert modules == "[]"  # neither jax nor the training code was needed
    dims = "['batch', 28, 42, 3]"
    assert signature == f"[('left', {dims}), ('right', {dims})] disparity"
    for n, (left, right) in inputs.items():
        got = np.load(tmp_path / f"out{n}.npy")
        expected = live(config, params, left, right)
        assert got.shape == (n, *NATIVE) and got.dtype == np.float32
        assert np.abs(got - expected).max() <= 1e-4  # the bound, in pixels
        assert np.abs(expected[:, :, 1:] - expected[:, :, :-1]).max() > 0.1  # not a flat map


def test_verify_flag_and_metadata(tiny_checkpoint, fp32_file):
    path, printed = fp32_file
    diff = float(printed.split("max abs diff ")[1].split(" px")[0])
    assert 0 <= diff <= 1e-4, printed
    meta = onnx_export.onnx_metadata(path)
    assert meta["format"] == onnx_export.FORMAT and meta["dtype"] == "fp32"
    assert (meta["height"], meta["width"], meta["batch"]) == ("28", "42", "batch")
    assert meta["checkpoint"] == str(tiny_checkpoint[0].resolve())
    assert '"size": "test"' in meta["config"]


def test_the_positional_grid_is_a_constant_of_the_graph(tiny_checkpoint, fp32_file):
    """No resize in the graph, and the 8x8 learned grid is not in it: the export
    holds the grid resampled to the 2x3 token grid."""
    _, config, params = tiny_checkpoint
    model = onnx.load(str(fp32_file[0]))
    assert not {"Resize", "Loop", "Scan"} & {n.op_type for n in model.graph.node}
    shapes = [tuple(i.dims) for i in model.graph.initializer]
    width = params["encoder"]["pos_embed"].shape[-1]
    assert (8, 8, width) not in shapes
    grid = onnx_export.fixed_pos_grid(config, params, NATIVE)[(2, 3)]
    assert grid.shape == (2, 3, width)
    with fixed_grids({(2, 3): grid + 1}):  # the grid it is handed is what the model gets
        np.testing.assert_allclose(resample_grid(params["encoder"]["pos_embed"], (2, 3)), grid + 1)
    np.testing.assert_allclose(resample_grid(params["encoder"]["pos_embed"], (2, 3)), grid)


def test_products_are_matmuls_not_einsums(fp32_file):
    """Every dot_general/einsum of the model is a MatMul or Gemm: onnxruntime runs the
    projections' broadcast Einsum ~7x slower, and TensorRT's Einsum has no ellipsis."""
    ops = [n.op_type for n in onnx.load(str(fp32_file[0])).graph.node]
    assert "Einsum" not in ops
    # Per block: q, k, v, out, fc1, fc2 and the two attention products; the patch embed.
    assert ops.count("MatMul") + ops.count("Gemm") >= 4 * 8 + 1


def test_with_matmuls_keeps_every_product():
    """The jaxpr rewrite: the model's contractions, others with several batch, free
    and contracted dims, nested jits and a symbolic batch, give the same values."""
    rng = np.random.default_rng(0)
    a = rng.normal(size=(2, 5, 3, 4)).astype(np.float32)
    b = rng.normal(size=(4, 3, 6)).astype(np.float32)
    c = rng.normal(size=(2, 3, 5, 4)).astype(np.float32)
    cases = [
        ("...d,dhk->...hk", a[:, :, 0], b),  # q/k/v projection
        ("...hk,hkd->...d", a, b.transpose(1, 0, 2)),  # output projection
        ("bqhd,bkhd->bhqk", a, a),  # attention scores
        ("bnqk,bnkd->bnqd", rng.normal(size=(2, 3, 5, 5)).astype(np.float32), c),
        ("nhpc,pcd->nhd", a, rng.normal(size=(3, 4, 7)).astype(np.float32)),  # patch embed
        ("bqhd,hd->bqh", a, a[0, 0]),  # contract two dims, free ones on one side only
    ]
    for equation, x, y in cases:
        fn = jax.jit(lambda x, y, eq=equation: jnp.einsum(eq, x, y) + 1)
        got = onnx_export.with_matmuls(fn)(x, y)
        np.testing.assert_allclose(got, jnp.einsum(equation, x, y) + 1, rtol=1e-5, atol=1e-5)
        jaxpr = jax.make_jaxpr(onnx_export.with_matmuls(fn))(x, y)
        dots = [e for e in jaxpr.eqns if e.primitive.name == "dot_general"]
        for eqn in dots:  # batch dims leading, one contracted and one free dim per side
            (lc, rc), (lb, rb) = eqn.params["dimension_numbers"]
            nb = len(lb)
            assert tuple(lb) == tuple(rb) == tuple(range(nb)), equation
            assert (tuple(lc), tuple(rc)) == ((nb + 1,), (nb,)), equation
    batch = jax.export.symbolic_shape("batch")[0]
    spec = jax.ShapeDtypeStruct((batch, 5, 3, 4), jnp.float32)
    projection = onnx_export.with_matmuls(lambda x: jnp.einsum(cases[1][0], x, cases[1][2]))
    assert jax.eval_shape(projection, spec).shape == (batch, 5, 6)


def test_fp16_has_half_size_weights_and_matches_fp16_jax(tiny_checkpoint, fp32_file, tmp_path):
    _, config, params = tiny_checkpoint
    path = onnx_export.export_onnx(config, params, tmp_path / "fp16.onnx", dtype="fp16")[0]
    model = onnx.load(str(path))
    biggest = max(model.graph.initializer, key=lambda i: int(np.prod(i.dims)))
    assert biggest.data_type == onnx.TensorProto.FLOAT16
    assert not any(n.op_type == "Cast" and n.input[0] in {i.name for i in model.graph.initializer}
                   for n in model.graph.node)  # fmt: skip
    assert path.stat().st_size < 0.75 * fp32_file[0].stat().st_size
    diffs = onnx_export.verify(path, config, params)
    # fp16 rounds at ~1e-3 relative and the output is W * sigmoid: a few hundredths
    # of a pixel at W = 42. Measured: 0.029 vs fp16 JAX, 0.022 vs fp32.
    assert diffs["jax"] < 0.1 and diffs["jax_fp32"] < 0.1, diffs
    session = onnx_export.ort_session(path)
    left, right = pairs(2, seed=4)
    out = session.run(["disparity"], {"left": left, "right": right})[0]
    assert out.dtype == np.float32  # float32 in and out, fp16 inside


def test_fixed_batch(tiny_checkpoint, tmp_path):
    _, config, params = tiny_checkpoint
    path = onnx_export.export_onnx(config, params, tmp_path / "b2.onnx", batch=2, opset=20)[0]
    model = onnx.load(str(path))
    dims = [d.dim_value for d in model.graph.input[0].type.tensor_type.shape.dim]
    assert dims == [2, *NATIVE, 3] and model.opset_import[0].version == 20
    assert onnx_export.verify(path, config, params)["jax"] <= 1e-4


def test_bad_options_are_refused(tiny_checkpoint, tmp_path, capsys):
    root, config, params = tiny_checkpoint
    base = ["export", "--checkpoint", str(root), "-o", str(tmp_path / "x.onnx")]
    cases = {
        ("--format", "onnx", "--dtype", "bf16"): "fp32 or fp16",
        ("--format", "onnx", "--weights", "separate"): "--weights apply to --format stablehlo",
        ("--format", "onnx", "--attention", "blocked"): "--attention apply",
        ("--format", "onnx", "--resolution", "30x42"): "multiple of the patch size",
        ("--format", "onnx", "--batch", "0"): "at least 1",
        ("--opset", "17"): "--opset applies to --format onnx",
    }
    for extra, message in cases.items():
        assert main([*base, *extra]) == 2, extra
        assert message in capsys.readouterr().err, extra
    assert not (tmp_path / "x.onnx").exists()
    with pytest.raises(InputError, match="not an nbs ONNX export"):
        plain = onnx.helper.make_model(onnx.helper.make_graph([], "g", [], []))
        onnx.save_model(plain, str(tmp_path / "plain.onnx"))
        onnx_export.verify(tmp_path / "plain.onnx", config, params)
