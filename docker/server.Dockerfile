# The policy server: release binary, the shipped models and the frozen encoders' weights
# (all-MiniLM-L6-v2; EfficientNet-Lite0, converted to safetensors without torch).
# Build from the repository root:  docker build -f docker/server.Dockerfile -t skilldiffuser-server .
FROM rust:1.95-bookworm AS build
RUN apt-get update && apt-get install -y --no-install-recommends python3-pip python3-numpy \
    && rm -rf /var/lib/apt/lists/* && pip install --break-system-packages safetensors
WORKDIR /src
COPY Cargo.toml Cargo.lock rust-toolchain.toml ./
COPY proto proto
COPY server server
COPY scripts/setup-encoder.sh scripts/convert_efficientnet.py scripts/
RUN cargo build --release --locked --bin skilldiffuser
RUN SKILLDIFFUSER_HOME=/opt/skilldiffuser PIP_BREAK_SYSTEM_PACKAGES=1 bash scripts/setup-encoder.sh

FROM debian:bookworm-slim
COPY --from=build /src/target/release/skilldiffuser /usr/local/bin/skilldiffuser
COPY --from=build /opt/skilldiffuser /opt/skilldiffuser
COPY models /models
ENV SKILLDIFFUSER_HOME=/opt/skilldiffuser \
    SKILLDIFFUSER_CHECKPOINT=/models/mt10-state \
    SKILLDIFFUSER_ADDR=0.0.0.0:50051 \
    SKILLDIFFUSER_METRICS_ADDR=0.0.0.0:9090 \
    RAYON_NUM_THREADS=1
EXPOSE 50051 9090
HEALTHCHECK --interval=10s --timeout=5s --start-period=60s CMD ["skilldiffuser", "health", "--addr", "127.0.0.1:50051"]
ENTRYPOINT ["skilldiffuser", "serve"]
