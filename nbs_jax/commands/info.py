"""`nbs info`: parameter count, forward FLOPs and token counts of a config."""

from __future__ import annotations

import argparse
import json

from nbs_jax.commands import add_overrides
from nbs_jax.config import load_config

HELP = "print the parameter count, forward FLOPs and token count of a config"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", required=True, help="config file or name in configs/")
    add_overrides(parser)
    parser.add_argument("--json", action="store_true", help="print one JSON object")


def run(args: argparse.Namespace) -> int:
    from nbs_jax.cost import forward_cost

    config = load_config(args.config, args.overrides)
    cost = forward_cost(config)
    info = {
        "config": config.name,
        "params": cost.params,
        "flops_forward": cost.flops_forward,
        "resolution": list(cost.resolution),
        "tokens_per_image": cost.tokens_per_image,
        "matmul_flops_outside_attention": cost.matmul_flops_outside_attention,
        "attention_flops": cost.attention_flops,
    }
    if args.json:
        print(json.dumps(info))
    else:
        for key, value in info.items():
            if isinstance(value, float):
                value = f"{value / 1e12:.3f} TFLOP"
            print(f"{key:32s} {value}")
    return 0
