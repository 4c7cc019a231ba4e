#!/usr/bin/env bash
# Serve one checkpoint and evaluate it: `bash scripts/evaluate.sh CHECKPOINT SUITE OUT [ARGS...]`,
# SUITE = mt10 | lorel | lorel-compose, ARGS passed to `skilldiffuser-eval SUITE` (e.g.
# `--episodes 5 --seeds 0 1 2 --workers 2`). The server gets a free port and its log goes to
# OUT/server.log; it is stopped when the evaluation ends. Results: OUT/results.json and PNGs.
# SKILLDIFFUSER_BIN picks the binary (default: the release build).
set -euo pipefail
cd "$(dirname "$0")/.."
[[ $# -ge 3 ]] || { echo "usage: $0 CHECKPOINT mt10|lorel|lorel-compose OUT [skilldiffuser-eval args]" >&2; exit 2; }
CHECKPOINT=$1 SUITE=$2 OUT=$3
shift 3
mkdir -p "$OUT"
PORT=$(python3 -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')
"${SKILLDIFFUSER_BIN:-./target/release/skilldiffuser}" serve --checkpoint "$CHECKPOINT" --addr "127.0.0.1:$PORT" \
    --metrics-addr off > "$OUT/server.log" 2>&1 &
SERVER=$!
trap 'kill -TERM $SERVER 2>/dev/null; wait $SERVER 2>/dev/null || true' EXIT
skilldiffuser-eval "$SUITE" --server "127.0.0.1:$PORT" --out "$OUT" "$@"
