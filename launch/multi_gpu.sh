#!/usr/bin/env bash
# All local GPUs of one host from ONE process: jax.devices() lists them all and the pipeline builds a
# (data, fsdp) mesh over them (training data-parallel, synthesis episodes sharded over every GPU).
#   launch/multi_gpu.sh --config sim-small [--mesh.fsdp=2] [--field=value ...]
# Restrict the GPUs with CUDA_VISIBLE_DEVICES=0,1,2,3. Global batch sizes must divide by the GPU count.
set -euo pipefail
cd "$(dirname "$0")/.."
export XLA_PYTHON_CLIENT_MEM_FRACTION="${XLA_PYTHON_CLIENT_MEM_FRACTION:-0.90}"
# With UNITAC_COORDINATOR / UNITAC_NUM_PROCESSES / UNITAC_PROCESS_ID set this is one host of a
# multi-host job (see launch/README.md); without them, a single process.
n=$(python -c 'import jax; print(jax.local_device_count())')
echo "[multi_gpu] $n local devices"
exec python -m unitac_jax.train "$@"
