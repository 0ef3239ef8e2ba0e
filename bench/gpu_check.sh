#!/usr/bin/env bash
# geo-train on a GPU, checked in one go (issue 26; bench/gpu_check.py says what): ≤ 8 minutes on one GPU.
#   bench/gpu_check.sh [--out results.json]   on a CUDA machine
#   bench/gpu_check.sh --dry-run              the same code, CPU against CPU at tiny sizes (the test suite runs it)
# cuBLAS's fixed workspace, which bit-exact results on CUDA need besides torch's deterministic algorithms.
set -euo pipefail
export CUBLAS_WORKSPACE_CONFIG="${CUBLAS_WORKSPACE_CONFIG:-:4096:8}"
here="$(cd "$(dirname "$0")" && pwd)"
exec "${PYTHON:-python}" "$here/gpu_check.py" "$@"
