#!/bin/bash
# Train on SLURM GPU nodes: one process per GPU.
#
#   sbatch --nodes=16 launch/slurm_gpu.sbatch --config stage1_base --workdir /shared/runs/stage1_base
#
# JAX's SLURM auto-detection (used by `jax.distributed.initialize()` without
# arguments) assumes ONE PROCESS PER GPU: it takes the process count and id from
# SLURM_NTASKS / SLURM_PROCID, the coordinator from the job's first node, and
# binds process i to the local GPU number SLURM_LOCALID. Hence one task per GPU
# and one GPU per task below. Where SLURM also hides the other GPUs from a task
# (CUDA_VISIBLE_DEVICES holds one GPU, so it is device 0 of that process), the
# auto-detected id would name a GPU the process cannot see, so the task passes
# `--local-device-ids` itself: 0 when it sees one GPU, else SLURM_LOCALID.
# (One process per node driving all its GPUs also works: --ntasks-per-node=1
# --gpus-per-task=8 and `--local-device-ids 0,1,2,3,4,5,6,7`.)
#
# The workdir must be on a filesystem all nodes share. `scancel --signal=TERM` (or
# the scheduler's preemption) makes every process checkpoint the same step and
# exit; resubmitting the job resumes from it (--requeue does that automatically).
#SBATCH --job-name=nbs-train
#SBATCH --ntasks-per-node=8
#SBATCH --gpus-per-task=1
#SBATCH --cpus-per-task=12
#SBATCH --time=48:00:00
#SBATCH --signal=TERM@300
#SBATCH --requeue
#SBATCH --output=%x-%j.out
set -euo pipefail

PYTHON=${NBS_PYTHON:-python3}
export XLA_PYTHON_CLIENT_MEM_FRACTION=${XLA_PYTHON_CLIENT_MEM_FRACTION:-0.92}

# srun starts one `nbs train` per task; each finds its place in the job from
# SLURM's environment (`--distributed on` makes joining explicit).
srun --kill-on-bad-exit=1 bash -c '
  if [[ -n "${CUDA_VISIBLE_DEVICES:-}" && "$CUDA_VISIBLE_DEVICES" != *,* ]]; then
    device=0
  else
    device=$SLURM_LOCALID
  fi
  exec "$0" -m nbs_jax train --distributed on --local-device-ids "$device" "$@"
' "$PYTHON" "$@"
