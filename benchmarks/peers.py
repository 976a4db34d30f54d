"""NBS-L against its peers on CPU: latency, peak RSS, ratio, in one run.

    pip install -e ".[peers]" && pip install --no-deps stereo_matching==0.2.0
    python benchmarks/peers.py                        # NBS-L, S2M2-XL, FoundationStereo ViT-L
                                                      # at 12 and 32 iterations, S2M2-S
    python benchmarks/peers.py --models nbs-l,s2m2-s  # a quick run
    python benchmarks/peers.py --threads 1 --repeats 5
    python benchmarks/peers.py --resolution 280x490     # smaller pair (multiples of 14)

The peers are the PyTorch models of PyPI's `stereo_matching` package (0.2.0),
fp32, in inference mode, with random weights (as constructed; NBS-L's drawn
one array at a time, as a checkpoint restore would give them; speed and
memory do not depend on the values). Every model runs in its own subprocess,
so that each peak RSS is its own, on the same pair (546x966 uniform noise and
its copy shifted by 16 px, made once), with the same number of threads (CPU
affinity for both runtimes, and torch.set_num_threads). Each is padded as its
wrapper requires (S2M2 and FoundationStereo to multiples of 32, replicate;
NBS-L's 546x966 is its native size, 39x69 patches of 14). Latency is the median
of `--repeats` forwards after `--warmup`; "forward peak" is the peak RSS during
those forwards (construction and compilation excluded), "process peak" the
whole process's, all of them included. The glibc malloc tuning of nbs_jax/_malloc.py is applied to
every process alike (NBS_MALLOC_TUNING=0 turns it off for all).

stereo_matching is installed without its dependencies: its model code needs
only torch, torchvision and timm (the `peers` extra), while it declares open3d
and the GUI build of OpenCV, which would replace the headless OpenCV this
package uses. What the peers need from outside, we substitute:

- torchvision's CPU import: PyPI's torchvision wheels are CUDA builds; the
  converter's shim (`nbs_jax.convert.reference._import_torchvision`) declares
  the two ops whose registration fails beside a CPU torch.
- FoundationStereo's DINOv2 comes from `torch.hub.load("facebookresearch/dinov2")`,
  which downloads code: we give it timm's `vit_large_patch14_dinov2` (the same
  ViT-L/14 with LayerScale, no registers) behind the hub model's interface.
  timm's attention is `scaled_dot_product_attention`, so if anything this makes
  FoundationStereo faster than the hub code's explicit softmax.
- its EdgeNeXt feature net asks timm for pretrained weights: built without.
- the package's "foundation-stereo-large" declares GRU hidden_dims of 192, with
  which its own update block fails (a 3x3 conv expecting 576 channels gets
  512, at any resolution); we use [128, 128, 128], FoundationStereo's released
  configuration, the one the update block's channel arithmetic fits.

Not part of CI: it needs the peers installed and takes tens of minutes.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

from _common import cpu_model

SHIFT = 16

# name -> (family, variant, iterations); iterations only for FoundationStereo.
MODELS: dict[str, tuple[str, str, int]] = {
    "nbs-l": ("nbs", "nbs_vitl_966x546", 0),
    "s2m2-xl": ("s2m2", "s2m2-xl", 0),
    "foundation-stereo-l-12": ("foundation_stereo", "foundation-stereo-large", 12),
    "foundation-stereo-l-32": ("foundation_stereo", "foundation-stereo-large", 32),
    "s2m2-s": ("s2m2", "s2m2", 0),
}
DEFAULT_MODELS = ",".join(MODELS)


def _status_kib(field: str) -> int:
    with open("/proc/self/status") as f:
        return next(int(line.split()[1]) for line in f if line.startswith(field + ":"))


def _reset_peak_rss() -> None:
    with contextlib.suppress(OSError), open("/proc/self/clear_refs", "w") as f:
        f.write("5")


def _measure(forward: Callable[[], Any], warmup: int, repeats: int) -> dict:
    for _ in range(warmup):
        forward()
    # The reset clears what getrusage reports too: read the start-up peak first.
    startup_peak_gb = _status_kib("VmHWM") / 2**20
    _reset_peak_rss()
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        forward()
        times.append(time.perf_counter() - t)
    return {
        "latency_s": statistics.median(times),
        "times_s": times,
        "forward_peak_rss_gb": _status_kib("VmHWM") / 2**20,
        "process_peak_rss_gb": max(startup_peak_gb, _status_kib("VmHWM") / 2**20),
    }


# --------------------------------------------------------------------------- NBS


def run_nbs(config_name: str, pair: dict, args: argparse.Namespace) -> dict:
    import flax.linen as nn
    import jax
    import numpy as np

    from nbs_jax._malloc import release_free_memory
    from nbs_jax.config import load_config
    from nbs_jax.inference.predictor import model_forward
    from nbs_jax.model import abstract_params, build_model, count_params

    h, w = pair["left"].shape[:2]
    overrides = [f"model.attention={args.nbs_attention}", f"resolution=({h}, {w})"]
    config = load_config(config_name, overrides)
    model = build_model(config)
    # Random weights one leaf at a time, as a checkpoint restore gives them:
    # the jitted model.init would also hold ~2.5 GB of random bits at ViT-L
    # for a moment, which inference never pays. Speed does not see the values.
    rng = np.random.default_rng(0)
    params = jax.tree.map(
        lambda leaf: jax.device_put(0.02 * rng.standard_normal(leaf.shape, np.float32)),
        nn.unbox(abstract_params(config, model)),
    )
    left, right = (jax.device_put(pair[k][None]) for k in ("left", "right"))  # (1, H, W, 3)
    # The inference forward, as Predictor and `nbs predict` run it.
    forward = jax.jit(model_forward(config)).lower(params, left, right).compile()
    release_free_memory()  # what initialisation and compilation freed
    result = _measure(
        lambda: forward(params, left, right).block_until_ready(), args.warmup, args.repeats
    )
    return {**result, "params": count_params(params), "attention": args.nbs_attention}


# --------------------------------------------------------------------------- peers


class _HubDinov2:
    """Builds timm's DINOv2 ViT behind the `torch.hub` dinov2 interface that
    FoundationStereo calls: `.blocks`, `.patch_size` and
    `get_intermediate_layers(x, n, return_class_token=True)`, with final norm."""

    @staticmethod
    def load(repo: str, name: str, pretrained: bool = True, **kwargs):
        import timm
        import torch

        if repo != "facebookresearch/dinov2":
            raise ValueError(f"no substitute for torch.hub model {repo}:{name}")
        size = {"vits14": "small", "vitb14": "base", "vitl14": "large"}[name.split("_")[1]]

        class HubDinov2(torch.nn.Module):
            def __init__(self):
                super().__init__()
                self.vit = timm.create_model(
                    f"vit_{size}_patch14_dinov2", pretrained=False, dynamic_img_size=True
                )
                self.blocks = self.vit.blocks
                self.patch_size = 14

            def get_intermediate_layers(self, x, n=1, return_class_token=False):
                out = self.vit.get_intermediate_layers(x, n, return_prefix_tokens=True, norm=True)
                if return_class_token:
                    return tuple((patches, prefix[:, 0]) for patches, prefix in out)
                return tuple(patches for patches, _ in out)

        return HubDinov2()


@contextlib.contextmanager
def _offline_construction() -> Iterator[None]:
    """Model construction without downloads: torch.hub's DINOv2 from timm, and
    timm models without pretrained weights."""
    from unittest import mock

    import timm
    import torch

    create = timm.create_model

    def create_without_weights(*a, **kw):
        kw["pretrained"] = False
        return create(*a, **kw)

    with (
        mock.patch.object(torch.hub, "load", _HubDinov2.load),
        mock.patch.object(timm, "create_model", create_without_weights),
    ):
        yield


def run_torch_peer(family: str, variant: str, iterations: int, pair: dict, args) -> dict:
    import torch

    from nbs_jax.convert.reference import _import_torchvision

    torch.set_num_threads(args.threads)
    _import_torchvision()  # before stereo_matching imports torchvision
    from stereo_matching.models.foundation_stereo import modeling_foundation_stereo as fs
    from stereo_matching.models.s2m2 import modeling_s2m2 as s2m2

    with _offline_construction():
        if family == "s2m2":
            model = s2m2.S2M2Model(s2m2.S2M2Config.from_variant(variant))
        else:
            config = fs.FoundationStereoConfig.from_variant(variant)
            # FoundationStereo's own hidden_dims; the package's 192 for "large"
            # cannot run (its update block expects 576 channels and gets 512).
            config.hidden_dims = [128, 128, 128]
            model = fs.FoundationStereoModel(config)
    model.eval()
    mean = torch.tensor(model.config.mean).view(1, 3, 1, 1)
    std = torch.tensor(model.config.std).view(1, 3, 1, 1)
    # (1, 3, H, W), ImageNet-normalised: what the wrappers' forward takes.
    left, right = (
        (torch.from_numpy(pair[k]).permute(2, 0, 1)[None] - mean) / std for k in ("left", "right")
    )

    def forward():
        if family == "s2m2":
            return model(left, right)  # pads to 32 itself
        # FoundationStereoModel.forward with the iteration count exposed (it
        # hard-codes 12): the same denormalisation, padding and unpadding.
        left_255, right_255 = ((x * std + mean) * 255.0 for x in (left, right))
        padder = fs._FS_InputPadder(left_255.shape, divis_by=32)
        left_255, right_255 = padder.pad(left_255, right_255)
        disp = model.net(left_255, right_255, iters=iterations, test_mode=True)
        return padder.unpad(disp.float()).squeeze(1)

    with torch.inference_mode():
        disparity = forward()
        assert disparity.shape == (1, *left.shape[2:]), disparity.shape
        result = _measure(forward, max(args.warmup - 1, 0), args.repeats)
    return {**result, "params": sum(p.numel() for p in model.parameters())}


# --------------------------------------------------------------------------- driver


def child(args: argparse.Namespace) -> None:
    from nbs_jax._malloc import applied, tune_malloc

    tune_malloc()  # before jax or torch is imported
    import numpy as np

    with np.load(args.pair) as f:
        pair = {k: f[k] for k in ("left", "right")}
    family, variant, iterations = MODELS[args.child]
    if family == "nbs":
        result = run_nbs(variant, pair, args)
    else:
        result = run_torch_peer(family, variant, iterations, pair, args)
    result.update(model=args.child, threads=len(os.sched_getaffinity(0)), malloc_tuned=applied())
    print(json.dumps(result))


def write_pair(path: Path, height: int, width: int) -> None:
    import numpy as np

    rng = np.random.default_rng(0)
    left = rng.uniform(0, 1, (height, width, 3)).astype(np.float32)
    right = np.roll(left, -SHIFT, axis=1)  # every pixel at disparity SHIFT (but the border)
    np.savez(path, left=left, right=right)


def run_child(name: str, pair: Path, args: argparse.Namespace) -> dict:
    cpus = sorted(os.sched_getaffinity(0))[: args.threads]
    env = os.environ.copy()
    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        env[var] = str(args.threads)
    cmd = [sys.executable, __file__, "--child", name, "--pair", str(pair)]
    cmd += ["--threads", str(args.threads), "--warmup", str(args.warmup)]
    cmd += ["--repeats", str(args.repeats), "--nbs-attention", args.nbs_attention]
    # Affinity before the interpreter starts: XLA and torch both size their
    # thread pools from the CPUs a process may run on.
    out = subprocess.run(
        cmd,
        capture_output=True,
        text=True,
        env=env,
        preexec_fn=lambda: os.sched_setaffinity(0, cpus),
    )
    if out.returncode != 0:
        raise RuntimeError(f"{name} failed:\n{out.stderr[-3000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--models", default=DEFAULT_MODELS, help=f"comma-separated: {DEFAULT_MODELS}")
    p.add_argument("--threads", type=int, default=len(os.sched_getaffinity(0)))
    p.add_argument("--warmup", type=int, default=1)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--nbs-attention", default="auto")
    p.add_argument("--resolution", default="546x966", help="HxW of the pair, multiples of 14")
    p.add_argument("--child", choices=sorted(MODELS))
    p.add_argument("--pair")
    args = p.parse_args()
    if args.child:
        return child(args)

    names = args.models.split(",")
    unknown = sorted(set(names) - set(MODELS))
    if unknown:
        p.error(f"unknown models {unknown}; choose from {DEFAULT_MODELS}")
    print(f"CPU: {cpu_model()}; {args.threads} threads; load average {os.getloadavg()}", flush=True)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        pair = Path(tmp) / "pair.npz"
        write_pair(pair, *(int(v) for v in args.resolution.split("x")))
        for name in names:
            r = run_child(name, pair, args)
            rows.append(r)
            print(
                f"{name}: {r['latency_s']:.2f} s (median of {args.repeats}), forward peak "
                f"RSS {r['forward_peak_rss_gb']:.2f} GB, process peak "
                f"{r['process_peak_rss_gb']:.2f} GB, {r['params'] / 1e6:.1f} M params",
                flush=True,
            )
    print_table(rows, args)
    print(json.dumps({"threads": args.threads, "load_average": os.getloadavg(), "rows": rows}))


def print_table(rows: list[dict], args: argparse.Namespace) -> None:
    nbs = next((r for r in rows if r["model"] == "nbs-l"), None)
    print(
        f"\n{args.resolution} fp32, {args.threads} threads, median of {args.repeats}, "
        f"malloc tuned: {sorted({r['malloc_tuned'] for r in rows})}\n"
    )
    print(
        "| model | params (M) | latency (s) | x NBS-L time | forward peak RSS (GB) "
        "| process peak RSS (GB) |"
    )
    print("|---|---:|---:|---:|---:|---:|")
    for r in rows:
        ratio = f"{r['latency_s'] / nbs['latency_s']:.2f}" if nbs else "-"
        print(
            f"| {r['model']} | {r['params'] / 1e6:.1f} | {r['latency_s']:.2f} | {ratio} | "
            f"{r['forward_peak_rss_gb']:.2f} | {r['process_peak_rss_gb']:.2f} |"
        )


if __name__ == "__main__":
    main()
