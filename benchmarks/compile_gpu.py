"""Stage 1 compiled for an H100 that is not here: XLA:GPU's deviceless AOT.

    python benchmarks/compile_gpu.py [--attention cudnn,pallas_gpu] [--set KEY=VALUE ...]

`jax.experimental.topologies.get_topology_desc(platform="cuda",
target_config=<GpuTargetConfig text>, topology="1x1x1")` gives a
compile-only CUDA device, as in JAX's own AOT tests (autotuning off: there
is no GPU to time candidates on). It needs JAX's CUDA PJRT plugin
(`pip install jax-cuda13-plugin==<jax's version> jax-cuda13-pjrt==<same>`,
130 MB, no NVIDIA runtime wheels) and a CUDA toolkit's `ptxas` on PATH.
Install them in a separate virtualenv: with the plugin present, jax also
tries to start a CUDA client in every other process of that environment.

Each attention is compiled in its own try; the script prints, per attention,
how far it got (lowering, compilation) and, where it compiled, the same
report as `nbs compile` against the H100's datasheet peaks.
"""

from __future__ import annotations

import argparse
import json
import os
import traceback

# Autotuning times candidate kernels on the device; there is none.
os.environ.setdefault("XLA_FLAGS", "--xla_gpu_autotune_level=0")

import jax  # noqa: E402

from nbs_jax.aot import report  # noqa: E402
from nbs_jax.aot.topology import GIB, Chip, Topology  # noqa: E402
from nbs_jax.config import load_config  # noqa: E402
from nbs_jax.train import mesh as mesh_lib  # noqa: E402

# NVIDIA H100 SXM5 80 GB datasheet: 989 TFLOP/s dense bf16, 3.35 TB/s HBM3,
# 900 GB/s NVLink (bidirectional, all links).
H100 = Chip("h100", 989e12, 80 * GIB, 3.35e12, 900e9, 3)

# XLA's GpuTargetConfig for an H100 SXM (the fields of XLA's
# backends/gpu/target_config specs; values from the H100's device query:
# 132 SMs at 1.98 GHz, 50 MiB L2, 228 KiB shared memory per SM).
H100_TARGET = """
gpu_device_info {
  threads_per_block_limit: 1024
  threads_per_warp: 32
  shared_memory_per_block: 49152
  shared_memory_per_core: 233472
  threads_per_core_limit: 2048
  core_count: 132
  fpus_per_core: 128
  block_dim_limit_x: 2147483647
  block_dim_limit_y: 65535
  block_dim_limit_z: 65535
  memory_bandwidth: 3352320000000
  l2_cache_size: 52428800
  clock_rate_ghz: 1.98
  device_memory_size: 84942979072
  shared_memory_per_block_optin: 232448
  cuda_compute_capability {
    major: 9
    minor: 0
  }
  registers_per_core_limit: 65536
  registers_per_block_limit: 65536
}
platform_name: "CUDA"
dnn_version_info {
  major: 9
  minor: 8
}
runtime_version {
  major: 13
  minor: 0
}
device_description_str: "NVIDIA H100 80GB HBM3"
"""


def h100_devices() -> list[jax.Device]:
    from jax.experimental.topologies import get_topology_desc

    desc = get_topology_desc("nbs-h100", "cuda", target_config=H100_TARGET, topology="1x1x1")
    return list(desc.devices)


def attempt(attention: str, sets: list[str]) -> dict:
    """How far stage 1 gets for one H100 with `attention`: the stage reached,
    the report where it compiled, the error where it did not."""
    overrides = ["model.scan_layers=true", f"model.attention={attention}", "train.batch_size=2",
                 "eval.batch_size=2", "mesh.data=1", *sets]  # fmt: skip
    config = report._for_target(load_config("stage1_base", overrides))
    result: dict = {"attention": attention, "overrides": overrides, "stage": "devices"}
    try:
        devs = h100_devices()
        result["device"] = str(devs[0])
        result["stage"] = "lowering"
        mesh = mesh_lib.make_mesh(config.mesh, devs)
        lowered = report.lower_all(config, mesh, ("train_step",))["train_step"]
        result["stage"] = "compiling"
        row, _ = report.report_one("train_step", lowered, config, Topology(H100, (1, 1, 1)), mesh)
        result.update(stage="compiled", report=row)
    except Exception as e:  # every failure is a finding: keep it whole
        result["error"] = f"{type(e).__name__}: {e}"[:2000]
        result["traceback_tail"] = traceback.format_exc()[-1500:]
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--attention", default="cudnn,pallas_gpu")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    for attention in args.attention.split(","):
        result = attempt(attention, args.set)
        if args.json:
            print(json.dumps(result, default=str))
            continue
        print(f"== {attention}: reached {result['stage']}")
        if "report" in result:
            print(report.format_row(result["report"]))
        else:
            print(f"  {result.get('error')}")


if __name__ == "__main__":
    main()
