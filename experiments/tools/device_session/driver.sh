#!/usr/bin/env bash
# Runs on the device in its own session: the jobs in priority order; results in /tmp/gpu/results.
# Order: the short benchmarks first (bench_train, bench_sim at 12 iterations, exported pi05 runtime), then the
# sim-small touch study (issue 5 acceptance), stopped after STUDY_TIMEOUT s; run again and it resumes.
set -u
cd /tmp/gpu/repo
export PYTHONPATH=/tmp/site:/tmp/gpu/repo PYTHONUNBUFFERED=1
R=/tmp/gpu/results
CARD=$(nvidia-smi --query-gpu=name --format=csv,noheader | head -1 | grep -o "H[0-9]00" | tr A-Z a-z); CARD=${CARD:-gpu}
step() { echo "[$(date +%T)] START $1"; shift; "$@"; echo "[$(date +%T)] END rc=$?"; }
step bench_train python3 experiments/bench_train.py --sizes small,paper --batch 32 --iters 10 --out $R/bench_train_$CARD.json
step bench_sim12 python3 experiments/bench_sim.py --tasks insert_usb,wipe_vase --variants all --batch-sizes 4096 --steps 30 --repeats 2 --out $R/bench_sim_${CARD}_iters12.json
#step bench_sim4 python3 experiments/bench_sim.py --tasks insert_usb --variants all --batch-sizes 4096 --steps 30 --repeats 2 --env physics.solver_iterations=4 --out $R/bench_sim_${CARD}_iters4.json
step bench_runtime_pi05 python3 experiments/bench_runtime.py --model pi05 --iters 200 --chunk-iters 30 --loop-seconds 5 --out $R/bench_runtime_pi05_$CARD.json
step study python3 experiments/study_touch.py --config sim-small --runs /tmp/gpu/runs --out $R/study_touch_sim_small_$CARD --timeout ${STUDY_TIMEOUT:-800}
touch /tmp/gpu/DONE
