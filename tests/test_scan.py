"""Scanned layers (nbs_jax.model.scan, `model.scan_layers`): where the segments
go, converting trees between the layouts, and that the scanned encoder is
the same network as the unrolled one (outputs, gradients, Muon, captured q/k)."""

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from helpers import TINY_MODEL, random_params
from jax.sharding import NamedSharding
from jax.sharding import PartitionSpec as P

from nbs_jax import routing
from nbs_jax.config import load_config
from nbs_jax.errors import ConfigError
from nbs_jax.model import abstract_params, build_model, param_logical_axes
from nbs_jax.model.config import REMAT_POLICIES, global_layers
from nbs_jax.model.scan import (
    LayoutError,
    Segment,
    layout_of,
    relayout,
    scan_segments,
    stack_layers,
    unstack_layers,
)
from nbs_jax.optim import matrix_specs, scale_by_muon

# Depth 8 with global layers 3, 5, 7 and the decoder at 1, 2, 3, 7: one scan
# whose block is local in some steps and global in others, with taps inside.
DEEP = [*TINY_MODEL, "model.depth=8", "model.decoder.layers=(1,2,3,7)"]
BASE = [*DEEP, "resolution=(28,42)", "model.layerscale_init=1.0"]


def config(*overrides):
    return load_config("nbs_tiny", [*BASE, *overrides])


def test_vit_l_is_one_segment_of_single_blocks():
    assert global_layers("nbs", 24) == (7, 9, 11, 13, 15, 17, 19, 21, 23)
    (segment,) = scan_segments(24)
    assert segment == Segment(0, 24) and segment.name == "blocks_00_23"
    assert (segment.start, segment.stop) == (0, 24)
    with pytest.raises(ConfigError, match="at least one layer"):
        scan_segments(0)


def test_older_scanned_layouts_convert_to_the_current_one():
    # The cut this module made before (segments ending at the decoder's layers
    # and at schedule changes), as an older checkpoint holds it.
    old = (Segment(0, 1), Segment(1, 2), Segment(3, 1))
    tree = _tree(depth=4)
    stored = stack_layers(tree, old)
    assert layout_of(stored) == old
    new = scan_segments(4)
    moved = relayout(stored, layout_of(stored), new)
    want = stack_layers(tree, new)
    assert jax.tree.structure(moved) == jax.tree.structure(want)
    for a, b in zip(jax.tree.leaves(moved), jax.tree.leaves(want), strict=True):
        np.testing.assert_array_equal(a, b)
    # Units of several blocks (a layout no release writes) are refused by name.
    stored["encoder"]["blocks_01_02"]["unit_1"] = stored["encoder"]["blocks_01_02"]["unit_0"]
    with pytest.raises(LayoutError, match="unit_1"):
        layout_of(stored)


def _tree(seed=0, depth=4):
    rng = np.random.default_rng(seed)
    block = lambda: {
        "attn": {"kernel": rng.standard_normal((3, 2)), "bias": rng.standard_normal(2)}
    }
    encoder = {f"block_{i:02d}": block() for i in range(depth)}
    return {"encoder": {**encoder, "cls_token": rng.standard_normal(3)}, "decoder": {"w": 1.0}}


def test_stack_and_unstack_invert_each_other():
    tree = _tree()
    segments = (Segment(0, 2), Segment(2, 2))
    stacked = stack_layers(tree, segments)
    enc = stacked["encoder"]
    assert sorted(enc) == ["blocks_00_01", "blocks_02_03", "cls_token"]
    np.testing.assert_array_equal(
        enc["blocks_00_01"]["unit_0"]["attn"]["kernel"][1],
        tree["encoder"]["block_01"]["attn"]["kernel"],
    )
    np.testing.assert_array_equal(
        enc["blocks_02_03"]["unit_0"]["attn"]["bias"][1],
        tree["encoder"]["block_03"]["attn"]["bias"],
    )
    assert isinstance(
        enc["blocks_00_01"]["unit_0"]["attn"]["kernel"], np.ndarray
    )  # host stays host
    assert layout_of(stacked) == segments and layout_of(tree) is None
    back = unstack_layers(stacked)
    assert jax.tree.structure(back) == jax.tree.structure(tree)
    for a, b in zip(jax.tree.leaves(back), jax.tree.leaves(tree), strict=True):
        np.testing.assert_array_equal(a, b)
    assert relayout(tree, None, None) is tree
    # A layout that does not cover the tree's blocks is refused.
    with pytest.raises(ValueError, match="needs 0-5"):
        stack_layers(tree, (Segment(0, 6),))
    with pytest.raises(ValueError, match="laid out as"):
        unstack_layers(stacked, (Segment(0, 4),))


def test_optimizer_states_and_restore_targets_convert():
    # Anything mirroring the params: optax states with MaskedNode holes, and
    # ShapeDtypeStructs / NamedShardings of a restore target.
    params = _tree()
    segments = (Segment(0, 4),)
    labels = jax.tree.map(lambda x: "a" if np.ndim(x) == 2 else "b", params)
    tx = optax.partition({"a": optax.adam(1.0), "b": optax.sgd(1.0, momentum=0.9)}, labels)
    state = tx.init(params)
    stacked_state = stack_layers(state, segments)
    # The same optimizer built on the stacked params has this state's structure.
    stacked_params = stack_layers(params, segments)
    stacked_labels = jax.tree.map(lambda x: "a" if np.ndim(x) == 3 else "b", stacked_params)
    tx_s = optax.partition(
        {"a": optax.adam(1.0), "b": optax.sgd(1.0, momentum=0.9)}, stacked_labels
    )
    assert jax.tree.structure(stacked_state) == jax.tree.structure(tx_s.init(stacked_params))
    assert jax.tree.structure(unstack_layers(stacked_state)) == jax.tree.structure(state)

    mesh = jax.sharding.Mesh(np.asarray(jax.devices()[:2]), ("fsdp",))
    sds = jax.tree.map(
        lambda x: jax.ShapeDtypeStruct(
            np.shape(x), jnp.float32, sharding=NamedSharding(mesh, P("fsdp") if np.ndim(x) else P())
        ),
        params,
    )
    kernel = stack_layers(sds, segments)["encoder"]["blocks_00_03"]["unit_0"]["attn"]["kernel"]
    assert kernel.shape == (4, 3, 2) and kernel.sharding.spec == P(None, "fsdp")
    shardings = stack_layers(jax.tree.map(lambda x: x.sharding, sds), segments)
    assert shardings["encoder"]["blocks_00_03"]["unit_0"]["attn"]["bias"].spec == P(None, "fsdp")
    back = unstack_layers(stack_layers(sds, segments))
    assert (
        back["encoder"]["block_03"]["attn"]["kernel"]
        == sds["encoder"]["block_03"]["attn"]["kernel"]
    )


# --------------------------------------------------------------------------- the model


def _images(seed=7):
    k1, k2 = jax.random.split(jax.random.key(seed))
    return jax.random.uniform(k1, (2, 28, 42, 3)), jax.random.uniform(k2, (2, 28, 42, 3))


def _max_rel(a, b, floor=0.0):
    """Largest leaf-wise max |a - b| / max |b|, with the scale of a leaf at least
    `floor` times the largest |b| in the tree."""
    a = [np.asarray(x) for x in jax.tree.leaves(a)]
    b = [np.asarray(y) for y in jax.tree.leaves(b)]
    assert len(a) == len(b)
    top = max(float(np.abs(y).max()) for y in b)
    return max(
        float(np.abs(x - y).max()) / max(float(np.abs(y).max()), floor * top, 1e-30)
        for x, y in zip(a, b, strict=True)
    )


@pytest.fixture(scope="module")
def models():
    unrolled, scanned = config(), config("model.scan_layers=true")
    params = random_params(unrolled)
    segments = build_model(scanned).encoder.segments()
    return unrolled, scanned, params, stack_layers(params, segments)


def test_scanned_params_are_the_unrolled_ones_stacked(models):
    unrolled, scanned, params, stacked = models
    shapes = abstract_params(scanned)
    assert jax.tree.structure(shapes) == jax.tree.structure(stacked)
    for want, got in zip(jax.tree.leaves(shapes), jax.tree.leaves(stacked), strict=True):
        assert want.shape == got.shape
    query = param_logical_axes(scanned)["encoder"]["blocks_00_07"]["unit_0"]["attn"]["query"]
    assert query["kernel"] == P("layers", "embed", "heads", "head_dim")
    n = lambda tree: sum(x.size for x in jax.tree.leaves(tree))
    assert n(stacked) == n(params)


@pytest.mark.parametrize("remat", [False, True])
def test_scanned_model_equals_unrolled(models, remat):
    unrolled, scanned, params, stacked = models
    extra = [f"model.remat={remat}", "model.remat_policy=dots_saveable"]
    m_u, m_s = build_model(config(*extra)), build_model(config("model.scan_layers=true", *extra))
    left, right = _images()

    def run(model, p):
        def loss(p):
            out = model.apply({"params": p}, left, right)
            return jnp.mean(out**2), out

        return jax.jit(jax.grad(loss, has_aux=True))(p)

    g_u, out_u = run(m_u, params)
    g_s, out_s = run(m_s, stacked)
    assert _max_rel(out_s, out_u) < 1e-6
    assert layout_of(g_s) == m_s.encoder.segments()
    # floor: key biases have no true gradient (softmax ignores a shift of
    # every logit), so theirs is rounding noise of ~1e-7.
    assert _max_rel(unstack_layers(g_s), g_u, floor=1e-3) < 1e-5


def _remat_policies(jaxpr) -> list:
    """The policy of every `checkpoint` equation in `jaxpr` and its sub-jaxprs."""
    found = []
    for eqn in jaxpr.eqns:
        if eqn.primitive.name in ("checkpoint", "remat2"):  # jax.checkpoint's primitive
            found.append(eqn.params["policy"])
        for value in eqn.params.values():
            for sub in value if isinstance(value, (list, tuple)) else (value,):
                inner = getattr(sub, "jaxpr", sub)
                if hasattr(inner, "eqns"):
                    found += _remat_policies(inner)
    return found


def test_remat_policies(models):
    _, scanned, _, stacked = models
    left, right = _images()
    for policy in REMAT_POLICIES:
        for scan in (False, True):
            cfg = config(
                "model.remat=true", f"model.remat_policy={policy}", f"model.scan_layers={scan}"
            )
            model = build_model(cfg)
            p = stacked if scan else unstack_layers(stacked)
            forward = jax.make_jaxpr(lambda p, m=model: m.apply({"params": p}, left, right))
            found = _remat_policies(forward(p).jaxpr)
            blocks = [f for f in found if f is REMAT_POLICIES[policy]]
            # One rematerialised block per layer unrolled, per segment scanned.
            bodies = len(model.encoder.segments()) if scan else cfg.model.depth
            assert len(blocks) == bodies, (policy, scan, len(found))
            # A scanned block whose scope varies recomputes its attention core
            # (policy None) where the block's own policy would save the scores.
            inner = 1 if scan and policy == "dots_saveable" else 0
            assert found.count(None) == inner == len(found) - len(blocks), (policy, scan, found)
    # Without remat, only the attention core of the varying scope is recomputed.
    forward = jax.make_jaxpr(lambda p: build_model(scanned).apply({"params": p}, left, right))
    assert _remat_policies(forward(stacked).jaxpr) == [None]
    with pytest.raises(ConfigError, match="model.remat_policy must be one of .*dots_saveable"):
        build_model(config("model.remat=true", "model.remat_policy=everything"))


@pytest.mark.parametrize("layers", [(3, 5), (7, 0, 0, 4)])
def test_a_scanned_encoder_returns_any_layer(models, layers):
    # Taps inside the scan, in any order and repeated: the unrolled outputs.
    unrolled, scanned, params, stacked = models
    images = jnp.stack(_images(), axis=1)
    run = lambda cfg, p: build_model(cfg).encoder.apply({"params": p["encoder"]}, images, layers)
    got, want = run(scanned, stacked), run(unrolled, params)
    assert len(got) == len(layers)
    assert _max_rel(got, want) < 1e-6


@pytest.mark.parametrize("schedule", ["all_local", "all_global", "nbs"])
def test_only_a_varying_scope_is_a_cond(schedule):
    # No lax.cond when every layer has the same scope; the same network either way.
    # ("xla" attention: "auto" is a platform_dependent, itself a cond.)
    pinned = [f"model.attention_schedule={schedule}", "model.attention=xla"]
    unrolled = config(*pinned)
    scanned = config(*pinned, "model.scan_layers=true")
    params = random_params(unrolled)
    stacked = stack_layers(params, build_model(scanned).encoder.segments())
    left, right = _images()
    out = lambda cfg, p: build_model(cfg).apply({"params": p}, left, right)
    jaxpr = jax.make_jaxpr(lambda p: out(scanned, p))(stacked)
    assert ("cond[" in str(jaxpr)) == (schedule == "nbs")
    assert _max_rel(out(scanned, stacked), out(unrolled, params)) < 1e-6


def test_captured_qk_are_named_by_layer_in_both_layouts(models):
    unrolled, scanned, params, stacked = models
    left, right = _images()

    def captured(cfg, p):
        model = routing.capturing(build_model(cfg))
        run = jax.jit(lambda p: model.apply({"params": p}, left, right, mutable=["intermediates"]))
        return routing.captured_qk(run(p)[1]["intermediates"], model.config.global_layers)

    got, want = captured(scanned, stacked), captured(unrolled, params)
    assert list(got) == list(want) == ["block_03", "block_05", "block_07"]
    assert _max_rel(got, want) < 1e-5


def test_muon_on_stacked_layers_is_muon_per_layer(models):
    unrolled, scanned, params, stacked = models
    segments = layout_of(stacked)

    def run(tree, grads_seq):
        specs = matrix_specs(tree)  # what optax.partition gives Muon: its leaves only
        muon_only = lambda t: jax.tree.map(
            lambda s, x: optax.MaskedNode() if s is None else x,
            specs,
            t,
            is_leaf=lambda s: s is None,
        )
        tx = scale_by_muon(specs, ns_dtype=jnp.float32)
        state = tx.init(muon_only(tree))
        for g in grads_seq:
            updates, state = jax.jit(tx.update)(muon_only(g), state)
        return updates, state.mu

    rng = np.random.default_rng(0)
    grads = [
        jax.tree.map(lambda x: rng.standard_normal(x.shape).astype(np.float32), params)
        for _ in range(2)
    ]
    u_unrolled, mu_unrolled = run(params, grads)
    u_stacked, mu_stacked = run(stacked, [stack_layers(g, segments) for g in grads])
    # Stacked kernels are orthogonalised layer by layer: unstacked, they are
    # the unrolled updates (a joint NS over the stack would differ).
    assert _max_rel(unstack_layers(u_stacked), u_unrolled) < 1e-5
    assert _max_rel(unstack_layers(mu_stacked), mu_unrolled) < 1e-6
