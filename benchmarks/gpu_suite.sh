#!/usr/bin/env bash
# The GPU measurements of the plan (docs/training.md), in one run on a machine with an NVIDIA GPU:
#   1. MFU of the 0.5B, 1.5B and 3B bf16 train steps on one GPU against the datasheet's bf16 peak
#      (benchmarks/train_step.py --platform gpu; goal >= 45% at 3B on one H100), with each step's data wait and the
#      samples per second it consumes;
#   2. the policy's control rate at 0.5B with motion text (benchmarks/policy_latency.py --configs 0.5b: the full
#      Policy.infer, motion phrase then actions, against HF generate; goal >= 50 Hz);
#   3. the data pipeline's samples per second (benchmarks/data_throughput.py), to set against what the steps consume.
# Without a GPU (no nvidia-smi, or jax without its CUDA backend) it says so in one line and exits 0.
#
#   benchmarks/gpu_suite.sh            PYTHON=other/python benchmarks/gpu_suite.sh
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
py=${PYTHON:-.venv/bin/python}
if ! nvidia-smi -L >/dev/null 2>&1; then
  echo "gpu_suite: no NVIDIA GPU on this machine (nvidia-smi finds none); nothing measured"
  exit 0
fi
if ! JAX_PLATFORMS=cuda "$py" -c "import jax; jax.devices('gpu')" >/dev/null 2>&1; then
  echo "gpu_suite: a GPU is here but $py's jax has no CUDA backend (pip install -U 'jax[cuda12]'); nothing measured"
  exit 0
fi
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader
"$py" -c "import jax; print('jax', jax.__version__, jax.devices())"
start=$(date +%s)

echo "== 1. train step, bf16, one GPU: MFU against the datasheet peak (goal >= 45% at 3B)"
"$py" benchmarks/train_step.py --platform gpu --configs 0.5b,1.5b,3b --devices 1 --steps 8

echo "== 2. policy control rate, 0.5B with motion text (goal >= 50 Hz)"
"$py" benchmarks/policy_latency.py --configs 0.5b --steps 20

echo "== 3. data pipeline samples/s (compare with the samples/s each step consumes in 1.)"
"$py" benchmarks/data_throughput.py --workers 0,4,8 --batches 20

echo "gpu_suite: done in $(( $(date +%s) - start )) s"
