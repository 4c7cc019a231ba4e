# The server and the evaluation client, side by side:  docker compose -f docker/compose.yaml up
services:
  server:
    build: { context: .., dockerfile: docker/server.Dockerfile }
    ports: ["50051:50051", "9090:9090"]
  eval:
    build: { context: .., dockerfile: docker/eval.Dockerfile }
    depends_on:
      server: { condition: service_healthy }
    volumes: ["../runs/docker-eval:/results"]
