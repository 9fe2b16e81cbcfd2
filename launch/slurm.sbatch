#!/usr/bin/env bash
# One multi-node GPU training run under SLURM: one task per node, each driving all of its node's GPUs.
# jax.distributed finds the coordinator, the process count and each process's id in SLURM's variables
# (motionvla's `train` joins automatically when SLURM_NTASKS > 1).
#
#   sbatch --nodes=4 launch/slurm.sbatch train 3b-pretrain-oxe7 --workdir /shared/runs/3b-pretrain --data-dir /shared/rlds
#
# The workdir must be on a filesystem every node sees (checkpoints are written by all processes together).
# MOTIONVLA_VENV (default: the repository's .venv) names the environment with the `motionvla` command.
#
# The time limit: SLURM sends USR1 to this script 120 s before it (--signal=B:USR1@120; SLURM's timer has a
# resolution of about a minute, so it may come earlier). The script passes it on to the training processes as
# SIGTERM, they finish the current step, save a checkpoint and exit, and the script requeues the job
# (`scontrol requeue`: --requeue alone covers node failure and preemption, not the time limit). The requeued job
# runs the same command, which resumes from that checkpoint. Preemption (SIGTERM from SLURM) saves the same way.
#SBATCH --ntasks-per-node=1
#SBATCH --gpus-per-node=8
#SBATCH --cpus-per-task=32
#SBATCH --time=72:00:00
#SBATCH --requeue
#SBATCH --signal=B:USR1@120
#SBATCH --open-mode=append
set -euo pipefail
repo=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
[ -n "${SLURM_SUBMIT_DIR:-}" ] && [ -f "$SLURM_SUBMIT_DIR/launch/slurm.sbatch" ] && repo=$SLURM_SUBMIT_DIR
venv=${MOTIONVLA_VENV:-$repo/.venv}
[ $# -ge 1 ] || { echo "usage: sbatch [--nodes N] $0 train NAME --workdir DIR [overrides...]" >&2; exit 2; }
export XLA_PYTHON_CLIENT_MEM_FRACTION=${XLA_PYTHON_CLIENT_MEM_FRACTION:-0.92}

warned=""
interrupted=0
stop_tasks() {  # the warning (USR1) or a preemption (TERM): every task saves at its next step and exits
  warned=${warned:-$1}
  interrupted=1
  echo "slurm.sbatch: $1 at $(date +%T): asking the training processes to save and stop" >&2
  # TERM to the tasks themselves (scancel signals the job's steps, not this script); srun would kill them on TERM
  scancel --signal=TERM "$SLURM_JOB_ID" 2>/dev/null || kill -TERM "${step_pid:-0}" 2>/dev/null || true
}
trap 'stop_tasks USR1' USR1
trap 'stop_tasks TERM' TERM
echo "slurm.sbatch: job ${SLURM_JOB_ID:-?} start $(date +%T), restart ${SLURM_RESTART_COUNT:-0}" >&2
srun --kill-on-bad-exit=1 "$venv/bin/motionvla" "$@" &
step_pid=$!
while :; do  # `wait` returns early when a signal is trapped; wait again for srun's own exit status
  interrupted=0
  if wait "$step_pid"; then status=0; else status=$?; fi
  [ "$interrupted" -eq 1 ] || break
done
if [ "$warned" = USR1 ] && [ "$status" -eq 0 ] && [ -n "${SLURM_JOB_ID:-}" ]; then
  echo "slurm.sbatch: saved before the time limit; requeueing job $SLURM_JOB_ID" >&2
  scontrol requeue "$SLURM_JOB_ID"
fi
exit "$status"
