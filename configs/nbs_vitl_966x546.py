"""The paper's base model: ViT-L/14 with registers, 148x148 PE grid, 966x546."""

from nbs_jax.config import base_config


def get_config():
    c = base_config()
    c.name = "nbs_vitl_966x546"
    c.resolution = (546, 966)
    c.model.size = "L"
    c.model.pos_grid = 148
    return c
