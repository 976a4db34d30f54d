"""Muon: momentum orthogonalised by Newton-Schulz, as an optax transform.

For a matrix parameter W with gradient G, one step is

    M <- beta * M + (1 - beta) * G                      (momentum, EMA form)
    U <- beta * M + (1 - beta) * G   (Nesterov)  or  M
    O <- NS5(U / |U|_F) * scale(fan_in, fan_out)
    W <- W - lr * (O + wd * W)                          (decoupled weight decay)

NS5 is Keller Jordan's quintic Newton-Schulz iteration; it pushes every
singular value of the normalised U into roughly [0.68, 1.2], an approximate
polar factor at a handful of matmuls. `scale` is Moonshot's update-RMS match
(Liu et al. 2025), 0.2 * sqrt(max(fan_in, fan_out)): the orthogonalised update
then has an RMS of about 0.2, like AdamW's, so AdamW's learning rate and weight
decay carry over. Keller Jordan's rule sqrt(max(1, fan_out / fan_in)) is the
alternative; it needs its own, much larger, learning rate (~0.02).

Momentum conventions. Moonshot writes M <- beta * M + G and U = G + beta * M;
that is our EMA form times 1 / (1 - beta), and the Frobenius normalisation
before NS removes any constant factor, so both give the same update. Neither
bias-corrects. `optax.contrib.muon` does: it divides M by (1 - beta^(t+1)) and
G by (1 - beta^t) inside the Nesterov sum, which changes the direction of the
first few dozen updates. `bias_correction=True` reproduces that convention so
the two can be checked against each other; the default follows the paper's
reference (Moonshot/Keller Jordan).

Which axes of a parameter form the matrix is declared per leaf by a
`MatrixSpec`, never guessed from `ndim == 2`: an attention kernel (D, H, hd)
is the matrix (D, H*hd), an output kernel (H, hd, D) is (H*hd, D), and a
layer-stacked kernel's leading axis is a batch axis that NS maps over.

Distributed Newton-Schulz (`distributed=True`, the default). Under data
parallelism every device holds the whole gradient, so a plain SPMD program
has every device orthogonalise every matrix: for ViT-L about 7 TFLOP a
step, done N times over on N devices. Instead, the matrices of one shape
are stacked into a bank (modded-nanogpt's layout), padded with zero
matrices to a multiple of the mesh's device count, and the bank is
constrained to be split along its matrix axis over every mesh axis: each
device iterates on 1/N of the matrices, and XLA gathers the results where
the parameters need them. Each matrix goes through the same iteration, so
the update is the replicated one up to float rounding. Outside a mesh, or on
a mesh of one device, nothing changes.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from typing import Any, Literal, NamedTuple

import jax
import jax.numpy as jnp
import optax
from jax.sharding import PartitionSpec

NS_COEFFS = (3.4445, -4.7750, 2.0315)
ScaleRule = Literal["moonshot", "keller"]
SCALE_RULES = ("moonshot", "keller")


@dataclasses.dataclass(frozen=True)
class MatrixSpec:
    """How a parameter is viewed as a (stack of) matrix (fan_in, fan_out).

    `fan_in` are the axes contracted with the layer's input, `fan_out` the
    axes of its output and `batch` independent axes (e.g. the layer axis of an
    `nn.scan` stack) that Newton-Schulz maps over. Together they must name
    every axis exactly once.
    """

    fan_in: tuple[int, ...]
    fan_out: tuple[int, ...]
    batch: tuple[int, ...] = ()

    def check(self, shape: Sequence[int]) -> None:
        axes = sorted(self.fan_in + self.fan_out + self.batch)
        if axes != list(range(len(shape))) or not self.fan_in or not self.fan_out:
            raise ValueError(
                f"{self} must name each axis of a shape-{tuple(shape)} parameter exactly "
                "once, with at least one fan-in and one fan-out axis"
            )

    def fans(self, shape: Sequence[int]) -> tuple[int, int]:
        return math.prod(shape[a] for a in self.fan_in), math.prod(shape[a] for a in self.fan_out)

    def shifted(self, n: int) -> MatrixSpec:
        """The same matrix view behind `n` new leading batch axes."""
        return MatrixSpec(
            fan_in=tuple(a + n for a in self.fan_in),
            fan_out=tuple(a + n for a in self.fan_out),
            batch=tuple(range(n)) + tuple(a + n for a in self.batch),
        )


def newton_schulz(
    x: jax.Array,
    steps: int = 5,
    coeffs: tuple[float, float, float] = NS_COEFFS,
    dtype: jnp.dtype | str = jnp.float32,
    eps: float = 1e-8,
) -> jax.Array:
    """Approximate polar factor of a 2-D matrix; returns float32 of x's shape."""
    if x.ndim != 2:
        raise ValueError(f"newton_schulz takes a matrix, got shape {x.shape}")
    a, b, c = coeffs
    # X X^T is the small Gram matrix only when rows <= cols.
    transposed = x.shape[0] > x.shape[1]
    if transposed:
        x = x.T
    x = x.astype(jnp.float32)
    # The norm in float32 even when iterating in bf16: it sets every singular
    # value's start, and bf16 sums of many squares lose digits.
    x = (x / (jnp.linalg.norm(x) + eps)).astype(dtype)

    def step(_, x):
        gram = x @ x.T
        return a * x + (b * gram + c * gram @ gram) @ x

    # A loop, not `steps` unrolled copies: one body per matrix shape to compile
    # (the unrolled ViT-L train step's optimizer compiled in 10.7 s, looped in
    # 6.9 s on XLA:CPU; benchmarks/compile_time.py --parts), and nothing crosses
    # iterations that XLA could have fused.
    x = jax.lax.fori_loop(0, steps, step, x)
    x = x.astype(jnp.float32)
    return x.T if transposed else x


def orthogonalize(
    x: jax.Array,
    spec: MatrixSpec,
    steps: int = 5,
    coeffs: tuple[float, float, float] = NS_COEFFS,
    dtype: jnp.dtype | str = jnp.float32,
    eps: float = 1e-8,
) -> jax.Array:
    """Newton-Schulz on the matrix view of `x` given by `spec`; returns x's shape."""
    spec.check(x.shape)
    perm = spec.batch + spec.fan_in + spec.fan_out
    fan_in, fan_out = spec.fans(x.shape)
    moved = jnp.transpose(x, perm)
    mats = moved.reshape(-1, fan_in, fan_out)
    ns = jax.vmap(lambda m: newton_schulz(m, steps, coeffs, dtype, eps))(mats)
    return jnp.transpose(ns.reshape(moved.shape), tuple(perm.index(i) for i in range(x.ndim)))


def _matrix_view(x: jax.Array, spec: MatrixSpec) -> tuple[jax.Array, Any]:
    """x as a stack of (rows <= cols) matrices, and how to put it back."""
    spec.check(x.shape)
    perm = spec.batch + spec.fan_in + spec.fan_out
    fan_in, fan_out = spec.fans(x.shape)
    moved = jnp.transpose(x, perm)
    mats = moved.reshape(-1, fan_in, fan_out)
    wide = fan_in > fan_out  # newton_schulz's own orientation, so it keeps it
    if wide:
        mats = mats.transpose(0, 2, 1)

    def back(out: jax.Array) -> jax.Array:
        out = out.transpose(0, 2, 1) if wide else out
        return jnp.transpose(out.reshape(moved.shape), tuple(perm.index(i) for i in range(x.ndim)))

    return mats, back


def _mesh_split() -> tuple[tuple[str, ...], int]:
    """The axes of the mesh in force and their device count (no mesh: (), 1)."""
    mesh = jax.sharding.get_abstract_mesh()
    if mesh.empty:
        return (), 1
    return tuple(mesh.axis_names), math.prod(mesh.axis_sizes)


def distributed_orthogonalize(
    xs: Sequence[jax.Array],
    specs: Sequence[MatrixSpec],
    steps: int = 5,
    coeffs: tuple[float, float, float] = NS_COEFFS,
    dtype: jnp.dtype | str = jnp.float32,
    eps: float = 1e-8,
) -> list[jax.Array]:
    """`orthogonalize` of every x, with the work split over the devices of the
    mesh in force (see the module doc); the per-leaf path on one device."""
    axes, devices = _mesh_split()
    if devices == 1:
        return [
            orthogonalize(x, s, steps, coeffs, dtype, eps) for x, s in zip(xs, specs, strict=True)
        ]
    views = [_matrix_view(x, s) for x, s in zip(xs, specs, strict=True)]
    banks: dict[tuple[int, int], list[int]] = {}
    for i, (mats, _) in enumerate(views):
        banks.setdefault(mats.shape[1:], []).append(i)
    out: list[jax.Array | None] = [None] * len(xs)
    for members in banks.values():
        bank = jnp.concatenate([views[i][0] for i in members])
        n = bank.shape[0]
        pad = -n % devices
        bank = jnp.pad(bank, ((0, pad), (0, 0), (0, 0)))
        bank = jax.lax.with_sharding_constraint(bank, PartitionSpec(axes))
        ns = jax.vmap(lambda m: newton_schulz(m, steps, coeffs, dtype, eps))(bank)[:n]
        start = 0
        for i in members:
            mats, back = views[i]
            out[i] = back(ns[start : start + mats.shape[0]])
            start += mats.shape[0]
    return out


def update_scale(shape: Sequence[int], spec: MatrixSpec, rule: ScaleRule, rms: float) -> float:
    """Per-matrix factor applied to the orthogonalised update."""
    fan_in, fan_out = spec.fans(shape)
    if rule == "moonshot":
        return rms * math.sqrt(max(fan_in, fan_out))
    if rule == "keller":
        return math.sqrt(max(1.0, fan_out / fan_in))
    raise ValueError(f"unknown Muon scale rule {rule!r}; expected one of {SCALE_RULES}")


class MuonState(NamedTuple):
    count: jax.Array  # int32 scalar, steps taken
    mu: optax.Updates  # momentum, shaped like the Muon params


def _is_spec(x: Any) -> bool:
    return x is None or isinstance(x, MatrixSpec)


def _map_specs(fn, specs, tree, *rest):
    """`fn(spec, leaf, *rest_leaves)` for Muon leaves; other positions pass through.

    Specs go first, with None as a leaf, so `tree` may hold `optax.MaskedNode`
    where `optax.partition` hid a non-Muon leaf.
    """

    def visit(spec, x, *xs):
        if spec is None:
            if jax.tree.leaves(x):
                raise ValueError(
                    "Muon received a parameter without a MatrixSpec; route it to another "
                    "optimizer (see nbs_jax.optim.labels)"
                )
            return x
        return fn(spec, x, *xs)

    return jax.tree.map(visit, specs, tree, *rest, is_leaf=_is_spec)


def scale_by_muon(
    specs: Any,
    beta: float = 0.95,
    nesterov: bool = True,
    ns_steps: int = 5,
    ns_coeffs: tuple[float, float, float] = NS_COEFFS,
    ns_dtype: jnp.dtype | str = jnp.float32,
    scale_rule: ScaleRule = "moonshot",
    rms_coeff: float = 0.2,
    bias_correction: bool = False,
    mu_dtype: jnp.dtype | str | None = None,
    eps: float = 1e-8,
    distributed: bool = True,
) -> optax.GradientTransformation:
    """Muon's direction: momentum, Newton-Schulz, shape scaling (no LR, no decay).

    Args:
      specs: a tree like the params with a `MatrixSpec` per Muon leaf and None
        elsewhere; positions that are None must reach this transform as
        `optax.MaskedNode` (use it inside `optax.partition`).
      beta: momentum decay.
      nesterov: use the Nesterov look-ahead beta * M + (1 - beta) * G.
      ns_steps, ns_coeffs: the quintic Newton-Schulz iteration.
      ns_dtype: dtype the iteration runs in (bf16 on accelerators is the norm).
      scale_rule: "moonshot" (rms_coeff * sqrt(max(fan_in, fan_out))) or
        "keller" (sqrt(max(1, fan_out / fan_in))).
      rms_coeff: target update RMS of the Moonshot rule.
      bias_correction: optax.contrib.muon's bias-corrected momentum (see module doc).
      mu_dtype: momentum dtype; None keeps the parameter dtype.
      eps: added to the Frobenius norm before dividing.
      distributed: split Newton-Schulz over the devices of the mesh in force
        (see the module doc); the same update, 1/N of the work per device.
    """
    if scale_rule not in SCALE_RULES:
        raise ValueError(f"unknown Muon scale rule {scale_rule!r}; expected one of {SCALE_RULES}")

    def init_fn(params):
        def zeros(spec, p):
            spec.check(p.shape)
            return jnp.zeros(p.shape, mu_dtype or p.dtype)

        return MuonState(count=jnp.zeros([], jnp.int32), mu=_map_specs(zeros, specs, params))

    def update_fn(updates, state, params=None):
        del params
        count = optax.safe_increment(state.count)
        t = count.astype(jnp.float32)

        def momentum(spec, g, mu):
            g32 = g.astype(jnp.float32)
            m = beta * mu.astype(jnp.float32) + (1 - beta) * g32
            if bias_correction and nesterov:
                u = beta * m / (1 - beta ** (t + 1)) + (1 - beta) * g32 / (1 - beta**t)
            elif bias_correction:
                u = m / (1 - beta**t)
            else:
                u = beta * m + (1 - beta) * g32 if nesterov else m
            return u, m.astype(mu.dtype)

        out = _map_specs(momentum, specs, updates, state.mu)
        # `out` holds (direction, momentum) pairs at Muon positions; split them.
        pick = lambda i: lambda s, o: o if s is None else o[i]
        directions = jax.tree.map(pick(0), specs, out, is_leaf=_is_spec)
        new_mu = jax.tree.map(pick(1), specs, out, is_leaf=_is_spec)

        # Orthogonalise all Muon leaves at once, so that a mesh can share the work.
        flat_specs, treedef = jax.tree.flatten(specs, is_leaf=_is_spec)
        flat_u = treedef.flatten_up_to(directions)
        flat_g = treedef.flatten_up_to(updates)
        muon_leaves = [i for i, s in enumerate(flat_specs) if s is not None]
        us = [flat_u[i] for i in muon_leaves]
        ss = [flat_specs[i] for i in muon_leaves]
        if distributed:
            os_ = distributed_orthogonalize(us, ss, ns_steps, ns_coeffs, ns_dtype, eps)
        else:
            os_ = [
                orthogonalize(u, s, ns_steps, ns_coeffs, ns_dtype, eps)
                for u, s in zip(us, ss, strict=True)
            ]
        for i, o in zip(muon_leaves, os_, strict=True):
            g = flat_g[i]
            flat_u[i] = (o * update_scale(g.shape, flat_specs[i], scale_rule, rms_coeff)).astype(
                g.dtype
            )
        new_updates = treedef.unflatten(flat_u)
        return new_updates, MuonState(count=count, mu=new_mu)

    return optax.GradientTransformation(init_fn, update_fn)


def muon(
    learning_rate: optax.ScalarOrSchedule,
    specs: Any,
    weight_decay: float = 0.0,
    weight_decay_mask: Any = None,
    **kwargs: Any,
) -> optax.GradientTransformation:
    """Muon with decoupled weight decay: W <- W - lr * (O + wd * W).

    `kwargs` go to `scale_by_muon`. Every leaf of the tree it is applied to
    needs a spec; chain it with AdamW by path with `nbs_jax.optim.build_optimizer`.
    """
    return optax.chain(
        scale_by_muon(specs, **kwargs),
        optax.add_decayed_weights(weight_decay, weight_decay_mask),
        optax.scale_by_learning_rate(learning_rate),
    )
