#!/usr/bin/env bash
# Wait until the driver is done or $1 seconds pass, printing progress; copy results to $OUT.
LIMIT=${1:-560}; t0=$(date +%s)
while [ ! -e /tmp/gpu/DONE ] && [ $(( $(date +%s) - t0 )) -lt "$LIMIT" ]; do
  sleep 30
  echo "--- $(( $(date +%s) - t0 )) s: $(tail -1 /tmp/gpu/driver.log)"
  # results so far, so that a call cut off by the device budget still brings back the finished jobs
  mkdir -p "$OUT/results" && cp -r /tmp/gpu/results/. "$OUT/results/" 2>/dev/null
done
echo "=== driver.log"; tail -40 /tmp/gpu/driver.log
for f in /tmp/gpu/runs/*.log; do [ -e "$f" ] && { echo "=== $f"; grep -v "^\s*$" "$f" | tail -6; }; done
mkdir -p "$OUT/results" "$OUT/logs"
cp -r /tmp/gpu/results/. "$OUT/results/" 2>/dev/null
cp /tmp/gpu/driver.log /tmp/gpu/runs/*.log "$OUT/logs/" 2>/dev/null
for v in /tmp/gpu/runs/*/; do [ -d "$v" ] || continue; n=$(basename "$v"); mkdir -p "$OUT/runs/$n";
  cp "$v"/*.json "$v"/*.jsonl "$v"/*.png "$OUT/runs/$n/" 2>/dev/null; cp -r "$v"/eval "$v"/stages "$OUT/runs/$n/" 2>/dev/null; done
nvidia-smi --query-gpu=name,memory.used,utilization.gpu --format=csv >> "$OUT/logs/smi_end.txt" 2>&1
ls /tmp/gpu/DONE 2>/dev/null && echo DRIVER_DONE
