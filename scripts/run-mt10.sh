#!/usr/bin/env bash
# The main job: serve the default model (models/mt10-state) and evaluate it on Meta-World MT10
# with a short episode count, printing the per-task table. More episodes/seeds: pass them through,
# e.g. `bash scripts/run-mt10.sh --episodes 10 --seeds 0 1 2`.
set -euo pipefail
cd "$(dirname "$0")/.."
ADDR=127.0.0.1:50051
./target/release/skilldiffuser serve --checkpoint models/mt10-state --addr "$ADDR" --metrics-addr off &
SERVER=$!
trap 'kill -TERM $SERVER 2>/dev/null; wait $SERVER 2>/dev/null || true' EXIT
args=("$@")
[[ ${#args[@]} -eq 0 ]] && args=(--episodes 2 --seeds 0)
skilldiffuser-eval mt10 --server "$ADDR" --out runs/eval-mt10 "${args[@]}"
