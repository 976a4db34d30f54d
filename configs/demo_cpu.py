"""`nbs demo`: a tiny NBS trained from scratch on 2 CPU cores in ~15 minutes.

    nbs demo [--workdir DIR] [--minutes M]

Every value here is our choice for learning to match fast on a CPU, not the
paper's; the `demo` section is read by `nbs_jax.demo` only (`--minutes M`
rescales every length by M / 15). The reasons for each choice and the
measurements behind them are in docs/from_scratch.md.
"""

from nbs_jax.config import ConfigDict, base_config
from nbs_jax.data import mixtures

H, W = 64, 128
MAX_DISP = 16


def get_config() -> ConfigDict:
    c = base_config()
    c.name = "demo_cpu"
    c.resolution = (H, W)

    c.model.size = "test"  # overridden by the explicit sizes below
    c.model.width, c.model.depth, c.model.num_heads, c.model.mlp_dim = 128, 6, 4, 256
    c.model.patch_size = 8
    c.model.num_registers = 1
    c.model.layerscale_init = 1.0
    c.model.attention_schedule = (1, 3, 5)
    c.model.decoder.features = 16
    c.model.decoder.out_channels = (32, 64, 96, 128)
    c.model.decoder.layers = (1, 3, 4, 5)
    c.model.decoder.confidence = True  # the learned confidence, nbs predict's *_conf
    # From-scratch options (benchmarks/matching_ladder.py; see the docstring).
    c.model.rope = True
    c.model.rope_values = True
    c.model.absolute_pos = False  # positions from RoPE alone: no learned grid
    c.model.init.view_embed_std = 1.0
    c.model.init.mimetic_qk = 1.0
    c.model.init.mimetic_vo = 0.5
    c.loss.attention_aux.weight = 1.0
    c.loss.attention_aux.decay_steps = 300

    c.optim.peak_lr = 1.5e-3
    c.optim.warmup_steps = 50
    c.optim.total_steps = 1800
    c.optim.end_lr_ratio = 0.1
    c.optim.weight_decay = 0.0

    c.data.train = mixtures.synthetic(1_000_000, seed=0, max_disp=MAX_DISP)
    c.data.workers = 1  # one grain worker renders and augments beside the trainer
    c.data.shuffle_window = 1000
    c.data.augment.eraser_size = (8, 24)

    c.train.steps = 1800
    c.train.batch_size = 8
    c.train.log_every = 25
    c.train.tensorboard = True

    c.checkpoint.every = 300
    c.checkpoint.keep = 2

    c.eval.every = 600
    c.eval.samples = 64
    c.eval.batch_size = 16
    c.eval.data = f"synthetic:64@seed={c.eval.seed},h={H},w={W},max_disp={MAX_DISP}"

    c.demo = ConfigDict()
    c.demo.minutes = 15.0
    # After training: the harder held-out set, the held-out scenes at other
    # sizes and the confidence's sparsification (nbs_jax.demo.probe).
    c.demo.probe_pairs = 64
    c.demo.resolution_scales = (1.0, 1.5, 2.0)
    return c
