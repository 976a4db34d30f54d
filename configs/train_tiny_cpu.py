"""Training smoke config for CPU: the tiny NBS on procedural synthetic pairs.

    nbs train --config configs/train_tiny_cpu.py --workdir runs/tiny

Everything here is our choice, sized so that a laptop sees the loss fall within
minutes; it runs the same loop, sharding, optimizer and checkpoints as the
paper-scale stages. `--set mesh.fsdp=2` etc. splits it over
`--xla_force_host_platform_device_count` CPU devices.
"""

from nbs_jax.config import base_config
from nbs_jax.data import mixtures


def get_config():
    c = base_config()
    c.name = "train_tiny_cpu"
    c.resolution = (112, 224)  # 8 x 16 patches per view
    c.model.size = "tiny"
    c.model.pos_grid = 16
    c.model.decoder.features = 64
    c.model.decoder.out_channels = (48, 96, 192, 384)

    c.data.train = mixtures.synthetic(100_000, seed=0, max_disp=48)
    c.data.workers = 1  # one grain worker renders while the main process trains
    c.data.augment.enabled = False  # plain random crops: the quickest signal

    c.train.steps = 2000
    c.train.batch_size = 8
    c.train.log_every = 10
    c.optim.peak_lr = 5e-4  # small models take a larger LR than the paper's ViT-L
    c.optim.warmup_steps = 100
    c.optim.total_steps = 2000

    c.checkpoint.every = 250
    c.checkpoint.keep = 2
    c.eval.every = 500
    c.eval.samples = 32
    c.eval.batch_size = 8
    return c
