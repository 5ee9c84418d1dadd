#!/usr/bin/env bash
# The GPU check (issues 13 and 14), for a machine with CUDA: the GPU tests, then every benchmark with
# --device cuda, each writing its JSON. Under 8 minutes in all; each step has its own time limit
# so that one slow step cannot eat the others. Run from the repository root:
#
#     bash benchmarks/gpu_check.sh            # JSON to benchmarks/results/gpu/ (or to $OUT/ when set)
#
# Without CUDA it says so and exits 3 (nothing to check).
set -uo pipefail
cd "$(dirname "$0")/.."
DEST="${OUT:-benchmarks/results/gpu}"
mkdir -p "$DEST"
LOG="$DEST/gpu_check.log"
python - <<'PY' || { echo "gpu_check: no CUDA device; nothing ran" | tee "$LOG"; exit 3; }
import sys, torch
sys.exit(0 if torch.cuda.is_available() else 1)
PY
pip install -q -e ".[test,bench,sfm]" >/dev/null 2>&1 || echo "gpu_check: warning: pip install failed; using what is installed"
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv | tee "$LOG"
status=0
step() {  # step NAME SECONDS COMMAND...
  local name=$1 limit=$2; shift 2
  echo "=== $name (limit ${limit}s) $(date +%T)" | tee -a "$LOG"
  timeout "$limit" "$@" 2>&1 | tail -n 60 | tee -a "$LOG"
  local rc=${PIPESTATUS[0]}
  [ "$rc" -eq 0 ] || { echo "=== $name FAILED (exit $rc)" | tee -a "$LOG"; status=1; }
}
step "GPU tests" 120 python -m pytest -q -m gpu -p no:cacheprovider
step "host syncs" 60 python -m pytest -q tests/test_host_syncs.py -p no:cacheprovider
step "engine" 100 python benchmarks/bench_engine.py --device cuda --repeats 5 --kornia-max 64 --out "$DEST/bench_engine_cuda.json"
step "strategies" 150 python benchmarks/bench_strategies.py --device cuda --repeats 5 --out "$DEST/bench_strategies_cuda.json"
# issue 13's GPU goal: epipolar_local on 64 pairs x 2k matches in one call, at most 1 ms per pair
step "batch 64x2000" 120 python benchmarks/bench_strategies.py --device cuda --repeats 3 --no-motorcycle --sizes "" --ragged 0 --batch 64 --batch-matches 2000 --out "$DEST/bench_batch64_cuda.json"
step "pipeline" 60 python benchmarks/bench_pipeline.py --device cuda --repeats 2 --out "$DEST/bench_pipeline_cuda.json"
# issue 14's GPU goal: verify_colmap_database on the device against pycolmap.verify_matches (CPU)
step "five-point solver" 40 python benchmarks/bench_five_point.py --device cuda --repeats 5 --out "$DEST/bench_five_point_cuda.json"
step "verify" 150 python benchmarks/bench_verify.py --quick --device cuda --out "$DEST/bench_verify_cuda.json"
echo "=== done $(date +%T), status $status" | tee -a "$LOG"
exit $status
