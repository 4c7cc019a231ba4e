#!/usr/bin/env bash
# The speed benchmark (issue 7): planner cost against the machine's probes and floors, then serving
# latency and batching throughput on loopback. Prints both tables and keeps them, with the JSON of the
# first, in docs/results/speed/ (pass OUT=dir to write elsewhere). Takes ~10 minutes on 2 cores.
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${OUT:-docs/results/speed}
BIN=./target/release/skilldiffuser
mkdir -p "$OUT"
export RAYON_NUM_THREADS=${RAYON_NUM_THREADS:-1}
{
  echo "# skilldiffuser bench ($(date -u +%FT%TZ), RAYON_NUM_THREADS=$RAYON_NUM_THREADS)"
  echo
  "$BIN" bench --configs default,paper --batches 1,16 --ddim-steps 10 --weights f32,bf16 \
    --repeats 3 --json "$OUT/bench.json"
  echo
  echo "# skilldiffuser bench-serve (models/mt10-state)"
  echo
  "$BIN" bench-serve --checkpoint models/mt10-state
} | tee "$OUT/bench.md"
