"""NBS with a ViT-S encoder, for CPU work and ablations.

Decoder channels follow Depth-Anything-V2's choice for this width.
"""

from nbs_jax.config import base_config


def get_config():
    c = base_config()
    c.name = "nbs_small"
    c.resolution = (546, 966)
    c.model.size = "S"
    c.model.pos_grid = 148
    c.model.decoder.features = 64
    c.model.decoder.out_channels = (48, 96, 192, 384)
    return c
