#!/usr/bin/env bash
# Multi-node: one process per node, each driving all GPUs of its node; the processes join one JAX
# runtime through jax.distributed (unitac_jax.training.distributed.maybe_initialize_distributed), so
# the mesh spans every GPU of every node.
#   sbatch launch/slurm_multi_node.sbatch --config paper --run_dir=runs/paper
# Adjust nodes / GPUs per node / time below or on the sbatch command line.
#SBATCH --job-name=unitac
#SBATCH --nodes=2
#SBATCH --ntasks-per-node=1
#SBATCH --gpus-per-node=8
#SBATCH --cpus-per-task=32
#SBATCH --time=24:00:00
#SBATCH --output=%x-%j.out
set -euo pipefail
cd "${SLURM_SUBMIT_DIR:-$(dirname "$0")/..}"
# Coordinator on the first node of the allocation; every task gets its rank from SLURM_PROCID.
head=$(scontrol show hostnames "$SLURM_JOB_NODELIST" | head -n 1)
export UNITAC_COORDINATOR="${UNITAC_COORDINATOR:-$head:${UNITAC_PORT:-12355}}"
export UNITAC_NUM_PROCESSES="$SLURM_NNODES"
export XLA_PYTHON_CLIENT_MEM_FRACTION="${XLA_PYTHON_CLIENT_MEM_FRACTION:-0.90}"
echo "[slurm] $SLURM_NNODES nodes, coordinator $UNITAC_COORDINATOR"
# UNITAC_PROCESS_ID must be read inside each task, hence the inner shell.
srun --ntasks-per-node=1 --kill-on-bad-exit=1 \
    bash -c 'UNITAC_PROCESS_ID=$SLURM_PROCID exec python -m unitac_jax.train "$@"' _ "$@"
