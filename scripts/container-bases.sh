#!/usr/bin/env bash
# Podman, and the base images the Dockerfiles name, on a machine that cannot reach a container
# registry. Where `podman pull` works this script pulls and changes nothing else; only where it
# fails does it build local stand-ins under the official names, so the Dockerfiles stay unchanged:
#
#   debian:bookworm-slim       a Debian root filesystem from `debootstrap --variant=minbase`
#   rust:1.95-bookworm         that + gcc + this machine's own Rust toolchain (rust-toolchain.toml)
#   python:3.11-slim-bookworm  that + Debian's python3 (3.11) in a venv on PATH, as the official image
#
# The stand-ins for build stages also trust this machine's extra CA certificates
# (/usr/local/share/ca-certificates), which an intercepting egress proxy needs; the runtime
# images never see them. Why each podman setting: ../docs/deploy.md ("Containers without a registry").
set -euo pipefail
cd "$(dirname "$0")/.."

RUST_VERSION="$(sed -n 's/^channel *= *"\(.*\)"/\1/p' rust-toolchain.toml)"
DEBIAN_IMAGE="docker.io/library/debian:bookworm-slim"
RUST_IMAGE="docker.io/library/rust:${RUST_VERSION%.*}-bookworm"
PYTHON_IMAGE="docker.io/library/python:3.11-slim-bookworm"

install_podman() {
  # netavark + aardvark-dns, not the CNI plugins apt picks first for podman's network stack:
  # without a DNS plugin the CNI bridge does not resolve container names (`--network-alias`).
  # catatonit (a Recommends) builds the pause image `podman kube play` needs; iptables (another)
  # is netavark's firewall driver: without it a bridge network fails ("netavark: No such file or
  # directory") on a machine that does not ship it.
  if ! command -v podman >/dev/null || ! command -v runc >/dev/null || ! command -v debootstrap >/dev/null \
      || [[ ! -x /usr/lib/podman/aardvark-dns ]] || ! command -v catatonit >/dev/null \
      || ! command -v iptables >/dev/null; then
    apt-get update -qq
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends \
      podman runc debootstrap fuse-overlayfs uidmap netavark aardvark-dns catatonit iptables >/dev/null
  fi
  # crun (podman's default) fails on this host's cgroup-v1 mounts; podman's default ulimits
  # exceed what the sandbox may set (setrlimit: Operation not permitted).
  if [[ ! -f /etc/containers/containers.conf ]]; then
    mkdir -p /etc/containers
    printf '[containers]\ndefault_ulimits = []\npids_limit = 0\n\n[engine]\nruntime = "runc"\n' \
      > /etc/containers/containers.conf
  fi
  if ! grep -q '^network_backend' /etc/containers/containers.conf; then
    printf '\n[network]\nnetwork_backend = "netavark"\n' >> /etc/containers/containers.conf
  fi
}

have() { podman image exists "$1"; }

pulled() {
  have "$1" || timeout 60 podman pull -q "$1" >/dev/null 2>&1
}

# The first mirror apt on this machine uses (deb822 or one-line sources).
debian_mirror() {
  cat /etc/apt/sources.list.d/*.sources /etc/apt/sources.list 2>/dev/null \
    | sed -n -e 's/^URIs: *\(.*\/debian\)\/*$/\1/p' -e 's/^deb *\(http[^ ]*\/debian\)\/* bookworm .*/\1/p' \
    | head -1
}

make_debian() {
  local root
  root="$(mktemp -d)"
  echo "container bases: debootstrap bookworm from $(debian_mirror) (~2 min)"
  debootstrap --variant=minbase bookworm "$root" "$(debian_mirror)" >/dev/null
  rm -rf "$root"/var/cache/apt/archives/*.deb "$root"/var/lib/apt/lists/*
  tar -C "$root" -c . | podman import -q - "$DEBIAN_IMAGE" >/dev/null
  rm -rf "$root"
}

# A build context holding this machine's extra CA certificates, plus what else a stand-in copies.
context_with_certs() {
  local ctx
  ctx="$(mktemp -d)"
  mkdir -p "$ctx/certs"
  cp /usr/local/share/ca-certificates/*.crt "$ctx/certs/" 2>/dev/null || true
  echo "$ctx"
}

make_rust() {
  local ctx toolchain
  ctx="$(context_with_certs)"
  # From the repository root, rustup resolves rust-toolchain.toml: the pinned toolchain.
  toolchain="$(rustc --print sysroot)"
  # rustc, cargo and the x86_64 std only: the docs under share/ are 0.8 GB.
  tar -C "$toolchain" -c bin lib libexec etc | tar -C "$ctx" -x --one-top-level=toolchain
  cat > "$ctx/Dockerfile" <<EOF
FROM $DEBIAN_IMAGE
RUN apt-get update && apt-get install -y --no-install-recommends ca-certificates gcc libc6-dev make pkg-config \\
    && rm -rf /var/lib/apt/lists/*
COPY certs/ /usr/local/share/ca-certificates/
RUN update-ca-certificates
COPY toolchain /usr/local/rust
ENV PATH=/usr/local/rust/bin:/usr/local/cargo/bin:\$PATH CARGO_HOME=/usr/local/cargo
EOF
  echo "container bases: $RUST_IMAGE from $toolchain"
  podman build -q --network host -t "$RUST_IMAGE" "$ctx" >/dev/null
  rm -rf "$ctx"
}

make_python() {
  local ctx
  ctx="$(context_with_certs)"
  cat > "$ctx/Dockerfile" <<EOF
FROM $DEBIAN_IMAGE
RUN apt-get update && apt-get install -y --no-install-recommends ca-certificates python3 python3-venv \\
    && rm -rf /var/lib/apt/lists/* && python3 -m venv /usr/local/python
COPY certs/ /usr/local/share/ca-certificates/
RUN update-ca-certificates
ENV PATH=/usr/local/python/bin:\$PATH PIP_CERT=/etc/ssl/certs/ca-certificates.crt
EOF
  echo "container bases: $PYTHON_IMAGE from Debian's python3"
  podman build -q --network host -t "$PYTHON_IMAGE" "$ctx" >/dev/null
  rm -rf "$ctx"
}

install_podman
pulled "$DEBIAN_IMAGE" || make_debian
pulled "$RUST_IMAGE" || make_rust
pulled "$PYTHON_IMAGE" || make_python
echo "container bases: $DEBIAN_IMAGE $RUST_IMAGE $PYTHON_IMAGE ready"
