"""NBS with a ViT-tiny encoder, for CPU work and ablations.

Decoder channels are our choice (Depth-Anything-V2 ViT-S channels).
"""

from nbs_jax.config import base_config


def get_config():
    c = base_config()
    c.name = "nbs_tiny"
    c.resolution = (140, 252)
    c.model.size = "tiny"
    c.model.pos_grid = 37
    c.model.decoder.features = 64
    c.model.decoder.out_channels = (48, 96, 192, 384)
    return c
