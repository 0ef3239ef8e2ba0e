#!/usr/bin/env bash
# The runs behind two pieces of evidence on hopper-medium-replay-gen (5 seeds, 50k steps each):
#   bf16 vs fp32 (IQL and Geo-IQL at λ_base 0.3)     -> geo_reproduce/compare_runs.py
#   Geo-IQL's λ_base in {0, 0.1, 0.3, 1} at bf16      (λ_base 0 is IQL: tests/ prove it bit for bit)
# Two lanes, one core and one torch thread each. Re-running resumes what stopped and skips what finished.
#     bash geo_reproduce/hopper_precision_lambda.sh [OUT_ROOT]     (default artifacts/evidence/hopper-50k)
set -euo pipefail
root=${1:-artifacts/evidence/hopper-50k}
table=artifacts/hopper-medium-replay-gen-k10-a0.3.parquet
common=(--penalties "$table" --steps 50000 --seeds 0,1,2,3,4 --eval-every 5000 --eval-episodes 10
        --checkpoint-every 10000 --no-progress)
train() {  # DIR ARGS...: start, resume or skip one run
  local dir=$1; shift
  if grep -qs '"finished": true' "$dir/summary.json"; then echo "done: $dir"; return; fi
  if [[ -f $dir/config.json ]]; then geo-train --resume "$dir" --no-progress; else geo-train "${common[@]}" "$@" --out "$dir"; fi
}
lane1() {
  train "$root/iql-fp32" --algo iql --precision fp32
  train "$root/iql-bf16" --algo iql --precision bf16
  train "$root/geo-iql-lambda0.1-bf16" --algo geo-iql --lambda-base 0.1 --precision bf16
}
lane2() {
  train "$root/geo-iql-fp32" --algo geo-iql --lambda-base 0.3 --precision fp32
  train "$root/geo-iql-bf16" --algo geo-iql --lambda-base 0.3 --precision bf16
  train "$root/geo-iql-lambda1-bf16" --algo geo-iql --lambda-base 1 --precision bf16
}
mkdir -p "$root"
lane1 > "$root/lane1.log" 2>&1 &
lane2 > "$root/lane2.log" 2>&1 &
wait
