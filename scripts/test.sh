#!/usr/bin/env bash
# The test suite (after scripts/setup.sh): formatting and lints, the Rust tests (release build:
# they train real models), then the Python client against the real server binary.
set -euo pipefail
cd "$(dirname "$0")/.."
export RAYON_NUM_THREADS=1   # fastest for these kernels on 2 cores (shared/reference/rust-stack.md)
cargo fmt --all --check
cargo clippy --release --all-targets -- -D warnings
cargo test --release
ruff check client-py scripts
python3 -m pytest client-py -q
bash scripts/check-docker.sh
