#!/usr/bin/env bash
# Runs on the device in its own session: the jobs in priority order; results in /tmp/gpu/results.
# JOBS (comma-separated, in order) picks the jobs; default order: the sim-small touch study first (issue 5 acceptance, stopped after STUDY_TIMEOUT s; run again on
# the same warm machine and it resumes), then bench_train small, bench_synth, bench_train paper (batch 8: the paper's per-GPU batch; 32 needs ~337 GiB), bench_sim at 12 iterations, pi05 runtime;
# scaling1 (issue 7's bench_scaling.py on the one GPU, mesh of size one), probe (compile-only memory of the stage-1 step at PROBE_SIZE, default paper, PROBE_VARIANTS at PROBE_BATCH, default 8, PROBE_MODE grad|train), models_pi05 (bench_models pi05 latency) and graphs (latency at GRAPHS_SIZE, default small, with XLA's default command
# buffers vs CUDA graphs for every op kind incl. while loops, and with the layer scan unrolled), profile_pi05 (experiments/bench/profile_chunk.py: where the pi05 chunk's
# time goes, device-side), pi05_gpu (the pi05 job's first run alone) and pi05_var (the same per export variant:
# PI05_VARIANTS="tag|bench_runtime args;...", e.g. "fau|--platforms cuda --kv-cache-align 128 --flow-unroll 10") and pi05_flags
# (one CUDA export timed under each of PI05_FLAG_SETS="tag|XLA_FLAGS;...") run only when named.
set -u
cd /tmp/gpu/repo
export PYTHONPATH=/tmp/site:/tmp/gpu/repo PYTHONUNBUFFERED=1
R=/tmp/gpu/results
CARD=$(nvidia-smi --query-gpu=name --format=csv,noheader | head -1 | grep -o "H[0-9]00" | tr A-Z a-z); CARD=${CARD:-gpu}
step() { echo "[$(date +%T)] START $1"; shift; "$@"; echo "[$(date +%T)] END rc=$?"; }
fp_study() {
  local tag=$1; shift; local D=/tmp/gpu/studies/$tag
  step study_$tag timeout ${FP_T:-540} python -m unitac_jax.study custom --config ${FP_CONFIG:-first-policy} \
    --seeds ${FP_SEEDS:-0,1,2} --variants ${FP_VARIANTS:-unitac} --out $D --data.cache_dir=/tmp/gpu/data_cache "$@"
  mkdir -p $R/study_${tag}_$CARD; cp $D/report.* $D/study.json $D/cells/*.json $R/study_${tag}_$CARD/ 2>/dev/null
}
job() {
  case $1 in
    study) step study python -m experiments.studies.study_touch --config sim-small --runs /tmp/gpu/runs --out $R/study_touch_sim_small_$CARD --timeout ${STUDY_TIMEOUT:-800} ${STUDY_ARGS:-} ;;
    train_small) step bench_train_small python -m experiments.bench.bench_train --sizes small --batch 32 --iters 10 --out $R/bench_train_small_$CARD.json ;;
    synth) step bench_synth python -m experiments.bench.bench_synth --task insert_usb --batch 2048 --steps 180 --reps 2 --mcap-episodes 128 --pipeline-batches 3 --mcap-workers 15 --tactile-encoding float16le --out $R/bench_synth_pipeline_$CARD.json ;;
    train_paper) PB=${PAPER_BATCH:-$([ "$CARD" = h100 ] && echo 2 || echo 8)}  # by XLA:CPU's count b8 needs ~114 GiB (an H200), b2 ~65 GiB
      # jax's default pool is 75% of the card (104 GiB of an H200, 58 of an H100): too little for either
      XLA_PYTHON_CLIENT_MEM_FRACTION=0.95 step bench_train_paper python -m experiments.bench.bench_train --sizes paper --batch $PB --iters 10 --out $R/bench_train_paper_b${PB}_$CARD.json ;;
    probe) PS=${PROBE_SIZE:-paper}; step probe_memory python -m experiments.probes.probe_memory --size $PS --batch ${PROBE_BATCH:-8} --variants ${PROBE_VARIANTS:-abl_coarse,unitac} --mode ${PROBE_MODE:-grad} --out $R/probe_memory_${PS}_b${PROBE_BATCH:-8}_$CARD.json ;;
    sim12) step bench_sim12 python -m experiments.bench.bench_sim --tasks insert_usb,wipe_vase --variants all --batch-sizes 4096 --steps 30 --repeats 2 --out $R/bench_sim_${CARD}_iters12.json ;;
    models_pi05) step bench_models_pi05 python -m experiments.bench.bench_models --latency-only --init random --sizes pi05 --iters 100 --chunk-iters-div 2 --only "^(sample_actions|sample_actions_fp32_params|infer_chunk|infer_chunk_control|controller_step|controller_step_subtree|encode_context|denoise_10_steps|denoise_10_steps_unrolled|denoise_1_step)$" --out $R/bench_models_latency_pi05_$CARD.json ;;
    graphs) for g in ${GRAPHS_MODES:-0 1}; do  # the small model's batch-1 latency with XLA's default command buffers vs CUDA graphs for every op kind
        f=""; [ $g = 1 ] && f="--xla_gpu_enable_command_buffer=FUSION,CUBLAS,CUBLASLT,CUSTOM_CALL,WHILE,CONDITIONAL --xla_gpu_graph_min_graph_size=1"
        XLA_FLAGS="$f" step bench_models_${GRAPHS_SIZE:-small}_graphs$g python -m experiments.bench.bench_models --latency-only --init random --sizes ${GRAPHS_SIZE:-small} --iters ${GRAPHS_ITERS:-300} --chunk-iters-div 2 --hlo-counts --only "^(controller_step|controller_step_subtree|sample_actions|sample_actions_layers_unrolled|infer_chunk_control|encode_context|denoise_10_steps|denoise_10_steps_layers_unrolled)$" --out $R/bench_models_latency_${GRAPHS_SIZE:-small}_graphs${g}_$CARD.json; done ;;
    scaling1) step bench_scaling_1gpu python -m experiments.bench.bench_scaling --devices 1 --size small --batch 64 --synth-episodes 1024 --synth-steps 60 --synth-sensors --out $R/bench_scaling_1${CARD}.json ;;  # issue 7's script, mesh of one
    pi05) step bench_runtime_pi05 python -m experiments.bench.bench_runtime --model pi05 --iters 200 --chunk-iters 30 --loop-seconds 5 --keep-artifact /tmp/gpu/art_pi05 --out $R/bench_runtime_pi05_$CARD.json
      # the same artefact with the 30 Hz controller on the host CPU, off the GPU stream the chunk occupies
      step bench_runtime_pi05_ctrl_cpu python -m experiments.bench.bench_runtime --artifact /tmp/gpu/art_pi05 --controller-platform cpu --iters 200 --chunk-iters 30 --loop-seconds 5 --out $R/bench_runtime_pi05_ctrl_cpu_$CARD.json
      # and on the GPU with CUDA graphs for every op kind (XLA's default captures fusions and cuBLAS calls only)
      XLA_FLAGS="--xla_gpu_enable_command_buffer=FUSION,CUBLAS,CUBLASLT,CUSTOM_CALL,WHILE,CONDITIONAL --xla_gpu_graph_min_graph_size=1" step bench_runtime_pi05_graphs python -m experiments.bench.bench_runtime --artifact /tmp/gpu/art_pi05 --iters 200 --chunk-iters 30 --loop-seconds 5 --out $R/bench_runtime_pi05_graphs_$CARD.json ;;
    profile_pi05) step profile_chunk_pi05 python -m experiments.bench.profile_chunk --size pi05 --iters ${PROFILE_ITERS:-30} --profile-calls 3 --steps ${PROFILE_STEPS:-10,5} ${PROFILE_ARGS:-} --out $R/profile_chunk_pi05_$CARD.json ;;
    profile_pi05_flags) XLA_FLAGS="${PROFILE_FLAGS:---xla_gpu_enable_dynamic_slice_fusion=true}" step profile_chunk_pi05_flags python -m experiments.bench.profile_chunk --size pi05 --iters ${PROFILE_ITERS:-30} --profile-calls 3 --steps 10 --only "${PROFILE_FLAGS_ONLY:-^(encode_context|denoise_10)}" ${PROFILE_ARGS:-} --out $R/profile_chunk_pi05_flags_$CARD.json ;;  # the same under other XLA flags
    pi05_gpu) for n in ${PI05_FLOWS:-10}; do for a in ${PI05_ATTNS:-xla}; do  # the pi05 job's first run alone, at each action-flow step count and attention kernel (PI05_ATTNS: xla cudnn)
        P=${PI05_PLATFORMS:+--platforms $PI05_PLATFORMS}; PT=${PI05_PLATFORMS:+_$(echo $PI05_PLATFORMS | tr , -)}
        step bench_runtime_pi05_flow${n}_$a$PT python -m experiments.bench.bench_runtime --model pi05 --flow-steps $n --attention $a $P --iters 2000 --chunk-iters 30 --loop-seconds 5 --out $R/bench_runtime_pi05_flow${n}_${a}${PT}_$CARD.json; done; done ;;
    pi05_var) IFS=';' read -ra VARS <<< "${PI05_VARIANTS:-cuda|--platforms cuda}"  # "tag|bench_runtime export args;..."
      for n in ${PI05_FLOWS:-10}; do for v in "${VARS[@]}"; do t=${v%%|*}; a=${v#*|}
        step bench_runtime_pi05_flow${n}_$t python -m experiments.bench.bench_runtime --model pi05 --flow-steps $n $a --iters 2000 --chunk-iters 30 --loop-seconds 5 --out $R/bench_runtime_pi05_flow${n}_${t}_$CARD.json; done; done ;;
    pi05_flags) # one pi05 export (PI05_FLOWS' first count), then the same artefact timed under each XLA flag set:
      # PI05_FLAG_SETS="tag|XLA_FLAGS;..." (flags apply at load/compile time, so one export serves all)
      n=$(echo ${PI05_FLOWS:-10} | cut -d' ' -f1); A=/tmp/gpu/art_pi05_flags
      [ -d $A ] || step bench_runtime_pi05_flow${n}_flags_base python -m experiments.bench.bench_runtime --model pi05 --flow-steps $n --platforms cuda --keep-artifact $A --iters 2000 --chunk-iters 30 --loop-seconds 5 --out $R/bench_runtime_pi05_flow${n}_flags_base_$CARD.json
      IFS=';' read -ra SETS <<< "${PI05_FLAG_SETS:-varemap|--xla_gpu_enable_command_buffer_va_remapping=true}"
      for v in "${SETS[@]}"; do t=${v%%|*}; f=${v#*|}
        XLA_FLAGS="$f" step bench_runtime_pi05_flow${n}_flags_$t python -m experiments.bench.bench_runtime --artifact $A --iters 2000 --chunk-iters 30 --loop-seconds 5 --out $R/bench_runtime_pi05_flow${n}_flags_${t}_$CARD.json; done ;;
    friction) OUT=$R step friction_cost bash experiments/tools/device_session/friction_cost.sh ;;  # issue 39: step time old vs stick-slip vs Coulomb setting, batch 4096, both sensors
    breakdown) step bench_train_breakdown python -m experiments.bench.bench_train --sizes small --batch 64 --iters 10 --breakdown --check_flops --profile /tmp/gpu/profile_small_b64 --out $R/bench_train_breakdown_small_b64_$CARD.json ;;
    breakdown_flat) step bench_train_breakdown_flat python -m experiments.bench.bench_train --sizes small --batch 64 --iters 10 --breakdown --flat_update --out $R/bench_train_breakdown_small_b64_flat_$CARD.json ;;  # the same step with the flattened optimiser update
    evalbench) step bench_eval python -m experiments.bench.bench_eval --config sim-small --scenes 128 --tasks insert_usb,wipe_board --conditions clean,default --cache-dir /tmp/gpu/xla_cache --out $R/bench_eval_sim_small_$CARD.json ;;
    touch_effect) step expert_touch_effect timeout ${TE_T:-540} python -m experiments.experts.expert_touch_effect --tasks ${TE_TASKS:-wipe_board,wipe_vase} --kinds ${TE_KINDS:-touch,vision} --profiles ${TE_PROFILES:-clean,default} --seeds 256 --batch 256 ${TE_ARGS:-} --out $R/${TE_OUT:-expert_touch_effect}_$CARD.json ;;  # issue 42: observable vs vision-only wiping experts, resumable per cell
    calib) OUT=$R step push_calibration bash experiments/tools/device_session/calibration.sh ;;
    # a study of a preset over training seeds (FP_CONFIG, default first-policy; FP_VARIANTS, default unitac),
    # resumable on the warm machine; its report and cells come back.
    fpstudy) fp_study "${FP_TAG:-fp}" ${FP_ARGS:-} ;;
    *) echo "unknown job $1" ;;
  esac
}
for j in $(echo "${JOBS:-study,train_small,synth,train_paper,sim12,pi05}" | tr , ' '); do job "$j"; done
touch /tmp/gpu/DONE
