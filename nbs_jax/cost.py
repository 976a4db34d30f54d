"""What a forward pass costs: XLA's count, and an analytic matmul count to check it.

Everything here works on abstract shapes (`jax.eval_shape`, lowering), so the
ViT-L configs are costed on a laptop without allocating their weights.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import jax
import jax.numpy as jnp

from nbs_jax.config import ConfigDict
from nbs_jax.model import abstract_params, build_model, count_params
from nbs_jax.model.config import global_layers, vit_size


@dataclass(frozen=True)
class ForwardCost:
    params: int
    resolution: tuple[int, int]
    tokens_per_image: int
    flops_forward: float  # XLA cost analysis of the jitted forward
    encoder_linear_flops: float  # analytic: patch embed, qkv, out, MLP
    attention_flops: float  # analytic: QK^T and PV of local and global layers
    decoder_flops: float  # XLA cost analysis of the DPT decoder alone

    @property
    def matmul_flops_outside_attention(self) -> float:
        return self.encoder_linear_flops + self.decoder_flops

    @property
    def matmul_flops(self) -> float:
        return self.matmul_flops_outside_attention + self.attention_flops

    def as_dict(self) -> dict:
        out = asdict(self)
        out["resolution"] = list(self.resolution)
        out["matmul_flops_outside_attention"] = self.matmul_flops_outside_attention
        out["matmul_flops"] = self.matmul_flops
        return out


def xla_flops(fn, *args) -> float:
    """FLOPs of `jax.jit(fn)(*args)` from XLA's cost analysis of the lowered HLO;
    args may be ShapeDtypeStructs."""
    analysis = jax.jit(fn).lower(*args).cost_analysis()
    if isinstance(analysis, (list, tuple)):  # older jax returned one dict per device
        analysis = analysis[0]
    return float(analysis["flops"])


def forward_cost(config: ConfigDict, batch: int = 1) -> ForwardCost:
    # Count with the plain XLA attention and unrolled layers: the blocked
    # attention and scanned layers run in loops, whose bodies XLA's cost
    # analysis counts once. The arithmetic is the same.
    model = build_model(config, attention="xla", scan_layers=False)
    params = abstract_params(config, model)
    h, w = config.resolution
    p = config.model.patch_size
    grid = (h // p, w // p)
    image = jax.ShapeDtypeStruct((batch, h, w, 3), jnp.float32)
    flops = xla_flops(lambda prm, a, b: model.apply({"params": prm}, a, b), params, image, image)

    size = vit_size(config.model)
    d, f, depth = size.width, size.mlp_dim, size.depth
    patches = grid[0] * grid[1]
    n = 1 + config.model.num_registers + patches
    views = 2
    tokens = views * n * batch
    linear = 2 * tokens * (4 * d * d + 2 * d * f) * depth
    linear += 2 * views * batch * patches * (p * p * 3) * d
    n_global = len(global_layers(config.model.attention_schedule, depth))
    local_attn = 4 * views * n * n * d * batch  # per local layer: QK^T and PV per view
    global_attn = 4 * (views * n) ** 2 * d * batch
    attention = (depth - n_global) * local_attn + n_global * global_attn

    tokens_in = [jax.ShapeDtypeStruct((batch, patches, d), model.decoder.dtype)] * 4
    decoder = xla_flops(
        lambda prm, t: model.decoder.apply({"params": prm}, t, grid), params["decoder"], tokens_in
    )
    return ForwardCost(
        params=count_params(params),
        resolution=(h, w),
        tokens_per_image=n,
        flops_forward=flops,
        encoder_linear_flops=float(linear),
        attention_flops=float(attention),
        decoder_flops=decoder,
    )
