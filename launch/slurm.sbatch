#!/usr/bin/env bash
# One multi-node GPU training run under SLURM: one task per node, each driving all of its node's GPUs.
# jax.distributed finds the coordinator, the process count and each process's id in SLURM's variables
# (motionvla's `train` joins automatically when SLURM_NTASKS > 1).
#
#   sbatch --nodes=4 launch/slurm.sbatch train 3b-pretrain-oxe7 --workdir /shared/runs/3b-pretrain --data-dir /shared/rlds
#
# The workdir must be on a filesystem every node sees (checkpoints are written by all processes together).
# MOTIONVLA_VENV (default: the repository's .venv) names the environment with the `motionvla` command.
#SBATCH --ntasks-per-node=1
#SBATCH --gpus-per-node=8
#SBATCH --cpus-per-task=32
#SBATCH --time=72:00:00
#SBATCH --requeue
#SBATCH --signal=TERM@120
set -euo pipefail
repo=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
[ -n "${SLURM_SUBMIT_DIR:-}" ] && [ -f "$SLURM_SUBMIT_DIR/launch/slurm.sbatch" ] && repo=$SLURM_SUBMIT_DIR
venv=${MOTIONVLA_VENV:-$repo/.venv}
[ $# -ge 1 ] || { echo "usage: sbatch [--nodes N] $0 train NAME --workdir DIR [overrides...]" >&2; exit 2; }
export XLA_PYTHON_CLIENT_MEM_FRACTION=${XLA_PYTHON_CLIENT_MEM_FRACTION:-0.92}
# SIGTERM 120 s before the time limit (--signal) and on preemption: the run saves a checkpoint and exits; with
# --requeue SLURM starts the job again and the same command resumes from that checkpoint.
exec srun --kill-on-bad-exit=1 "$venv/bin/motionvla" "$@"
