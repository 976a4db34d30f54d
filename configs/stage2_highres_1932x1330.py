"""Paper stage 2, step 3 of 4: the final 1932x1330 with a 296x296 PE grid, bf16.

    nbs train --config stage2_highres_1932x1330 --workdir runs/stage2_highres_1932x1330

At 1932x1330 a global layer attends over ~26k tokens, so attention is the
memory-efficient blocked one (cuDNN flash on GPU: `--set model.attention=cudnn`)
and parameters and optimizer state are sharded (FSDP) within each 8-device node.
"""

from nbs_jax.config import load_config


def get_config():
    c = load_config("stage2_highres_1610x1106")
    c.name = "stage2_highres_1932x1330"
    c.resolution = (1330, 1932)  # paper: 1932x1330, 138 x 95 patches
    c.model.pos_grid = 296  # paper: 296x296, resampled from step 2's 247
    c.model.attention = "blocked"
    c.init_from.checkpoint = "runs/stage2_highres_1610x1106"
    c.train.batch_size = 32  # OUR CHOICE
    c.mesh.fsdp = 8  # OUR CHOICE: FSDP inside an 8-GPU node, data parallel across nodes
    c.eval.batch_size = 32
    return c
