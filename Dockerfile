# One image per role of the stack, from the role's extra (pyproject.toml): ROLE=server
# (the console server: no torch, no MuJoCo), control (the control process, on the
# simulation or the robot), worker (training), all (everything; the default). The compose
# file builds each service's role and picks the command. Built and run where a Docker
# engine is available (the development machines have none).
FROM python:3.11-slim

# EGL + Mesa for MuJoCo's offscreen rendering on CPU; nothing else is needed at run time.
RUN apt-get update && apt-get install -y --no-install-recommends \
        libegl1 libgl1 libegl-mesa0 libgl1-mesa-dri libglib2.0-0 \
    && rm -rf /var/lib/apt/lists/*

WORKDIR /app
COPY pyproject.toml README.md alembic.ini ./
COPY contract contract
COPY control control
COPY server server
COPY learning learning
COPY robocopilot robocopilot
COPY migrations migrations
COPY web web
ARG ROLE=all
# TORCH_SPEC: the default resolves to the registry's default build (CUDA-enabled on
# x86_64, which the GPU worker wants); pass a CPU-only spec for a smaller image. The
# server's image has no torch at all.
ARG TORCH_SPEC="torch>=2.4"
RUN if [ "${ROLE}" != server ]; then pip install --no-cache-dir "${TORCH_SPEC}"; fi \
    && pip install --no-cache-dir ".[${ROLE}]"

ENV MUJOCO_GL=egl \
    ROBOCOPILOT_DATA_DIR=/data \
    PYTHONUNBUFFERED=1
RUN useradd --create-home robocopilot && mkdir -p /data /outbox \
    && chown robocopilot /data /outbox
USER robocopilot
ENTRYPOINT ["robocopilot"]
CMD ["server", "--host", "0.0.0.0"]
