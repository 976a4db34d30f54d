"""Paper stage 1 ("Base Model Pretraining"): ViT-L/14 + DPT at 966x546.

    nbs convert dinov2 --src dinov2_vitl14_reg4_pretrain.pth --config stage1_base \\
        --out weights/dinov2_vitl14_reg4
    nbs train --config stage1_base --workdir runs/stage1_base

Paper: DINOv2-initialised encoder with its 37x37 PE grid upsampled to 148x148
(done by the converter), 966x546, FSD only, 170k steps, Muon-AdamW at peak LR
1.46e-4 with a 7k-step linear warmup then cosine, bf16 mixed precision, on 128
A100s. Values marked OUR CHOICE are not in the paper.
"""

from nbs_jax.config import base_config
from nbs_jax.data import mixtures


def get_config():
    c = base_config()
    c.name = "stage1_base"
    c.resolution = (546, 966)  # paper: 966x546 (W x H)
    c.model.size = "L"
    c.model.pos_grid = 148  # paper
    c.model.dtype = "bfloat16"  # paper: bf16 mixed precision (params stay fp32)
    c.model.remat = True  # OUR CHOICE: per-block remat to fit larger per-device batches

    # The converted DINOv2 encoder; the decoder and view embedding start fresh.
    c.init_from.checkpoint = "weights/dinov2_vitl14_reg4"  # from `nbs convert dinov2`
    c.init_from.parts = ("encoder",)

    c.data.train = mixtures.fsd_only("data")  # paper: FSD only

    c.train.steps = 170_000  # paper
    c.train.batch_size = 128  # OUR CHOICE: the paper gives none (1 pair per A100)
    c.optim.optimizer = "muon_adamw"  # paper
    c.optim.peak_lr = 1.46e-4  # paper
    c.optim.warmup_steps = 7_000  # paper
    c.optim.total_steps = 170_000  # paper: cosine over the whole stage
    c.optim.end_lr_ratio = 0.0  # OUR CHOICE: the paper gives no floor

    c.mesh.data = -1  # OUR CHOICE: data parallel (fp32 params + Muon/Adam state fit an A100)
    c.checkpoint.every = 2_000  # OUR CHOICE
    c.checkpoint.keep = 3
    c.eval.every = 5_000  # OUR CHOICE: held-out synthetic pairs at 966x546
    c.eval.batch_size = 128
    c.train.log_every = 50
    return c
