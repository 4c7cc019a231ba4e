#!/usr/bin/env bash
# The container test (CI runs it; docs/deploy.md): build both images with podman, run the server
# container until its HEALTHCHECK passes, run an evaluation from the eval container against it
# over a podman network, check the results file and the server's /metrics, stop the server with
# SIGTERM (exit 0 expected); then validate the Kubernetes manifests and run the Deployment with
# `podman kube play` until it reports SERVING. Prints image sizes and build times.
#
#   bash scripts/container-test.sh            # everything
#   SKIP_BUILD=1 bash scripts/container-test.sh   # reuse the images already built
set -euo pipefail
cd "$(dirname "$0")/.."

VERSION="$(sed -n 's/^version = "\(.*\)"/\1/p' Cargo.toml | head -1)"
SERVER_IMAGE="localhost/skilldiffuser-server:$VERSION"
EVAL_IMAGE="localhost/skilldiffuser-eval:$VERSION"
NET=skilldiffuser-test
SERVER=skilldiffuser-test-server
OUT="$(mktemp -d)"
step() { echo "container test: $*"; }

# Podman runs each replica as a pod that publishes the container ports on the host: one fits.
one_replica() { sed 's/^  replicas: .*/  replicas: 1/' deploy/k8s/deployment.yaml; }

cleanup() {
  podman rm -f "$SERVER" >/dev/null 2>&1 || true
  podman network rm -f "$NET" >/dev/null 2>&1 || true
  one_replica | podman kube down - >/dev/null 2>&1 || true
}
trap 'cleanup; rm -rf "$OUT"' EXIT
cleanup

# Polls "$@" once a second until it succeeds; fails after $1 seconds.
wait_for() {
  local limit=$1 t=0
  shift
  until "$@" >/dev/null 2>&1; do
    t=$((t + 1))
    [[ $t -lt $limit ]] || { step "timed out after ${limit}s: $*"; return 1; }
    sleep 1
  done
}

build() {
  local image=$1 dockerfile=$2 start
  start=$(date +%s)
  podman build -q --format docker --network host -t "$image" -f "$dockerfile" . >/dev/null
  step "built $image in $(($(date +%s) - start)) s, $(podman image inspect --format '{{.Size}}' "$image" \
    | awk '{printf "%.0f MB", $1 / 1e6}')"
}

bash scripts/container-bases.sh
if [[ -z "${SKIP_BUILD:-}" ]]; then
  build "$SERVER_IMAGE" docker/server.Dockerfile
  build "$EVAL_IMAGE" docker/eval.Dockerfile
fi

step "server container (network $NET, alias server)"
podman network create "$NET" >/dev/null
podman run -d --name "$SERVER" --network "$NET" --network-alias server -p 127.0.0.1::9090 \
  "$SERVER_IMAGE" >/dev/null
# Podman runs HEALTHCHECKs from systemd timers, which a CI machine may lack: run the image's own
# check by hand until it passes.
wait_for 180 podman healthcheck run "$SERVER"
step "server healthy: $(podman inspect --format '{{.State.Health.Status}}' "$SERVER")"

step "evaluation container against server:50051"
chmod a+rwx "$OUT"
podman run --rm --network "$NET" -v "$OUT:/results" "$EVAL_IMAGE" \
  mt10 --server server:50051 --tasks reach-v3 drawer-close-v3 --episodes 1 --seeds 0 \
  --max-steps 200 --workers 1 --out /results
python3 - "$OUT/results.json" <<'PY'
import json, sys
r = json.load(open(sys.argv[1]))["overall"]
assert r["n"] == 2, r
print(f"container test: results.json: {r['n']} episodes, {r['successes']} successes")
PY

metrics_port="$(podman port "$SERVER" 9090 | sed 's/.*://')"
python3 - "$metrics_port" <<'PY'
import re, sys, urllib.request
text = urllib.request.urlopen(f"http://127.0.0.1:{sys.argv[1]}/metrics", timeout=10).read().decode()
plans = re.search(r'^skilldiffuser_rpc_duration_seconds_count\{rpc="Plan"\} (\S+)$', text, re.M)
assert plans and float(plans.group(1)) > 0, text
print(f"container test: /metrics counts {float(plans.group(1)):.0f} Plan calls")
PY

podman stop -t 30 "$SERVER" >/dev/null
code="$(podman inspect --format '{{.State.ExitCode}}' "$SERVER")"
[[ "$code" == 0 ]] || { podman logs --tail 20 "$SERVER"; step "server exited $code on SIGTERM"; exit 1; }
step "server drained and exited 0 on SIGTERM"

step "Kubernetes manifests"
kubernetes-validate --strict --quiet deploy/k8s/{deployment,service,pdb,hpa,envoy}.yaml
# deployment.yaml names the image skilldiffuser-server:<version>, which podman finds as localhost/.
grep -q "image: skilldiffuser-server:$VERSION" deploy/k8s/deployment.yaml
one_replica | podman kube play --replace - >/dev/null
wait_for 180 podman exec skilldiffuser-pod-0-server skilldiffuser health --addr 127.0.0.1:50051
step "podman kube play: the Deployment's pod reports SERVING ($(podman pod ps --format '{{.Name}} {{.Status}}'))"
