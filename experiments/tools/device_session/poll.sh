#!/usr/bin/env bash
# Wait until the driver is done or $1 seconds pass, printing progress; bring results back as one tarball,
# $OUT/gpu_results.tgz (results/, logs/, runs/<run>/ small files): the device tool returns at most 8 files.
LIMIT=${1:-560}; t0=$(date +%s)
S=/tmp/gpu/out_stage
bundle() {
  rm -rf "$S"; mkdir -p "$S/results" "$S/logs"
  cp -r /tmp/gpu/results/. "$S/results/" 2>/dev/null
  cp /tmp/gpu/driver.log /tmp/gpu/runs/*.log "$S/logs/" 2>/dev/null
  for v in /tmp/gpu/runs/*/; do [ -d "$v" ] || continue; n=$(basename "$v"); mkdir -p "$S/runs/$n"
    cp "$v"/*.json "$v"/*.jsonl "$v"/*.png "$S/runs/$n/" 2>/dev/null; cp -r "$v"/eval "$v"/stages "$S/runs/$n/" 2>/dev/null; done
  nvidia-smi --query-gpu=name,memory.used,utilization.gpu --format=csv >> "$S/logs/smi_end.txt" 2>&1
  tar -czf "$OUT/gpu_results.tgz" -C "$S" .
}
while [ ! -e /tmp/gpu/DONE ] && [ $(( $(date +%s) - t0 )) -lt "$LIMIT" ]; do
  sleep 30
  echo "--- $(( $(date +%s) - t0 )) s: $(tail -1 /tmp/gpu/driver.log)"
  bundle  # results so far, so that a call cut off by the device budget still brings back the finished jobs
done
echo "=== driver.log"; tail -40 /tmp/gpu/driver.log
for f in /tmp/gpu/runs/*.log; do [ -e "$f" ] && { echo "=== $f"; grep -v "^\s*$" "$f" | tail -6; }; done
bundle
ls /tmp/gpu/DONE 2>/dev/null && echo DRIVER_DONE
