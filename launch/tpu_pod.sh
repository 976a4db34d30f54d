#!/usr/bin/env bash
# Train on a Cloud TPU pod slice: the same `nbs train` on every host (worker).
#
#   launch/tpu_pod.sh TPU_NAME ZONE --config stage1_base --workdir gs://BUCKET/runs/stage1_base \
#       [--set key=value ...]
#
# Every worker runs one process that sees its local TPU chips; `--distributed on`
# makes `nbs train` call `jax.distributed.initialize()` with no arguments, and JAX
# finds the coordinator, process count and process id from the TPU metadata.
# The workdir must be shared by all workers: a GCS bucket (gs://, written through
# gcsfs and tensorstore: checkpoints, config.json, metrics.jsonl, TensorBoard
# events and the lock all go to the bucket) or NFS. The repo is expected at
# ~/nbs_jax on every worker, installed with `pip install -e '.[tpu,gcs]'`
# (set NBS_REPO / NBS_PYTHON to change that). For multislice, add
# `--set mesh.dcn_data=-1` (data parallel across slices, FSDP/TP inside one).
# Preemption: a SIGTERM on any worker makes all of them checkpoint the same step
# (JAX's preemption service) and exit; rerunning the command resumes, also on
# a slice of another shape (the global batch is kept, the data order remapped).
# Checkpoints moved aside as corrupt never restart a run from step 0 by
# themselves: add --start-over for that.
set -euo pipefail

if [[ $# -lt 2 ]]; then
  sed -n '2,20p' "$0"
  exit 2
fi
TPU_NAME=$1
ZONE=$2
shift 2
REPO=${NBS_REPO:-'~/nbs_jax'}
PYTHON=${NBS_PYTHON:-python3}
PROJECT_FLAG=()
if [[ -n "${CLOUDSDK_CORE_PROJECT:-}" ]]; then
  PROJECT_FLAG=(--project "$CLOUDSDK_CORE_PROJECT")
fi

# Quote the training arguments once, for the remote shell.
ARGS=$(printf ' %q' "$@")

gcloud compute tpus tpu-vm ssh "$TPU_NAME" --zone "$ZONE" "${PROJECT_FLAG[@]}" --worker=all \
  --command "cd $REPO && $PYTHON -m nbs_jax train --distributed on$ARGS"
