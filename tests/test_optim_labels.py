"""Every parameter of the paper's ViT-L model, with the group it must land in.

The table below is written out by hand from the architecture, not computed by
the code under test: a renamed or added parameter changes the set of paths and
fails the test, instead of silently moving between Muon and AdamW.
"""

import functools

import flax.linen as nn
import jax
import pytest

from nbs_jax.config import base_config
from nbs_jax.model import abstract_params, scan
from nbs_jax.optim import MatrixSpec, decay_mask, matrix_specs, param_labels
from nbs_jax.optim.labels import matrix_spec, path_str

DEPTH = 24

# Per block: the six weight matrices go to Muon, everything else to AdamW.
BLOCK_PARAMS = {
    "attn/query/kernel": "muon",
    "attn/key/kernel": "muon",
    "attn/value/kernel": "muon",
    "attn/out/kernel": "muon",
    "mlp/fc1/kernel": "muon",
    "mlp/fc2/kernel": "muon",
    "attn/query/bias": "adamw",
    "attn/key/bias": "adamw",
    "attn/value/bias": "adamw",
    "attn/out/bias": "adamw",
    "mlp/fc1/bias": "adamw",
    "mlp/fc2/bias": "adamw",
    "norm1/scale": "adamw",
    "norm1/bias": "adamw",
    "norm2/scale": "adamw",
    "norm2/bias": "adamw",
    "ls1/scale": "adamw",
    "ls2/scale": "adamw",
}
ENCODER_PARAMS = {
    "patch_embed/kernel": "adamw",
    "patch_embed/bias": "adamw",
    "pos_embed": "adamw",
    "cls_token": "adamw",
    "register_tokens": "adamw",
    "view_embed": "adamw",
    "norm/scale": "adamw",
    "norm/bias": "adamw",
}


def _decoder_params() -> list[str]:
    names = [f"project_{i}/{p}" for i in range(4) for p in ("kernel", "bias")]
    names += [f"resize_{i}/{p}" for i in (0, 1, 3) for p in ("kernel", "bias")]  # 2 is identity
    names += [f"layer_rn_{i}/kernel" for i in range(4)]  # no bias
    for i in range(4):
        units = ("res2",) if i == 3 else ("res1", "res2")  # the deepest fusion has no skip
        convs = [f"{u}/conv{j}" for u in units for j in (1, 2)] + ["out_conv"]
        names += [f"fusion_{i}/{c}/{p}" for c in convs for p in ("kernel", "bias")]
    names += [f"head_conv{i}/{p}" for i in (1, 2, 3) for p in ("kernel", "bias")]
    return [f"decoder/{n}" for n in names]


def expected_labels(muon_on_convs: bool) -> dict[str, str]:
    table = {f"encoder/{k}": v for k, v in ENCODER_PARAMS.items()}
    for i in range(DEPTH):
        table.update({f"encoder/block_{i:02d}/{k}": v for k, v in BLOCK_PARAMS.items()})
    for name in _decoder_params():
        # The last conv predicts the output: AdamW, like every output layer.
        on_muon = muon_on_convs and name.endswith("/kernel") and "head_conv3" not in name
        table[name] = "muon" if on_muon else "adamw"
    return table


@functools.cache
def vit_l_params():
    config = base_config()
    config.resolution = (28, 28)  # shapes of the params do not depend on it
    assert config.model.size == "L"
    return nn.unbox(abstract_params(config))


def _flat(tree) -> dict:
    return {path_str(p): x for p, x in jax.tree_util.tree_flatten_with_path(tree)[0]}


@pytest.mark.parametrize("muon_on_convs", [False, True])
def test_label_of_every_vit_l_parameter(muon_on_convs):
    params = vit_l_params()
    got = _flat(param_labels(params, muon_on_convs))
    want = expected_labels(muon_on_convs)
    assert sorted(got) == sorted(want), (
        f"parameter tree changed: new {sorted(set(got) - set(want))[:5]}, "
        f"gone {sorted(set(want) - set(got))[:5]}"
    )
    wrong = {k: (got[k], want[k]) for k in want if got[k] != want[k]}
    assert not wrong, wrong
    # 31 decoder convs: 4 project, 3 resize, 4 layer_rn, 18 fusion, 2 head.
    assert sum(v == "muon" for v in got.values()) == 6 * DEPTH + (31 if muon_on_convs else 0)


def test_matrix_view_of_every_muon_parameter():
    params = _flat(vit_l_params())
    specs = _flat(matrix_specs(vit_l_params(), muon_on_convs=True))
    d, h, hd, f = 1024, 16, 64, 4096
    for path, label in expected_labels(muon_on_convs=True).items():
        spec = specs.get(path)
        if label == "adamw":
            assert spec is None, path
            continue
        shape = params[path].shape
        if path.endswith(("query/kernel", "key/kernel", "value/kernel")):
            assert shape == (d, h, hd) and spec == MatrixSpec((0,), (1, 2)), path
        elif path.endswith("out/kernel"):
            assert shape == (h, hd, d) and spec == MatrixSpec((0, 1), (2,)), path
        elif path.endswith("fc1/kernel"):
            assert shape == (d, f) and spec == MatrixSpec((0,), (1,)), path
        elif path.endswith("fc2/kernel"):
            assert shape == (f, d) and spec == MatrixSpec((0,), (1,)), path
        else:  # decoder conv (kh, kw, c_in, c_out) -> (kh*kw*c_in, c_out)
            assert path.startswith("decoder/") and len(shape) == 4, path
            assert spec == MatrixSpec((0, 1, 2), (3,)), path


def test_weight_decay_only_on_kernels():
    mask = _flat(decay_mask(vit_l_params()))
    no_decay = {k for k, v in mask.items() if not v}
    assert all(not k.endswith("/kernel") for k in no_decay)
    assert {k for k, v in mask.items() if v} == {k for k in mask if k.endswith("/kernel")}
    for name in ("pos_embed", "cls_token", "register_tokens", "view_embed", "norm/scale"):
        assert f"encoder/{name}" in no_decay
    assert "encoder/block_05/ls1/scale" in no_decay
    assert "encoder/block_05/attn/query/bias" in no_decay
    assert not mask["decoder/head_conv3/bias"] and mask["decoder/head_conv3/kernel"]


def test_scanned_block_stack_gets_a_batch_axis():
    spec = matrix_spec("encoder/blocks_06_11/unit_1/attn/query/kernel", (3, 1024, 16, 64))
    assert spec == MatrixSpec(fan_in=(1,), fan_out=(2, 3), batch=(0,))
    assert matrix_spec("encoder/blocks_00_04/unit_0/mlp/fc2/kernel", (5, 4096, 1024)) == (
        MatrixSpec((1,), (2,), (0,))
    )
    assert matrix_spec("encoder/blocks_06_11/unit_0/attn/query/bias", (3, 16, 64)) is None
    with pytest.raises(ValueError, match="fewer"):
        matrix_spec("encoder/block_00/attn/out/kernel", (1024, 1024))
    with pytest.raises(ValueError, match="more axes .* leading layers axis"):
        matrix_spec("encoder/blocks_06_11/unit_0/mlp/fc1/kernel", (3, 1, 1024, 4096))
    with pytest.raises(ValueError, match="more axes"):  # unrolled leaves are never stacked
        matrix_spec("encoder/block_00/mlp/fc1/kernel", (3, 1024, 4096))


def test_scanned_vit_l_gets_the_labels_of_its_unrolled_layers():
    config = base_config()
    config.resolution = (28, 28)
    config.model.scan_layers = True
    scanned = nn.unbox(abstract_params(config))
    segments = scan.layout_of(scanned)
    assert [s.name for s in segments] == ["blocks_00_23"]
    labels, specs = _flat(param_labels(scanned)), _flat(matrix_specs(scanned))
    want, want_specs = expected_labels(False), _flat(matrix_specs(vit_l_params()))
    paths = set()
    for path, label in labels.items():
        parts = path.split("/")
        seg = next((s for s in segments if s.name == parts[1]), None)
        if seg is None:  # not a block: the same path in both layouts
            assert label == want[path], path
            paths.add(path)
            continue
        assert parts[2] == "unit_0"
        for layer in range(seg.start, seg.stop):  # every layer of the stack has this label
            unrolled = "/".join(["encoder", f"block_{layer:02d}", *parts[3:]])
            assert label == want[unrolled], path
            spec = want_specs.get(unrolled)
            assert specs.get(path) == (spec and spec.shifted(1)), path
            paths.add(unrolled)
    assert paths == set(want)


def test_confidence_head_output_conv_stays_on_adamw():
    """With muon_on_convs the scale head's 3x3 conv goes to Muon, its c_in -> 1
    output conv, like head_conv3, to AdamW."""
    assert matrix_spec("decoder/scale_conv2/kernel", (3, 3, 128, 32), True) is not None
    assert matrix_spec("decoder/scale_conv3/kernel", (1, 1, 32, 1), True) is None
    assert matrix_spec("decoder/scale_conv2/kernel", (3, 3, 128, 32), False) is None
