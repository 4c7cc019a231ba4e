# The policy server: release binary, the shipped models and the frozen encoders' weights
# (all-MiniLM-L6-v2; EfficientNet-Lite0, converted to safetensors without torch).
# Build from the repository root:  docker build -f docker/server.Dockerfile -t skilldiffuser-server .
# (podman: add --format docker, or the OCI format drops the HEALTHCHECK.)
FROM rust:1.95-bookworm AS build
RUN apt-get update && apt-get install -y --no-install-recommends python3-pip python3-numpy \
    && rm -rf /var/lib/apt/lists/* \
    && pip install --no-cache-dir --break-system-packages safetensors==0.8.0
WORKDIR /src
COPY Cargo.toml Cargo.lock rust-toolchain.toml ./
COPY proto proto
COPY server server
COPY vendor vendor
# No debug line tables in the image (the workspace profile keeps them for profiling): 30 MB, not 130.
RUN CARGO_PROFILE_RELEASE_DEBUG=false cargo build --release --locked --bin skilldiffuser
COPY scripts/setup-encoder.sh scripts/convert_efficientnet.py scripts/
RUN SKILLDIFFUSER_HOME=/opt/skilldiffuser PIP_BREAK_SYSTEM_PACKAGES=1 bash scripts/setup-encoder.sh

# The runtime image: no compiler, no Python, a user without a login or a home.
FROM debian:bookworm-slim
RUN useradd --system --uid 10001 --user-group --no-create-home --shell /usr/sbin/nologin skilldiffuser
COPY --from=build /src/target/release/skilldiffuser /usr/local/bin/skilldiffuser
COPY --from=build /opt/skilldiffuser /opt/skilldiffuser
COPY models /models
USER 10001:10001
ENV SKILLDIFFUSER_HOME=/opt/skilldiffuser \
    SKILLDIFFUSER_CHECKPOINT=/models/mt10-state \
    SKILLDIFFUSER_ADDR=0.0.0.0:50051 \
    SKILLDIFFUSER_METRICS_ADDR=0.0.0.0:9090 \
    SKILLDIFFUSER_THREADS=2
EXPOSE 50051 9090
HEALTHCHECK --interval=10s --timeout=5s --start-period=60s CMD ["skilldiffuser", "health", "--addr", "127.0.0.1:50051"]
STOPSIGNAL SIGTERM
ENTRYPOINT ["skilldiffuser", "serve"]
