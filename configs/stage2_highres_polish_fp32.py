"""Paper stage 2, step 4 of 4: the final high-resolution polish in full fp32.

    nbs train --config stage2_highres_polish_fp32 --workdir runs/stage2_highres_polish_fp32

Paper: "the final high-resolution polish is conducted in full precision
(float32) on 64 H100 GPUs". Same model and grid as step 3, fresh optimizer.
"""

from nbs_jax.config import load_config


def get_config():
    c = load_config("stage2_highres_1932x1330")
    c.name = "stage2_highres_polish_fp32"
    c.model.dtype = "float32"  # paper: fp32
    c.init_from.checkpoint = "runs/stage2_highres_1932x1330"
    c.init_from.pos_embed = "exact"  # same 296 grid: nothing to resample
    c.optim.peak_lr = 1.46e-5  # OUR CHOICE: a short, gentle polish
    c.optim.warmup_steps = 500  # OUR CHOICE
    c.optim.total_steps = 5_000  # OUR CHOICE
    c.train.steps = 5_000  # OUR CHOICE
    return c
