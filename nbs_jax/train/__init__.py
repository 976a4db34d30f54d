"""Sharded training: from one CPU to many hosts, on JAX's own distributed runtime.

    mesh.py          the (data, fsdp, sequence, tensor) device mesh, hybrid ICI/DCN across slices
    partitioning.py  logical-axis rules (dp, fsdp, tp, fsdp_tp) -> shardings
    state.py         TrainState, born sharded (eval_shape -> shardings -> jit init)
    step.py          the jitted train step (accumulation, mixed precision) and eval step
    loop.py          `train(config, workdir)`: logging, eval, checkpoints, resume, SIGTERM
    checkpointer.py  the orbax CheckpointManager of a run (params, opt_state, data, config)
    init_from.py     starting from another checkpoint (moving between stages)
    writers.py       stdout/tqdm, metrics.jsonl, TensorBoard
    preemption.py    SIGTERM / Ctrl-C handling (JAX's preemption sync across hosts)
    distributed.py   when and how to call `jax.distributed.initialize`

`train` is imported lazily, so that `nbs_jax.train.distributed` can join a
cluster before anything heavier is imported.
"""

from __future__ import annotations

__all__ = ["train"]


def __getattr__(name: str):
    if name == "train":
        from nbs_jax.train.loop import train

        return train
    raise AttributeError(f"module 'nbs_jax.train' has no attribute {name!r}")
