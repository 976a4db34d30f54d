"""DINOv2 torch -> NBS encoder conversion, checked against the torch models.

Random-init torch models (every parameter randomised, LayerScale included, so
that each block changes the tokens) are saved in each key layout, converted,
and our encoder's final-normed tokens must match torch's to 1e-4 (fp32), at
518x518 (no interpolation) and at 140x700 (10x50 tokens: the 37x37 grid is
shrunk in height and stretched in width). The timm models and the HF
model with registers interpolate with antialiased bicubic to the exact token
grid, as our encoder does, and are compared as they are; HF's `Dinov2Model`
does not antialias, and is compared with its interpolation set to ours
(`use_antialiased_pos_interpolation`, see nbs_jax/convert/reference.py).
"""

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from nbs_jax.checkpoint import find_checkpoint, load_config_from_checkpoint  # noqa: E402
from nbs_jax.cli import main  # noqa: E402
from nbs_jax.config import load_config  # noqa: E402
from nbs_jax.convert import (  # noqa: E402
    convert_dinov2,
    detect_format,
    inspect_dinov2,
    load_encoder_checkpoint,
    load_torch_state,
    run_dinov2,
    save_encoder_checkpoint,
)
from nbs_jax.convert.dinov2 import HF_V5_RENAMES  # noqa: E402
from nbs_jax.convert.reference import (  # noqa: E402
    ReferenceModel,
    compare_with_reference,
    import_timm,
    import_transformers,
    reference_tokens,
    use_antialiased_pos_interpolation,
)
from nbs_jax.errors import CheckpointError  # noqa: E402
from nbs_jax.model.pos_embed import upsample_grid  # noqa: E402

SIZES = [(518, 518), (140, 700)]
TOL = 1e-4


def randomize(model, seed):
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, p in model.named_parameters():
            if name.endswith(("gamma", "lambda1")):  # LayerScale: far from its 1e-5 init
                p.copy_(0.5 + torch.rand(p.shape, generator=g))
            elif "norm" in name and name.endswith("weight"):
                p.copy_(1 + 0.1 * torch.randn(p.shape, generator=g))
            else:
                p.copy_(0.05 * torch.randn(p.shape, generator=g))
    return model.eval()


def state_numpy(model):
    return {k: v.detach().numpy().copy() for k, v in model.state_dict().items()}


def save_pth(state, path):
    torch.save({k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in state.items()}, path)
    return path


def save_safetensors(state, path):
    from safetensors.numpy import save_file

    save_file({k: np.ascontiguousarray(v) for k, v in state.items()}, str(path))
    return path


def images(hw, seed=0):
    return np.random.default_rng(seed).uniform(size=(1, *hw, 3)).astype(np.float32)


def s_config(*overrides):
    return load_config("nbs_small", ["model.depth=2", "model.pos_grid=37", *overrides])


def hf_config(*overrides):
    return s_config("model.width=64", "model.num_heads=4", "model.mlp_dim=256", *overrides)


@pytest.fixture(scope="module")
def timm_reg(tmp_path_factory):
    timm = import_timm()
    model = timm.create_model(
        "vit_small_patch14_reg4_dinov2",
        pretrained=False,
        dynamic_img_size=True,
        depth=2,
        num_classes=0,
    )
    randomize(model, 0)
    path = save_pth(state_numpy(model), tmp_path_factory.mktemp("timm") / "timm_reg4.pth")
    state = load_torch_state(path)
    assert detect_format(state) == "timm"
    return ReferenceModel(model, "timm"), path, convert_dinov2(state, s_config())


@pytest.fixture(scope="module")
def hf_reg(tmp_path_factory):
    transformers = import_transformers()
    config = transformers.Dinov2WithRegistersConfig(
        hidden_size=64,
        num_hidden_layers=2,
        num_attention_heads=4,
        mlp_ratio=4,
        image_size=518,
        patch_size=14,
        num_register_tokens=4,
    )
    model = randomize(transformers.Dinov2WithRegistersModel(config), 1)
    path = save_safetensors(state_numpy(model), tmp_path_factory.mktemp("hf") / "hf.safetensors")
    state = load_torch_state(path)
    assert detect_format(state) in ("hf", "hf_v5")  # depends on the transformers version
    return ReferenceModel(model, "hf"), path, convert_dinov2(state, hf_config())


def max_diff(params, config, reference, hw, layers=(0, 1)):
    x = images(hw)
    ours = run_dinov2(params, config, x, layers)
    theirs = reference_tokens(reference, x, layers)
    assert [np.shape(t) for t in ours] == [t.shape for t in theirs]
    return max(float(np.abs(np.asarray(a) - b).max()) for a, b in zip(ours, theirs, strict=True))


@pytest.mark.parametrize("hw", SIZES)
def test_timm_registers_match_torch(timm_reg, hw):
    reference, _, params = timm_reg
    assert max_diff(params, s_config(), reference, hw) < TOL


@pytest.mark.parametrize("hw", SIZES)
def test_hf_safetensors_match_torch(hf_reg, hw):
    reference, _, params = hf_reg
    assert max_diff(params, hf_config(), reference, hw) < TOL


def rename(state, pairs):
    for old, new in pairs:
        state = {k.replace(old, new): v for k, v in state.items()}
    return state


def test_hf_old_and_v5_names_convert_identically(hf_reg, tmp_path):
    """Whichever scheme the installed transformers writes, both convert alike."""
    _, path, expected = hf_reg
    state = load_torch_state(path)
    v5 = rename(state, HF_V5_RENAMES)
    old = rename(state, [(new, old) for old, new in HF_V5_RENAMES])
    assert any(".attention.q_proj." in k for k in v5)
    assert any(".attention.attention.query." in k for k in old)
    for fmt, named in [("hf_v5", v5), ("hf", old)]:
        loaded = load_torch_state(save_pth(named, tmp_path / f"{fmt}.pth"))
        assert detect_format(loaded) == fmt
        got = convert_dinov2(loaded, hf_config())
        for (kp, a), b in zip(flat(expected), [v for _, v in flat(got)], strict=True):
            np.testing.assert_array_equal(a, b, err_msg=f"{fmt}: {kp}")


def flat(tree, prefix=""):
    out = []
    for k in sorted(tree):
        if isinstance(tree[k], dict):
            out += flat(tree[k], f"{prefix}{k}/")
        else:
            out.append((prefix + k, np.asarray(tree[k])))
    return out


def official_from_timm(state, seed=2):
    """The documented mapping, backwards: timm folds the cls position into
    cls_token and drops it from pos_embed; registers are `reg_token`."""
    official = dict(state)
    width = state["cls_token"].shape[-1]
    row = np.random.default_rng(seed).normal(scale=0.05, size=(1, 1, width)).astype(np.float32)
    official["cls_token"] = state["cls_token"] - row
    official["pos_embed"] = np.concatenate([row, state["pos_embed"]], axis=1)
    official["register_tokens"] = official.pop("reg_token")
    official["mask_token"] = np.zeros((1, width), np.float32)
    return official


def test_official_layout_matches_timm_and_torch(timm_reg, tmp_path):
    from timm.models.vision_transformer import checkpoint_filter_fn

    reference, path, _ = timm_reg
    timm_state = load_torch_state(path)
    official = official_from_timm(timm_state)
    # timm's own official -> timm converter recovers the timm model's weights.
    filtered = checkpoint_filter_fn(
        {k: torch.from_numpy(v) for k, v in official.items()}, reference.module
    )
    assert sorted(filtered) == sorted(timm_state)
    for k, v in filtered.items():
        np.testing.assert_allclose(v.numpy(), timm_state[k], atol=1e-7, err_msg=k)

    state = load_torch_state(save_safetensors(official, tmp_path / "official.safetensors"))
    assert detect_format(state) == "official"
    params = convert_dinov2(state, s_config())
    assert max_diff(params, s_config(), reference, SIZES[1]) < TOL


def test_no_registers_matches_torch(tmp_path):
    """timm's DINOv2 without registers keeps the cls position row and adds it
    at run time; the converter folds it into cls_token."""
    timm = import_timm()
    model = timm.create_model(
        "vit_small_patch14_dinov2",
        pretrained=False,
        img_size=518,
        dynamic_img_size=True,
        depth=2,
        num_classes=0,
    )
    randomize(model, 3)
    state = load_torch_state(save_pth(state_numpy(model), tmp_path / "timm_noreg.pth"))
    source = inspect_dinov2(state)
    assert (source.num_registers, source.pos_has_cls, source.grid) == (0, True, 37)
    config = s_config("model.num_registers=0")
    params = convert_dinov2(state, config)
    assert "register_tokens" not in params  # no zero-size parameter (orbax refuses one)
    assert max_diff(params, config, ReferenceModel(model, "timm"), SIZES[1]) < TOL


def test_verify_rebuilds_hf_models_from_either_naming(hf_reg):
    """`compare_with_reference` (what --verify runs) renames to the installed
    transformers' scheme; an HF DINOv2 without registers is a `Dinov2Model`."""
    transformers = import_transformers()
    state = rename(load_torch_state(hf_reg[1]), [(new, old) for old, new in HF_V5_RENAMES])
    diffs = compare_with_reference(state, hf_config(), images((182, 252)), (0, 1))
    assert [d.layer for d in diffs] == [0, 1] and max(d.max_abs_diff for d in diffs) < TOL

    config = transformers.Dinov2Config(
        hidden_size=64, num_hidden_layers=2, num_attention_heads=4, image_size=518, patch_size=14
    )
    model = randomize(transformers.Dinov2Model(config), 4)
    plain = state_numpy(model)
    assert inspect_dinov2(plain).num_registers == 0
    no_reg = hf_config("model.num_registers=0")
    params = convert_dinov2(plain, no_reg)
    reference = ReferenceModel(model, "hf")
    assert max_diff(params, no_reg, reference, SIZES[0]) < TOL  # no resampling at 518
    # Off the source size, Dinov2Model (transformers 5.27) resamples its grid
    # without antialiasing, unlike the DINOv2 models with registers and us.
    use_antialiased_pos_interpolation(model)
    assert max_diff(params, no_reg, reference, SIZES[1]) < TOL


def test_comparison_catches_wrong_mappings(hf_reg):
    """The 1e-4 agreement is not a given: plausible mapping mistakes are visible."""
    reference, path, params = hf_reg
    state = load_torch_state(path)
    swapped = dict(params, block_00=dict(params["block_00"]))
    attn = dict(params["block_00"]["attn"])
    attn["query"], attn["key"] = attn["key"], attn["query"]
    swapped["block_00"]["attn"] = attn
    assert max_diff(swapped, hf_config(), reference, (182, 252)) > 1e-2
    unfolded = dict(params, cls_token=state["embeddings.cls_token"].reshape(-1))
    assert max_diff(unfolded, hf_config(), reference, (182, 252)) > 1e-3


def test_wrong_size_names_the_mismatch(tmp_path):
    timm = import_timm()
    base = timm.create_model(
        "vit_base_patch14_reg4_dinov2",
        pretrained=False,
        dynamic_img_size=True,
        depth=2,
        num_classes=0,
    )
    path = save_pth(state_numpy(base), tmp_path / "vitb.pth")
    with pytest.raises(CheckpointError) as info:
        convert_dinov2(load_torch_state(path), s_config(), name=str(path))
    message = str(info.value)
    assert str(path) in message and "width 768" in message and "width 384" in message
    assert "patch_embed.proj.weight: file (768, 3, 14, 14), config (384, 3, 14, 14)" in message
    assert "blocks.0.attn.qkv.weight: file (2304, 768), config (1152, 384)" in message


def test_depth_mismatch_names_missing_and_unused_blocks(timm_reg):
    state = load_torch_state(timm_reg[1])
    with pytest.raises(CheckpointError, match=r"missing keys \(14\):\n    blocks\.2\."):
        convert_dinov2(state, s_config("model.depth=3"))
    with pytest.raises(CheckpointError, match=r"unused keys \(14\):\n    blocks\.1\."):
        convert_dinov2(state, s_config("model.depth=1"))


def test_truncated_state_names_missing_keys(timm_reg):
    state = load_torch_state(timm_reg[1])
    del state["blocks.1.mlp.fc2.weight"], state["norm.bias"]
    state["head.weight"] = np.zeros((10, 384), np.float32)
    with pytest.raises(CheckpointError) as info:
        convert_dinov2(state, s_config())
    message = str(info.value)
    assert "missing keys (2):\n    blocks.1.mlp.fc2.weight\n    norm.bias" in message
    assert "unused keys (1):\n    head.weight" in message


@pytest.mark.parametrize("suffix", [".pth", ".safetensors"])
def test_truncated_file_fails_naming_it(timm_reg, tmp_path, suffix):
    state = load_torch_state(timm_reg[1])
    full = tmp_path / f"full{suffix}"
    (save_pth if suffix == ".pth" else save_safetensors)(state, full)
    cut = tmp_path / f"cut{suffix}"
    cut.write_bytes(full.read_bytes()[: full.stat().st_size // 2])
    with pytest.raises(CheckpointError, match="cut"):
        load_torch_state(cut)


def test_wrappers_prefixes_and_chunked_blocks_are_normalised(timm_reg, tmp_path):
    """DDP's `module.`, `{"model": ...}` wrappers and the official repo's chunked
    `blocks.<chunk>.<i>.` keys convert like the plain layout."""
    _, path, expected = timm_reg
    state = load_torch_state(path)
    wrapped = {
        "module." + (k.replace("blocks.", "blocks.0.", 1) if k.startswith("blocks.") else k): v
        for k, v in state.items()
    }
    torch.save({"model": {k: torch.from_numpy(v) for k, v in wrapped.items()}}, tmp_path / "w.pth")
    got = convert_dinov2(load_torch_state(tmp_path / "w.pth"), s_config())
    for (kp, a), b in zip(flat(expected), [v for _, v in flat(got)], strict=True):
        np.testing.assert_array_equal(a, b, err_msg=kp)


def test_registers_in_file_but_not_in_config(timm_reg):
    with pytest.raises(CheckpointError, match=r"reg_token: the file has 4 registers"):
        convert_dinov2(load_torch_state(timm_reg[1]), s_config("model.num_registers=0"))


def test_vit_g_is_refused_with_a_reason():
    state = {
        "cls_token": np.zeros((1, 1, 1536), np.float32),
        "blocks.0.mlp.w12.weight": np.zeros((8192, 1536), np.float32),
    }
    with pytest.raises(CheckpointError, match="ViT-g.*SwiGLU"):
        convert_dinov2(state, s_config())


def test_not_a_dinov2_file(tmp_path):
    path = save_safetensors(
        {"conv.weight": np.zeros((3, 3), np.float32)}, tmp_path / "x.safetensors"
    )
    with pytest.raises(CheckpointError, match="not a DINOv2 state dict"):
        convert_dinov2(load_torch_state(path), s_config())


def smooth_grid(side, width, max_cycles, seed):
    """A band-limited grid like DINOv2's learned positions: a few cosines of at
    most `max_cycles` periods across the grid per channel."""
    rng = np.random.default_rng(seed)
    y, x = np.meshgrid(np.arange(side), np.arange(side), indexing="ij")
    grid = np.zeros((side, side, width), np.float32)
    for d in range(width):
        for _ in range(4):
            fy, fx = rng.uniform(-max_cycles, max_cycles, 2)
            grid[..., d] += np.cos(2 * np.pi * (fy * y + fx * x) / side + rng.uniform(0, 2 * np.pi))
    return 0.05 * grid


def test_grid_upsampled_to_148_and_back_is_close(hf_reg):
    """Upsampling 37 -> 148 (bicubic) then shrinking back (antialiased bicubic)
    is a low-pass filter, not the identity, and it clamps at the borders. For
    this grid, whose components have at most 4 periods across it (wavelength
    >= 9 patches), the error is 4.4% of the grid's peak at worst and 1.1% of its
    RMS on average; the test allows 6% and 2%. White noise loses ~40%, so the
    bound holds for smooth grids (as learned positional grids are) only."""
    import torch.nn.functional as F

    state = load_torch_state(hf_reg[1])
    grid = smooth_grid(37, 64, max_cycles=4, seed=0)
    row = state["embeddings.position_embeddings"][:, :1]
    state["embeddings.position_embeddings"] = np.concatenate([row, grid.reshape(1, -1, 64)], 1)
    params = convert_dinov2(state, hf_config("model.pos_grid=148"))
    up = params["pos_embed"]
    assert up.shape == (148, 148, 64)
    # The converter's upsampling is torch's antialiased bicubic.
    torch_up = (
        F.interpolate(
            torch.from_numpy(grid).permute(2, 0, 1)[None],
            size=(148, 148),
            mode="bicubic",
            antialias=True,
            align_corners=False,
        )[0]
        .permute(1, 2, 0)
        .numpy()
    )
    np.testing.assert_allclose(up, torch_up, atol=1e-5 * np.abs(grid).max())
    np.testing.assert_allclose(
        params["cls_token"], (state["embeddings.cls_token"] + row)[0, 0], atol=1e-7
    )
    back = upsample_grid(up, 37)
    err = np.abs(back - grid)
    assert err.max() <= 0.06 * np.abs(grid).max()
    assert np.sqrt((err**2).mean()) <= 0.02 * np.sqrt((grid**2).mean())


def test_encoder_checkpoint_roundtrip(hf_reg, tmp_path):
    _, path, params = hf_reg
    config = hf_config()
    assert params["view_embed"].shape == (2, 64) and np.abs(params["view_embed"]).max() > 0
    step_dir = save_encoder_checkpoint(tmp_path, params, config, source=str(path), fmt="hf_v5")
    assert find_checkpoint(tmp_path) == (step_dir.parent, 0)
    assert load_config_from_checkpoint(step_dir).model.width == 64
    loaded_config, loaded = load_encoder_checkpoint(tmp_path)
    assert loaded_config.model.pos_grid == 37
    for (kp, a), b in zip(flat(params), [v for _, v in flat(loaded)], strict=True):
        np.testing.assert_array_equal(a, b, err_msg=kp)
    # A training config that needs another grid is refused, naming the parameter.
    with pytest.raises(CheckpointError, match=r"pos_embed.*\(37, 37, 64\)"):
        load_encoder_checkpoint(tmp_path, hf_config("model.pos_grid=148"))


def test_scanned_config_gets_stacked_layers(hf_reg, tmp_path):
    """For `model.scan_layers` the converter stacks the layers; they run the same,
    and the checkpoint loads into either layout."""
    from nbs_jax.model import build_encoder
    from nbs_jax.model.scan import layout_of, stack_layers

    reference, path, unrolled = hf_reg
    config = hf_config("model.scan_layers=true")
    scanned = convert_dinov2(load_torch_state(path), config)
    segments = build_encoder(config.model).segments()
    assert layout_of(scanned) == segments and len(segments) == 1  # one scan over both layers
    stacked = stack_layers(unrolled, segments)
    for (kp, a), (_, b) in zip(flat(scanned), flat(stacked), strict=True):
        np.testing.assert_array_equal(a, b, err_msg=kp)
    assert max_diff(scanned, config, reference, SIZES[1]) < TOL

    save_encoder_checkpoint(tmp_path, scanned, config, source=str(path), fmt="hf")
    _, as_unrolled = load_encoder_checkpoint(tmp_path, hf_config())
    for (kp, a), (_, b) in zip(flat(as_unrolled), flat(unrolled), strict=True):
        np.testing.assert_array_equal(a, b, err_msg=kp)


def test_load_encoder_checkpoint_reads_full_nbs_checkpoints(hf_reg, tmp_path):
    """A training checkpoint holds encoder and decoder; only the encoder is read."""
    from nbs_jax.checkpoint import save_checkpoint

    params = hf_reg[2]
    decoder = {"head": {"kernel": np.ones((3, 3, 8, 1), np.float32)}}
    save_checkpoint(tmp_path, 7, {"encoder": params, "decoder": decoder}, hf_config())
    _, encoder = load_encoder_checkpoint(tmp_path)
    for (kp, a), b in zip(flat(params), [v for _, v in flat(encoder)], strict=True):
        np.testing.assert_array_equal(a, b, err_msg=kp)


@pytest.mark.slow
def test_cli_convert_and_verify(timm_reg, tmp_path, capsys):
    path = timm_reg[1]
    out = tmp_path / "out"
    argv = [
        "convert",
        "dinov2",
        "--src",
        str(path),
        "--config",
        "nbs_small",
        "--set",
        "model.depth=2",
        "--set",
        "model.pos_grid=74",
        "--out",
        str(out),
        "--verify",
        "--verify-resolution",
        "182x252",
        "--verify-layers",
        "0,1",
    ]
    assert main(argv) == 0
    printed = capsys.readouterr().out
    assert "DINOv2 timm layout: width 384, depth 2" in printed
    assert "37x37 -> 74x74" in printed
    diffs = [
        float(line.split("patch tokens ")[1].split()[0])
        for line in printed.splitlines()
        if "max abs diff of final-norm" in line
    ]
    assert len(diffs) == 2 and max(diffs) < TOL, printed
    assert "resampled back to 37x37" in printed
    config, params = load_encoder_checkpoint(out)
    assert config.model.pos_grid == 74 and params["pos_embed"].shape == (74, 74, 384)

    # A second run into the same directory, and a broken file, are user errors.
    assert main(argv[:-5]) == 2
    bad = tmp_path / "bad.pth"
    bad.write_bytes(b"not a checkpoint")
    assert (
        main(
            [
                "convert",
                "dinov2",
                "--src",
                str(bad),
                "--config",
                "nbs_small",
                "--out",
                str(tmp_path / "o2"),
            ]
        )
        == 2
    )
    assert "bad.pth" in capsys.readouterr().err
