"""The paper's high-resolution model: ViT-L/14, 296x296 PE grid, 1932x1330.

At 1932x1330 the joint sequence of a global layer is ~26k tokens, so the
memory-efficient blocked attention is the default (cuDNN flash on GPU).
"""

from nbs_jax.config import base_config


def get_config():
    c = base_config()
    c.name = "nbs_vitl_1932x1330"
    c.resolution = (1330, 1932)
    c.model.size = "L"
    c.model.pos_grid = 296
    c.model.attention = "blocked"
    return c
