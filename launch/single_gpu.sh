#!/usr/bin/env bash
# One GPU, one process: the pipeline with the preset and overrides given.
#   launch/single_gpu.sh --config sim-small [--field=value ...] [--resume]
# GPU (default 0) is picked with GPU=<index>.
set -euo pipefail
cd "$(dirname "$0")/.."
export CUDA_VISIBLE_DEVICES="${GPU:-${CUDA_VISIBLE_DEVICES:-0}}"
# JAX preallocates 75% of GPU memory by default; MJX rollouts + training in one process want most of it.
export XLA_PYTHON_CLIENT_MEM_FRACTION="${XLA_PYTHON_CLIENT_MEM_FRACTION:-0.90}"
exec python -m unitac_jax.train "$@"
