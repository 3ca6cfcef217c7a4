#!/usr/bin/env bash
# One device call: the simulator's step time at batch 4096 with both sensors on, under the old physics, the
# stick-slip element (physics.stiction), the Coulomb setting (elliptic cone, impratio 1000, 20 line-search steps) in float32, and the same in float64; then
# the friction-law probe in MJX (float32, float64) on every held part. Results under $OUT (or ./out).
set -u
OUT=${OUT:-out}; mkdir -p "$OUT"
CARD=$(nvidia-smi --query-gpu=name --format=csv,noheader | head -1 | grep -o "H[0-9]00" | tr A-Z a-z); CARD=${CARD:-gpu}
COULOMB="--physics.cone=elliptic --physics.impratio=1000 --physics.ls_iterations=20"
B="python -m experiments.bench.bench_sim --tasks ${TASKS:-insert_usb} --variants all --batch-sizes ${BATCH:-4096} --steps 30 --repeats 2"
step() { echo "[$(date +%T)] START $1"; shift; "$@"; echo "[$(date +%T)] END rc=$?"; }
# FRICTION_STEPS picks which settings run, in order (default: all four)
for s in ${FRICTION_STEPS:-old stiction coulomb_f32 coulomb_f64}; do
  case $s in
    old) step old timeout 200 $B --out $OUT/bench_sim_old_$CARD.json ;;
    stiction) step stiction timeout 200 $B --physics.stiction=True --out $OUT/bench_sim_stiction_$CARD.json ;;
    coulomb_f32) step coulomb_f32 timeout 200 $B $COULOMB --out $OUT/bench_sim_coulomb_f32_$CARD.json ;;
    coulomb_f64) JAX_ENABLE_X64=1 step coulomb_f64 timeout 200 $B $COULOMB --out $OUT/bench_sim_coulomb_f64_$CARD.json ;;
    *) echo "unknown friction step $s" ;;
  esac
done
if [ -n "${PROBE:-}" ]; then
  step probe_f32 timeout ${PROBE_T:-200} python -m experiments.probes.friction_law --engines mjx --levers old,elliptic_1000_ls20 --out $OUT/friction_law_mjx_$CARD.json
  JAX_ENABLE_X64=1 step probe_f64 timeout ${PROBE_T:-200} python -m experiments.probes.friction_law --engines mjx --levers elliptic_1000_ls20 --out $OUT/friction_law_mjx_x64_$CARD.json
fi
