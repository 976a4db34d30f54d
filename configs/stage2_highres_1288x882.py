"""Paper stage 2 ("High-Resolution Adaptation"), step 1 of 4: 1288x882.

    nbs train --config stage2_highres_1288x882 --workdir runs/stage2_highres_1288x882

Paper: branch from the stage-1 model; several steps of growing resolution up
to 1932x1330 while the PE grid is progressively upsampled to 296x296; the
16-dataset mixture; the encoder's LR at 10% of the rest; bf16 for the
intermediate steps (128 A100s), fp32 for the final polish (64 H100s).

OUR CHOICES (the paper gives none of them): the steps 1288x882 -> 1610x1106 ->
1932x1330 (bf16) -> 1932x1330 (fp32 polish), each with its PE grid scaled
with the image width from 148 at 966 (197, 247, 296, 296; each step resamples
the previous step's trained grid); 20k steps per step (5k for the polish), a
1k-step warmup each, the mixture weights of `nbs_jax.data.mixtures.stage2`,
and the batch sizes. Later steps are this config plus their changes.
"""

from nbs_jax.config import load_config
from nbs_jax.data import mixtures


def get_config():
    c = load_config("stage1_base")  # model, optimizer and precision of stage 1
    c.name = "stage2_highres_1288x882"
    c.resolution = (882, 1288)  # OUR CHOICE: 92 x 63 patches, the final aspect ratio
    c.model.pos_grid = 197  # OUR CHOICE: 148 * 1288 / 966

    # Branch from stage 1: the whole model, its 148x148 grid resampled to 197x197.
    c.init_from.checkpoint = "runs/stage1_base"
    c.init_from.parts = ()  # everything
    c.init_from.pos_embed = "resample"

    c.data.train = mixtures.stage2("data")  # paper: 16 datasets; weights OUR CHOICE
    c.optim.lr_multipliers = (("encoder", 0.1),)  # paper: encoder LR at 10%
    c.optim.peak_lr = 1.46e-4  # OUR CHOICE: stage 1's peak (the paper gives none)
    c.optim.warmup_steps = 1_000  # OUR CHOICE
    c.optim.total_steps = 20_000  # OUR CHOICE
    c.train.steps = 20_000  # OUR CHOICE
    c.train.batch_size = 64  # OUR CHOICE
    c.eval.batch_size = 64
    return c
