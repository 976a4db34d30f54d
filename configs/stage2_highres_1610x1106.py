"""Paper stage 2, step 2 of 4: 1610x1106 (see stage2_highres_1288x882 for the plan).

nbs train --config stage2_highres_1610x1106 --workdir runs/stage2_highres_1610x1106
"""

from nbs_jax.config import load_config


def get_config():
    c = load_config("stage2_highres_1288x882")
    c.name = "stage2_highres_1610x1106"
    c.resolution = (1106, 1610)  # OUR CHOICE: 115 x 79 patches
    c.model.pos_grid = 247  # OUR CHOICE: 148 * 1610 / 966, resampled from step 1's 197
    c.init_from.checkpoint = "runs/stage2_highres_1288x882"
    c.train.batch_size = 64  # OUR CHOICE
    return c
