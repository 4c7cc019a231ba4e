# The server and an evaluation against it, side by side (from the repository root):
#   docker compose -f docker/compose.yaml up --abort-on-container-exit
# The evaluation's results.json and plots land in runs/docker-eval/ (writable by uid 10001).
services:
  server:
    image: skilldiffuser-server:0.1.0
    build: { context: .., dockerfile: docker/server.Dockerfile }
    ports: ["50051:50051", "9090:9090"]
    stop_grace_period: 30s
  eval:
    image: skilldiffuser-eval:0.1.0
    build: { context: .., dockerfile: docker/eval.Dockerfile }
    depends_on:
      server: { condition: service_healthy }
    volumes: ["../runs/docker-eval:/results"]
