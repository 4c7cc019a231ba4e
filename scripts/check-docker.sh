#!/usr/bin/env bash
# No Docker engine runs here: check instead that every file the images COPY from the build
# context exists, so the images build where an engine does.
set -euo pipefail
cd "$(dirname "$0")/.."
status=0
for f in docker/*.Dockerfile; do
  # COPY lines without --from: every argument but the last is a source path.
  while read -r line; do
    read -ra parts <<< "${line#COPY }"
    for src in "${parts[@]:0:${#parts[@]}-1}"; do
      [[ -e "$src" ]] || { echo "$f: COPY source missing: $src"; status=1; }
    done
  done < <(grep -E '^COPY ' "$f" | grep -v -- '--from=')
done
[[ $status -eq 0 ]] && echo "docker: every COPY source exists"
exit $status
