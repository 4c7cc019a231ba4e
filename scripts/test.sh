#!/usr/bin/env bash
# The test suite: formatting, lints, then every test (release build: the tests train real models).
set -euo pipefail
cd "$(dirname "$0")/.."
export RAYON_NUM_THREADS=1   # fastest for these kernels on 2 cores (shared/reference/rust-stack.md)
cargo fmt --all --check
cargo clippy --release --all-targets -- -D warnings
cargo test --release
