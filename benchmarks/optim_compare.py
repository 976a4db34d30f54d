"""Muon-AdamW against plain AdamW on a small ViT, each at its best learning rate.

The model is the project's real encoder (`nbs_jax.model.vit.Encoder`: patch
embedding, positional grid, cls token, pre-norm blocks with LayerScale) at a
small width (64, 4 blocks, 4 heads), with a linear head on the cls token. It
classifies procedural 24x24 images of one of eight shapes (circle, ring,
square, frame, triangle, cross, plus, bar) drawn at a random position, size,
tilt and stroke over a noisy, cluttered background. The training set is
fixed; accuracy and loss are measured on a held-out set.

Both optimizers come from `nbs_jax.optim.build_optimizer` with the project's
defaults (warmup then cosine to 0, weight decay on kernels, clipping); only
`optim.optimizer` and the peak LR differ. Each LR of a small grid per
optimizer is run once (seed 0) for a fixed number of steps; the best LR of
each (by final held-out loss) is rerun with two more seeds. Prints every
run's curve at a few checkpoints and a summary.

    python benchmarks/optim_compare.py                  # the default budget
    python benchmarks/optim_compare.py --steps 200 --adamw-lrs 1e-3,3e-3 --muon-lrs 1e-2
"""

from __future__ import annotations

import argparse
import math
import time

import cv2
import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax

from nbs_jax.config import base_config
from nbs_jax.model.config import ModelConfig
from nbs_jax.model.vit import Encoder
from nbs_jax.optim import build_optimizer

SIZE = 24
SHAPES = ("circle", "ring", "square", "frame", "triangle", "cross", "plus", "bar")


def _polygon(center, radius, angle, n):
    t = angle + 2 * np.pi * np.arange(n) / n
    return np.stack([center[0] + radius * np.cos(t), center[1] + radius * np.sin(t)], 1)


def draw(kind: int, rng: np.random.Generator) -> np.ndarray:
    """One noisy grayscale image in [0, 1] showing shape `kind`."""
    s = 8  # draw at 8x resolution with sub-pixel shifts, then area-downsample
    img = np.zeros((SIZE * s, SIZE * s), np.float32)
    for _ in range(rng.integers(1, 4)):  # clutter: short random strokes
        p = rng.uniform(0, SIZE * s, 4).astype(int)
        cv2.line(
            img,
            (p[0], p[1]),
            (p[0] + (p[2] - p[0]) // 3, p[1] + (p[3] - p[1]) // 3),
            float(rng.uniform(0.2, 0.6)),
            int(rng.integers(s // 2, s)),
        )
    r = rng.uniform(4.5, 8.5) * s
    c = rng.uniform(r + s, SIZE * s - r - s, 2)
    a = rng.uniform(-0.35, 0.35)  # small tilts only: a plus turned 45 degrees is a cross
    value, thick = float(rng.uniform(0.6, 1.0)), int(rng.uniform(1.0, 2.0) * s)
    name = SHAPES[kind]
    pts = lambda n, rad=r: np.round(_polygon(c, rad, a, n)).astype(np.int32)
    if name in ("circle", "ring"):
        cv2.circle(
            img, tuple(np.round(c).astype(int)), int(r), value, -1 if name == "circle" else thick
        )
    elif name in ("square", "frame"):
        cv2.polylines(img, [pts(4)], True, value, thick) if name == "frame" else cv2.fillPoly(
            img, [pts(4)], value
        )
    elif name == "triangle":
        cv2.fillPoly(img, [pts(3)], value)
    elif name in ("cross", "plus"):
        ends = (
            pts(4)
            if name == "plus"
            else np.round(_polygon(c, r, a + np.pi / 4, 4)).astype(np.int32)
        )
        cv2.line(img, tuple(ends[0]), tuple(ends[2]), value, thick)
        cv2.line(img, tuple(ends[1]), tuple(ends[3]), value, thick)
    else:  # bar: one thick stroke
        ends = pts(2)
        cv2.line(img, tuple(ends[0]), tuple(ends[1]), value, 2 * thick)
    img = cv2.resize(img, (SIZE, SIZE), interpolation=cv2.INTER_AREA)
    img = img + rng.normal(0, 0.25, img.shape).astype(np.float32)
    return np.clip(img, 0, 1)


def make_dataset(n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    labels = rng.integers(0, len(SHAPES), n)
    images = np.stack([draw(int(k), rng) for k in labels])
    return np.repeat(images[..., None], 3, axis=-1), labels.astype(np.int32)


class Classifier(nn.Module):
    width: int = 64
    depth: int = 4
    num_heads: int = 4

    @nn.compact
    def __call__(self, images: jax.Array) -> jax.Array:
        config = ModelConfig(
            width=self.width,
            depth=self.depth,
            num_heads=self.num_heads,
            mlp_dim=4 * self.width,
            patch_size=4,
            num_registers=0,
            pos_grid=6,
            view_embedding=False,
            layerscale_init=0.1,  # DINOv2's 1e-5 suits fine-tuning, not training from scratch
        )
        encoder = Encoder(config, name="encoder")
        (tokens,) = encoder(images[:, None], (self.depth - 1,))
        return nn.Dense(len(SHAPES), name="head")(tokens[:, 0, 0])


def loss_fn(params, model, images, labels):
    logits = model.apply({"params": params}, images)
    loss = optax.softmax_cross_entropy_with_integer_labels(logits, labels).mean()
    return loss, jnp.mean(jnp.argmax(logits, -1) == labels)


def train(optimizer, lr, seed, data, args):
    (x_train, y_train), (x_test, y_test) = data
    model = Classifier()
    params = nn.unbox(model.init(jax.random.key(seed), x_train[:2])["params"])
    config = base_config()
    o = config.optim
    o.optimizer, o.peak_lr, o.total_steps = optimizer, lr, args.steps
    o.warmup_steps = args.steps // 10
    tx, _ = build_optimizer(config, params)
    state = tx.init(params)

    @jax.jit
    def step(params, state, images, labels):
        (loss, acc), grads = jax.value_and_grad(loss_fn, has_aux=True)(
            params, model, images, labels
        )
        updates, state = tx.update(grads, state, params)
        return optax.apply_updates(params, updates), state, loss, acc

    evaluate = jax.jit(lambda p, x, y: loss_fn(p, model, x, y))
    rng = np.random.default_rng(seed)
    curve, window = [], []
    marks = {int(round(args.steps * f)) for f in (0.25, 0.5, 0.75, 1.0)}
    for i in range(1, args.steps + 1):
        idx = rng.integers(0, len(y_train), args.batch)
        params, state, loss, _ = step(params, state, x_train[idx], y_train[idx])
        window.append(float(loss))
        if i in marks:
            test_loss, test_acc = evaluate(params, x_test, y_test)
            curve.append((i, float(np.mean(window[-20:])), float(test_loss), float(test_acc)))
    if not all(math.isfinite(c[2]) for c in curve):
        curve[-1] = (curve[-1][0], math.inf, math.inf, 0.0)
    return curve


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--steps", type=int, default=500)
    parser.add_argument("--batch", type=int, default=64)
    parser.add_argument("--train-size", type=int, default=8192)
    parser.add_argument("--test-size", type=int, default=1024)
    # Centred on each optimizer's optimum in a first sweep over 1e-3 .. 3e-2 for both
    # (AdamW's best was 1e-2; Muon-AdamW's 3e-2, the edge, hence its grid reaches 1e-1).
    parser.add_argument("--adamw-lrs", default="3e-3,1e-2,3e-2")
    parser.add_argument("--muon-lrs", default="1e-2,3e-2,1e-1")
    parser.add_argument("--seeds", type=int, default=3, help="seeds for each best LR")
    args = parser.parse_args()
    grids = {
        "adamw": sorted(float(v) for v in args.adamw_lrs.split(",")),
        "muon_adamw": sorted(float(v) for v in args.muon_lrs.split(",")),
    }

    t0 = time.perf_counter()
    data = make_dataset(args.train_size, seed=100), make_dataset(args.test_size, seed=200)
    print(
        f"data: {args.train_size} train / {args.test_size} test images of {SIZE}x{SIZE}, "
        f"{len(SHAPES)} classes "
        f"({time.perf_counter() - t0:.1f} s); {args.steps} steps of batch {args.batch}"
    )

    def report(name, lr, seed, curve, seconds):
        pts = "  ".join(
            f"@{s}: train {tr:.3f} test {te:.3f}/{100 * acc:.1f}%" for s, tr, te, acc in curve
        )
        print(f"{name:>10} lr={lr:.0e} seed={seed}  {pts}  ({seconds:.0f} s)", flush=True)

    results = {}
    for name in ("adamw", "muon_adamw"):
        for lr in grids[name]:
            t0 = time.perf_counter()
            curve = train(name, lr, 0, data, args)
            report(name, lr, 0, curve, time.perf_counter() - t0)
            results[(name, lr, 0)] = curve

    print("\nbest LR per optimizer (by final held-out loss), rerun with more seeds:")
    summary = {}
    for name in ("adamw", "muon_adamw"):
        lrs = grids[name]
        best = min(lrs, key=lambda lr: results[(name, lr, 0)][-1][2])
        if len(lrs) > 1 and best in (lrs[0], lrs[-1]):
            print(f"  note: {name}'s best LR {best:.0e} is at the edge of its grid; widen it")
        finals = [results[(name, best, 0)][-1]]
        for seed in range(1, args.seeds):
            t0 = time.perf_counter()
            curve = train(name, best, seed, data, args)
            report(name, best, seed, curve, time.perf_counter() - t0)
            finals.append(curve[-1])
        summary[name] = (best, finals)

    print("\nsummary (final step, mean over seeds [min, max]):")
    for name, (best, finals) in summary.items():
        test_loss = np.array([f[2] for f in finals])
        acc = 100 * np.array([f[3] for f in finals])
        print(
            f"{name:>10} lr={best:.0e}: held-out loss {test_loss.mean():.3f} "
            f"[{test_loss.min():.3f}, {test_loss.max():.3f}], accuracy {acc.mean():.1f}% "
            f"[{acc.min():.1f}, {acc.max():.1f}] over {len(finals)} seeds"
        )


if __name__ == "__main__":
    main()
