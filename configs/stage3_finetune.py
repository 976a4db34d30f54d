"""Paper stage 3 ("Benchmark-Specific Fine-Tuning"): from stage 1, at 966x546.

    nbs train --config stage3_finetune --workdir runs/stage3_finetune

Paper: the stage-1 base model, fine-tuned for 36k steps with a "significantly
reduced" LR on FSD + ETH3D + Middlebury (the ETH3D submission). Fresh optimizer.
"""

from nbs_jax.config import load_config
from nbs_jax.data import mixtures


def get_config():
    c = load_config("stage1_base")
    c.name = "stage3_finetune"
    c.init_from.checkpoint = "runs/stage1_base"
    c.init_from.parts = ()  # everything
    c.data.train = mixtures.stage3("data")  # paper: FSD + ETH3D + Middlebury; weights OUR CHOICE
    c.train.steps = 36_000  # paper
    c.optim.total_steps = 36_000  # paper: the stage's length
    c.optim.peak_lr = 1.46e-5  # OUR CHOICE: 0.1x stage 1 (paper: "significantly reduced")
    c.optim.warmup_steps = 1_000  # OUR CHOICE
    c.train.batch_size = 128  # OUR CHOICE
    return c
