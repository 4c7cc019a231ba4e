# The evaluation client: Meta-World on MuJoCo with Mesa's EGL (software rendering, no GPU).
# Build from the repository root:  docker build -f docker/eval.Dockerfile -t skilldiffuser-eval .
FROM python:3.11-slim-bookworm
RUN apt-get update && apt-get install -y --no-install-recommends \
        libegl1 libegl-mesa0 libgl1-mesa-dri libgbm1 libglx-mesa0 libgles2 \
    && rm -rf /var/lib/apt/lists/*
WORKDIR /client
COPY client-py/pyproject.toml client-py/README.md ./
COPY client-py/src src
RUN pip install --no-cache-dir ".[sim,plots]"
ENV MUJOCO_GL=egl LP_NUM_THREADS=1
ENTRYPOINT ["skilldiffuser-eval"]
CMD ["mt10", "--server", "server:50051", "--episodes", "3", "--seeds", "0", "--out", "/results"]
