#!/usr/bin/env bash
# Push calibration on the device (experiments/studies/push_calibration.py): the clean expert's actions replayed
# open loop under each push against the closed-loop expert, 256 seeds per task, profile and scale. Resumable:
# results already in experiments/results/push_calibration/gpu_256_<card>/ are copied to $OUT and continued there.
set -u
OUT=${OUT:-out}
CARD=$(nvidia-smi --query-gpu=name --format=csv,noheader | head -1 | grep -o "H[0-9]00" | tr A-Z a-z); CARD=${CARD:-gpu}
D=gpu_256_${CAL_TAG:-}${CARD}; mkdir -p "$OUT/$D"
[ -d experiments/results/push_calibration/$D ] && cp experiments/results/push_calibration/$D/* "$OUT/$D/"
timeout ${CAL_T:-540} python -m experiments.studies.push_calibration --tasks ${CAL_TASKS:-insert_usb,wipe_board,assemble_gear_small} \
  --profiles ${PROFILES:-default,contact,heldout_align} --scales ${SCALES:-1,2,3} --seeds 256 --batch 256 --out "$OUT/$D" ${CAL_ARGS:-}
echo "rc=$?"
