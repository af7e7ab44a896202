#!/bin/bash
# The paper's run (experiment=vidihand_paper, docs/reproducing.md) on a SLURM allocation: Ray is
# started on every node of the allocation, the pipeline's driver runs on the first one, and Ray
# stops when the driver ends. docs/cluster.md#launching-on-a-cluster.
#
#   sbatch deploy/slurm/vidihand.sbatch                       # RUN_ROOT=... sbatch ... for another root
#   tail -f vidihand-<jobid>.log                              # the driver's output
#   scancel <jobid>                                           # stop it; the same sbatch resumes
#
# Four nodes of 8 GPUs: Stage 1a's 32 (finetune.phase_workers.joint); the later phases use 8.
#SBATCH --job-name=vidihand-paper
#SBATCH --nodes=4
#SBATCH --ntasks-per-node=1
#SBATCH --gpus-per-node=8
#SBATCH --cpus-per-task=64
#SBATCH --exclusive
#SBATCH --time=7-00:00:00
#SBATCH --output=vidihand-%j.log
set -euo pipefail

RUN_ROOT=${RUN_ROOT:-s3://vidihand-runs/vidihand_paper}   # or a folder every node mounts
DATA=${DATA:-/data}
MODELS=${MODELS:-/models}
# Node-local scratch (staged inputs and outputs, the feature cache): each node's own disk.
export VIDIHAND_SCRATCH=${VIDIHAND_SCRATCH:-/tmp/vidihand-$SLURM_JOB_ID}
# The environment: the image (deploy/Dockerfile) through Pyxis (CONTAINER=REGISTRY/vidihand:cuda),
# or a checkout's `make setup` venv on a shared file system (VIDIHAND_VENV=/path/.venv).
CONTAINER=${CONTAINER:-}
if [ -n "${VIDIHAND_VENV:-}" ]; then source "$VIDIHAND_VENV/bin/activate"; fi

HEAD=$(scontrol show hostnames "$SLURM_JOB_NODELIST" | head -n 1)
HEAD_IP=$(srun --nodes=1 --ntasks=1 -w "$HEAD" hostname --ip-address | awk '{print $1}')
PORT=6379

# `ray symmetric-run` (Ray >= 2.49; the lock pins 2.61.0) runs on every node: on the head it
# starts the head and then the command, elsewhere it joins the head and waits; when the command
# ends it stops Ray on all of them. The pipeline joins that cluster (the experiment's ray=cluster).
srun --nodes="$SLURM_JOB_NUM_NODES" --ntasks-per-node=1 --kill-on-bad-exit=1 \
    ${CONTAINER:+--container-image="$CONTAINER" --container-mounts="$DATA:$DATA,$MODELS:$MODELS"} \
    ray symmetric-run --address "$HEAD_IP:$PORT" --min-nodes "$SLURM_JOB_NUM_NODES" \
    --num-cpus "$SLURM_CPUS_PER_TASK" --num-gpus 8 -- \
    python -m pipeline run experiment=vidihand_paper paths.root="$RUN_ROOT" \
    paths.datasets.egodex="$DATA/egodex" paths.datasets.arctic="$DATA/arctic" \
    paths.datasets.hot3d="$DATA/hot3d_clips" paths.datasets.hoi4d="$DATA/hoi4d" \
    hand_model.path="$MODELS/mano" backbone.path="$MODELS/Wan2.1-VACE-1.3B-diffusers"
