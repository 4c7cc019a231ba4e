#!/usr/bin/env bash
# Installs everything the project needs on a fresh machine (Debian, root or sudo-less root):
# Mesa's EGL for headless MuJoCo rendering, the Python client with Meta-World, the frozen language
# encoder's weights, and the release build of the server.
set -euo pipefail
cd "$(dirname "$0")/.."
if command -v apt-get >/dev/null && [[ $(id -u) -eq 0 ]]; then
  apt-get update -qq
  DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends \
    libegl1 libegl-mesa0 libgl1-mesa-dri libgbm1 >/dev/null
fi
python3 -m pip install -q -e "client-py[sim,plots,dev,minari,ray]"
bash scripts/setup-encoder.sh
RAYON_NUM_THREADS=1 cargo build --release
