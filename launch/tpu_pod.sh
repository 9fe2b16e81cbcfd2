#!/usr/bin/env bash
# One training run on every worker of a Cloud TPU VM pod slice: the same command on all hosts at once.
# jax.distributed finds its peers from the TPU metadata; motionvla's `train` joins automatically on a
# multi-worker slice.
#
#   launch/tpu_pod.sh --tpu my-v5p-64 --zone us-east5-a -- train 3b-pretrain-oxe7 --workdir gs://bucket/runs/3b \
#       --data-dir gs://bucket/rlds
#
# Assumes the repository is checked out at the same path on every worker (MOTIONVLA_REPO, default ~/motionvla-jax)
# with its .venv installed (e.g. once with --setup). The workdir must be shared (a GCS bucket or NFS).
set -euo pipefail
usage() { echo "usage: $0 --tpu NAME --zone ZONE [--project P] [--setup] -- train NAME --workdir DIR [...]" >&2; exit 2; }
tpu=""; zone=""; project=""; setup=0
while [ $# -gt 0 ] && [ "$1" != "--" ]; do
  case "$1" in
    --tpu) tpu=$2; shift 2 ;;
    --zone) zone=$2; shift 2 ;;
    --project) project=$2; shift 2 ;;
    --setup) setup=1; shift ;;
    *) usage ;;
  esac
done
[ "${1:-}" = "--" ] || usage
shift
[ -n "$tpu" ] && [ -n "$zone" ] && [ $# -ge 1 ] || usage
repo=${MOTIONVLA_REPO:-'~/motionvla-jax'}
extra=(); [ -n "$project" ] && extra=(--project "$project")
ssh_all() { gcloud compute tpus tpu-vm ssh "$tpu" --zone "$zone" "${extra[@]}" --worker=all --command "$1"; }
if [ "$setup" = 1 ]; then
  ssh_all "cd $repo && python3 -m venv .venv && .venv/bin/pip install -q -e . 'jax[tpu]==0.10.2'"
fi
printf -v args '%q ' "$@"
# Every worker runs the same command; output of worker 0 carries the progress bar and the metrics.
ssh_all "cd $repo && .venv/bin/motionvla $args"
