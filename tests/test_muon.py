"""Our Muon transform: Newton-Schulz, matrix views, RMS scaling, and agreement
with optax.contrib.muon and with a NumPy transcription of Moonshot's rule."""

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from optax.contrib import MuonDimensionNumbers
from optax.contrib import muon as optax_muon

from nbs_jax.optim.muon import MatrixSpec, muon, newton_schulz, orthogonalize, scale_by_muon

# The quintic's singular values oscillate in about [0.68, 1.2] once converged.
BAND = (0.65, 1.25)


def _svals(x) -> np.ndarray:
    return np.linalg.svd(np.asarray(x, np.float64), compute_uv=False)


def _normal(rng, shape):
    return jnp.asarray(rng.standard_normal(shape), jnp.float32)


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.bfloat16])
@pytest.mark.parametrize("shape", [(32, 96), (96, 32)], ids=["wide", "tall"])
def test_newton_schulz_singular_values_in_band(shape, dtype):
    out = newton_schulz(_normal(np.random.default_rng(0), shape), dtype=dtype)
    assert out.shape == shape and out.dtype == jnp.float32
    s = _svals(out)
    assert BAND[0] < s.min() and s.max() < BAND[1], (s.min(), s.max())


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.bfloat16])
def test_newton_schulz_square_with_spread_spectrum(dtype):
    rng = np.random.default_rng(1)
    n = 48
    u, _ = np.linalg.qr(rng.standard_normal((n, n)))
    v, _ = np.linalg.qr(rng.standard_normal((n, n)))
    x = (u * np.logspace(-2, 0, n)) @ v.T  # condition number 100
    s = _svals(newton_schulz(jnp.asarray(x, jnp.float32), dtype=dtype))
    assert BAND[0] < s.min() and s.max() < BAND[1], (s.min(), s.max())


def test_newton_schulz_square_gaussian():
    # A square Gaussian's smallest singular values are ~n^-1.5 of its Frobenius
    # norm, too small for 5 steps to lift (slope 3.4445 per step); the rest lands in band.
    s = _svals(newton_schulz(_normal(np.random.default_rng(2), (64, 64))))
    assert s.max() < BAND[1]
    assert np.mean((s > BAND[0]) & (s < BAND[1])) > 0.95


def test_newton_schulz_rejects_non_matrix():
    with pytest.raises(ValueError, match="matrix"):
        newton_schulz(jnp.ones((2, 3, 4)))


def test_orthogonalize_uses_declared_matrix_view():
    rng = np.random.default_rng(3)
    qkv = _normal(rng, (16, 2, 8))  # (D, H, hd) -> (D, H*hd)
    got = orthogonalize(qkv, MatrixSpec(fan_in=(0,), fan_out=(1, 2)))
    np.testing.assert_allclose(got, newton_schulz(qkv.reshape(16, 16)).reshape(16, 2, 8), atol=1e-6)

    out = _normal(rng, (2, 8, 24))  # (H, hd, D) -> (H*hd, D)
    got = orthogonalize(out, MatrixSpec(fan_in=(0, 1), fan_out=(2,)))
    np.testing.assert_allclose(got, newton_schulz(out.reshape(16, 24)).reshape(2, 8, 24), atol=1e-6)

    # A fan-out axis before a fan-in axis: the view is transposed, then undone.
    w = _normal(rng, (24, 16))
    got = orthogonalize(w, MatrixSpec(fan_in=(1,), fan_out=(0,)))
    np.testing.assert_allclose(got, newton_schulz(w.T).T, atol=1e-6)


def test_orthogonalize_maps_over_stack_axis():
    stack = _normal(np.random.default_rng(4), (3, 16, 2, 8))  # nn.scan layers of qkv kernels
    spec = MatrixSpec(fan_in=(0,), fan_out=(1, 2)).shifted(1)
    assert spec == MatrixSpec(fan_in=(1,), fan_out=(2, 3), batch=(0,))
    got = orthogonalize(stack, spec)
    for i in range(3):
        want = newton_schulz(stack[i].reshape(16, 16)).reshape(16, 2, 8)
        np.testing.assert_allclose(got[i], want, atol=1e-6)


@pytest.mark.parametrize(
    "spec", [MatrixSpec((0,), (1,)), MatrixSpec((0,), (0, 1)), MatrixSpec((), (0, 1))]
)
def test_matrix_spec_must_cover_every_axis_once(spec):
    with pytest.raises(ValueError, match="exactly"):
        spec.check((4, 5, 6))


def test_update_rms_matches_moonshot_target():
    rng = np.random.default_rng(5)
    shapes = {"wide": (32, 128), "tall": (128, 32), "qkv": (64, 4, 16), "out": (4, 16, 64)}
    specs = {
        "wide": MatrixSpec((0,), (1,)),
        "tall": MatrixSpec((0,), (1,)),
        "qkv": MatrixSpec((0,), (1, 2)),
        "out": MatrixSpec((0, 1), (2,)),
    }
    params = {k: _normal(rng, s) for k, s in shapes.items()}
    grads = {k: _normal(rng, s) for k, s in shapes.items()}
    lr = 1e-2
    tx = muon(lr, specs)
    updates, _ = tx.update(grads, tx.init(params), params)
    for name, u in updates.items():
        rms = float(jnp.sqrt(jnp.mean(u**2)))
        # 0.2 * lr exactly if every singular value were 1; the quintic leaves
        # them in [0.68, 1.2] with most near 0.8-1.
        assert 0.8 * 0.2 * lr < rms < 1.02 * 0.2 * lr, (name, rms / lr)

    # Keller Jordan's rule only changes the per-matrix factor.
    keller = muon(lr, specs, scale_rule="keller")
    k_updates, _ = keller.update(grads, keller.init(params), params)
    for name in ("wide", "tall"):
        fan_in, fan_out = shapes[name]
        ratio = 0.2 * np.sqrt(max(fan_in, fan_out)) / np.sqrt(max(1, fan_out / fan_in))
        np.testing.assert_allclose(updates[name], ratio * k_updates[name], rtol=1e-5, atol=1e-9)


def _random_tree(rng):
    params = {
        "dense": _normal(rng, (24, 40)),
        "tall": _normal(rng, (40, 24)),
        "query": _normal(rng, (24, 2, 8)),
        "out": _normal(rng, (2, 8, 24)),
        "stacked": _normal(rng, (3, 24, 16)),
    }
    specs = {
        "dense": MatrixSpec((0,), (1,)),
        "tall": MatrixSpec((0,), (1,)),
        "query": MatrixSpec((0,), (1, 2)),
        "out": MatrixSpec((0, 1), (2,)),
        "stacked": MatrixSpec((1,), (2,), batch=(0,)),
    }
    return params, specs


def _run(tx, params, grads_per_step):
    state = tx.init(params)
    step = jax.jit(tx.update)
    history = []
    for grads in grads_per_step:
        updates, state = step(grads, state, params)
        params = optax.apply_updates(params, updates)
        history.append(updates)
    return params, history


@pytest.mark.parametrize("nesterov", [True, False])
def test_matches_optax_contrib_muon(nesterov):
    """optax bias-corrects the momentum; with bias_correction=True our update
    is the same function, so the two agree step by step."""
    rng = np.random.default_rng(6)
    params, specs = _random_tree(rng)
    dims = {
        "dense": MuonDimensionNumbers(0, 1),
        "tall": MuonDimensionNumbers(0, 1),
        "query": MuonDimensionNumbers((0,), (1, 2)),
        "out": MuonDimensionNumbers((0, 1), (2,)),
        "stacked": MuonDimensionNumbers(1, 2),  # axis 0 is implicitly batch
    }
    grads = [jax.tree.map(lambda p: _normal(rng, p.shape), params) for _ in range(10)]
    kwargs = dict(weight_decay=0.1, beta=0.95, nesterov=nesterov)
    ours = muon(3e-3, specs, bias_correction=True, **kwargs)
    ref = optax_muon(3e-3, consistent_rms=0.2, muon_weight_dimension_numbers=dims, **kwargs)
    p_ours, h_ours = _run(ours, params, grads)
    p_ref, h_ref = _run(ref, params, grads)
    for u_ours, u_ref in zip(h_ours, h_ref, strict=True):
        for name in params:
            np.testing.assert_allclose(u_ours[name], u_ref[name], atol=1e-5, rtol=0)
    for name in params:
        np.testing.assert_allclose(p_ours[name], p_ref[name], atol=1e-5, rtol=0)


def _numpy_newton_schulz(g):
    a, b, c = 3.4445, -4.7750, 2.0315
    x = g.T if g.shape[0] > g.shape[1] else g
    x = x / (np.linalg.norm(x) + 1e-8)
    for _ in range(5):
        gram = x @ x.T
        x = a * x + (b * gram + c * gram @ gram) @ x
    return x.T if g.shape[0] > g.shape[1] else x


def test_default_matches_numpy_moonshot_rule():
    """Moonshot's Algorithm 1 with Nesterov, as in their reference code:
    M <- mu M + G; U = G + mu M; W <- W - lr (0.2 sqrt(max(A, B)) NS(U) + wd W)."""
    rng = np.random.default_rng(7)
    params, specs = _random_tree(rng)
    grads = [jax.tree.map(lambda p: _normal(rng, p.shape), params) for _ in range(10)]
    lr, wd, mu = 3e-3, 0.1, 0.95
    p_ours, _ = _run(muon(lr, specs, weight_decay=wd, beta=mu), params, grads)

    # Each parameter as the list of matrices the spec says it is.
    to_mats = {
        "dense": lambda x: [x],
        "tall": lambda x: [x],
        "query": lambda x: [x.reshape(24, 16)],
        "out": lambda x: [x.reshape(16, 24)],
        "stacked": lambda x: list(x),
    }
    for name, p in params.items():
        ws = [m.astype(np.float64) for m in to_mats[name](np.asarray(p))]
        ms = [np.zeros_like(w) for w in ws]
        for g_tree in grads:
            for i, g in enumerate(to_mats[name](np.asarray(g_tree[name], np.float64))):
                ms[i] = mu * ms[i] + g
                u = g + mu * ms[i]
                scale = 0.2 * np.sqrt(max(ws[i].shape))
                ws[i] = ws[i] - lr * (scale * _numpy_newton_schulz(u) + wd * ws[i])
        want = np.stack(ws).reshape(p.shape)
        np.testing.assert_allclose(p_ours[name], want, atol=1e-5, rtol=0)


def test_momentum_state_mirrors_param_shapes_and_dtype():
    params, specs = _random_tree(np.random.default_rng(8))
    state = scale_by_muon(specs).init(params)
    assert jax.tree.map(lambda x: (x.shape, x.dtype), state.mu) == jax.tree.map(
        lambda x: (x.shape, x.dtype), params
    )
    bf16 = scale_by_muon(specs, mu_dtype=jnp.bfloat16).init(params)
    assert all(x.dtype == jnp.bfloat16 for x in jax.tree.leaves(bf16.mu))


def test_bf16_newton_schulz_close_to_fp32():
    params, specs = _random_tree(np.random.default_rng(9))
    params = {k: params[k] for k in ("query", "stacked")}
    specs = {k: specs[k] for k in params}
    grads = jax.tree.map(lambda p: p * 0.5, params)
    tx32, tx16 = scale_by_muon(specs), scale_by_muon(specs, ns_dtype=jnp.bfloat16)
    u32, _ = jax.jit(tx32.update)(grads, tx32.init(params))
    u16, _ = jax.jit(tx16.update)(grads, tx16.init(params))
    for name in params:
        assert u16[name].dtype == jnp.float32
        # bf16 keeps ~3 significant digits; five iterations compound it to a few %.
        rel = jnp.linalg.norm(u16[name] - u32[name]) / jnp.linalg.norm(u32[name])
        assert rel < 0.1, (name, float(rel))


def test_parameter_without_spec_is_an_error():
    params = {"w": jnp.ones((4, 6)), "b": jnp.ones((6,))}
    tx = scale_by_muon({"w": MatrixSpec((0,), (1,)), "b": None})
    with pytest.raises(ValueError, match="without a MatrixSpec"):
        tx.update(params, tx.init(params))


def test_inside_optax_partition():
    """Leaves hidden by optax.partition reach Muon as MaskedNode and pass through."""
    params = {"w": jnp.ones((4, 6)) + jnp.eye(4, 6), "b": jnp.ones((6,))}
    specs = {"w": MatrixSpec((0,), (1,)), "b": None}
    tx = optax.partition(
        {"muon": scale_by_muon(specs), "sgd": optax.identity()}, {"w": "muon", "b": "sgd"}
    )
    grads = {"w": params["w"], "b": jnp.full((6,), 3.0)}
    updates, _ = tx.update(grads, tx.init(params))
    np.testing.assert_array_equal(updates["b"], grads["b"])
    assert not np.allclose(updates["w"], grads["w"])


def _muon_direction(shapes, distributed):
    from nbs_jax.optim import ADAMW, MUON, matrix_specs, param_labels

    return optax.partition(
        {
            MUON: scale_by_muon(matrix_specs(shapes), distributed=distributed),
            ADAMW: optax.scale_by_adam(),
        },
        param_labels(shapes),
    )


@pytest.mark.parametrize("mesh", [("mesh.data=8",), ("mesh.data=2", "mesh.fsdp=4")])
def test_distributed_newton_schulz_is_the_replicated_update(mesh):
    """On 8 devices (data 8, and fsdp 4 x data 2) the bank-split Newton-Schulz
    gives the replicated update, and each device runs a fraction of it."""
    from helpers import TINY_MODEL, random_params

    from nbs_jax.config import load_config
    from nbs_jax.model import abstract_params, param_logical_axes
    from nbs_jax.train import mesh as mesh_lib
    from nbs_jax.train import partitioning

    config = load_config("nbs_tiny", [*TINY_MODEL, "mesh.fsdp_min_size=64", *mesh])
    devices = mesh_lib.make_mesh(config.mesh)
    rules = partitioning.logical_rules(config.mesh, devices)
    shapes = abstract_params(config)
    shardings = partitioning.tree_shardings(
        param_logical_axes(config), shapes, devices, rules, config.mesh.fsdp_min_size
    )
    params, grads = (jax.device_put(random_params(config, s), shardings) for s in (0, 1))

    def run(distributed):
        tx = _muon_direction(shapes, distributed)
        step = lambda p, g: tx.update(g, tx.init(p), p)[0]
        with jax.set_mesh(devices):
            jitted = jax.jit(step, in_shardings=(shardings, shardings), out_shardings=shardings)
            compiled = jitted.lower(params, grads).compile()
            flops = compiled.cost_analysis()
            flops = (flops[0] if isinstance(flops, (list, tuple)) else flops)["flops"]
            return compiled(params, grads), flops

    (split, split_flops), (whole, whole_flops) = run(True), run(False)
    for a, b in zip(jax.tree.leaves(split), jax.tree.leaves(whole), strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-5)
    assert split_flops < 0.6 * whole_flops, (split_flops, whole_flops)
