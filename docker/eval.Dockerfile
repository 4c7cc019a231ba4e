# The evaluation client: Meta-World on MuJoCo with Mesa's EGL (software rendering, no GPU).
# Build from the repository root:  docker build -f docker/eval.Dockerfile -t skilldiffuser-eval .
FROM python:3.11-slim-bookworm
RUN apt-get update && apt-get install -y --no-install-recommends \
        libegl1 libegl-mesa0 libgl1-mesa-dri libgbm1 libglx-mesa0 libgles2 \
    && rm -rf /var/lib/apt/lists/* \
    && useradd --system --uid 10001 --user-group --create-home --shell /usr/sbin/nologin eval
WORKDIR /client
COPY docker/eval-constraints.txt /tmp/constraints.txt
COPY client-py/pyproject.toml client-py/README.md ./
COPY client-py/src src
RUN pip install --no-cache-dir -c /tmp/constraints.txt ".[sim,plots]"
# Results go to /results: mount a directory the eval user (10001) may write.
RUN mkdir /results && chown eval:eval /results
USER 10001:10001
ENV MUJOCO_GL=egl LP_NUM_THREADS=1 MPLCONFIGDIR=/tmp/matplotlib
ENTRYPOINT ["skilldiffuser-eval"]
CMD ["mt10", "--server", "server:50051", "--episodes", "3", "--seeds", "0", "--out", "/results"]
