"""`jax.export` bundles: the reloaded function equals the live one, with weights
embedded or separate, and the loader runs without nbs_jax."""

import json
import subprocess
import sys
import zipfile
from pathlib import Path

import jax
import numpy as np
import pytest
from helpers import EXPORT_NATIVE, random_params

from nbs_jax.cli import main
from nbs_jax.errors import ConfigError
from nbs_jax.inference import bundle_runner as loader
from nbs_jax.inference.predictor import model_forward
from nbs_jax.inference.stablehlo_export import export_forward

NATIVE = EXPORT_NATIVE


@pytest.fixture(scope="module")
def bundles(tiny_checkpoint, tmp_path_factory):
    """`nbs export` of the tiny_checkpoint, weights embedded and separate, batch 2."""
    root = tiny_checkpoint[0]
    out = tmp_path_factory.mktemp("bundles")
    base = ["export", "--checkpoint", str(root), "--batch", "2"]
    assert main([*base, "-o", str(out / "embedded.jax")]) == 0
    separate = ["--weights", "separate", "--resolution", "28x42", "--platforms", "cpu"]
    assert main([*base, *separate, "-o", str(out / "separate.jax")]) == 0
    return out / "embedded.jax", out / "separate.jax"


_LIVE = {}


def live(config, params, left, right):
    """The live model's forward pass (one jitted function per config, so compiled once)."""
    key = config.to_json()
    if key not in _LIVE:
        _LIVE[key] = jax.jit(model_forward(config))
    return np.asarray(_LIVE[key](params, left, right))


def pairs(n, seed=1):
    rng = np.random.default_rng(seed)
    return rng.uniform(0, 1, (2, n, *NATIVE, 3)).astype(np.float32)


@pytest.mark.slow
def test_embedded_bundle_round_trips(tiny_checkpoint, bundles):
    _, config, params = tiny_checkpoint
    left, right = pairs(3)  # two calls of the batch-2 function, the second one padded
    model = loader.ExportedStereo(bundles[0])
    assert (model.batch, model.resolution) == (2, NATIVE)
    assert model.meta["weights"] == "embedded" and model.exported.platforms == ("cpu", "cuda")
    assert model.meta["config"]["model"]["size"] == "test"
    expected = np.concatenate([live(config, params, left[:2], right[:2]),
                               live(config, params, left[1:], right[1:])[1:]])  # fmt: skip
    np.testing.assert_allclose(model(left, right), expected, atol=1e-4)
    np.testing.assert_allclose(model(left[1], right[1]), expected[1], atol=1e-4)  # one pair
    uint8 = (left * 255).round().astype(np.uint8)
    np.testing.assert_allclose(model(uint8, uint8), model(uint8 / 255.0, uint8 / 255.0), atol=1e-5)


@pytest.mark.slow
def test_separate_bundle_round_trips_and_takes_other_weights(tiny_checkpoint, bundles, tmp_path):
    _, config, params = tiny_checkpoint
    left, right = pairs(2)
    separate = bundles[1]
    assert loader.weights_path(separate).is_file()
    assert separate.stat().st_size < bundles[0].stat().st_size / 4  # the module holds no weights
    model = loader.ExportedStereo(separate)
    assert model.exported.platforms == ("cpu",) and model.meta["weights"] == "separate"
    np.testing.assert_allclose(model(left, right), live(config, params, left, right), atol=1e-4)
    other = loader.flatten_params(random_params(config, seed=5))
    np.savez(tmp_path / "other.npz", **other)
    swapped = loader.ExportedStereo(separate, weights=tmp_path / "other.npz")
    expected = live(config, loader.unflatten_params(other), left, right)
    assert np.abs(expected - live(config, params, left, right)).max() > 1e-2
    np.testing.assert_allclose(swapped(left, right), expected, atol=1e-4)


@pytest.mark.slow
def test_export_at_another_resolution_with_blocked_bf16(tiny_checkpoint, tmp_path):
    _, config, params = tiny_checkpoint
    exp = export_forward(
        config, params, batch=1, resolution=(42, 56), dtype="bf16", attention="blocked",
        platforms=("cpu",),
    )  # fmt: skip
    path = tmp_path / "bf16.jax"
    loader.write_bundle(path, exp, {"batch": 1, "height": 42, "width": 56})
    x = np.random.default_rng(2).uniform(0, 1, (1, 42, 56, 3)).astype(np.float32)
    live_bf16 = jax.jit(model_forward(config, dtype="bf16", attention="blocked"))
    np.testing.assert_allclose(
        loader.ExportedStereo(path)(x, x), np.asarray(live_bf16(params, x, x)), atol=1e-2
    )
    with pytest.raises(ValueError, match=r"\(N, 42, 56, 3\)"):
        loader.ExportedStereo(path)(x[:, :28], x[:, :28])


def test_loader_runs_without_nbs_jax(tiny_checkpoint, bundles, tmp_path):
    """The loader file, imported by path in a fresh interpreter, imports no nbs_jax module."""
    _, config, params = tiny_checkpoint
    left, right = pairs(2, seed=3)
    np.save(tmp_path / "left.npy", left)
    np.save(tmp_path / "right.npy", right)
    script = f"""
import importlib.util, sys
import numpy as np
spec = importlib.util.spec_from_file_location("standalone", {str(Path(loader.__file__))!r})
module = importlib.util.module_from_spec(spec)
spec.loader.exec_module(module)
model = module.ExportedStereo({str(bundles[0])!r})
left, right = np.load({str(tmp_path / "left.npy")!r}), np.load({str(tmp_path / "right.npy")!r})
np.save({str(tmp_path / "out.npy")!r}, model(left, right))
print(sorted(m for m in sys.modules if m.startswith("nbs_jax")))
"""
    out = subprocess.run(
        [sys.executable, "-c", script], capture_output=True, text=True, check=True, timeout=300
    )
    assert out.stdout.strip() == "[]"
    expected = live(config, params, left, right)
    np.testing.assert_allclose(np.load(tmp_path / "out.npy"), expected, atol=1e-4)


def test_verify_prints_the_difference(tiny_checkpoint, tmp_path, capsys):
    argv = ["export", "--checkpoint", str(tiny_checkpoint[0]), "--platforms", "cpu", "--verify",
            "-o", str(tmp_path / "v.jax")]  # fmt: skip
    assert main(argv) == 0
    printed = capsys.readouterr().out
    assert float(printed.split("max abs diff ")[1].split(" px")[0]) <= 1e-4, printed
    assert main([*argv[:-2], "--platforms", "cuda", "-o", str(tmp_path / "c.jax")]) == 2
    assert "--verify" in capsys.readouterr().err  # cannot run a CUDA-only bundle here


def test_bad_bundles_and_options(tiny_checkpoint, tmp_path):
    _, config, params = tiny_checkpoint
    (tmp_path / "junk.jax").write_bytes(b"not a zip")
    with pytest.raises(ValueError, match="junk.jax is not an nbs export bundle"):
        loader.ExportedStereo(tmp_path / "junk.jax")
    with zipfile.ZipFile(tmp_path / "old.jax", "w") as zf:
        zf.writestr(loader.META_ENTRY, json.dumps({"format": "nbs-export/0"}))
        zf.writestr(loader.MODULE_ENTRY, b"")
    with pytest.raises(ValueError, match="unknown bundle format"):
        loader.ExportedStereo(tmp_path / "old.jax")
    with pytest.raises(ConfigError, match="multiple of the patch size"):
        export_forward(config, params, batch=1, resolution=(30, 42))
    with pytest.raises(ConfigError, match="unknown platform"):
        export_forward(config, params, batch=1, resolution=NATIVE, platforms=("cpu", "metal9"))
    for kernel in ("cudnn", "pallas_gpu", "pallas_tpu"):  # hardware-only kernels, cpu asked
        with pytest.raises(ConfigError, match=f"{kernel}.*lowers only for"):
            export_forward(config, params, batch=1, resolution=NATIVE, attention=kernel)
    assert main(["export", "--checkpoint", str(tmp_path / "none"), "-o", "x.jax"]) == 2
