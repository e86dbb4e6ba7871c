# One image per role of the stack, from the role's extra (pyproject.toml): ROLE=server
# (the console server: no torch, no MuJoCo), control (the control process, on the
# simulation or the robot), worker (training), all (everything; the default). The compose
# file builds each service's role and picks the command. Where no image registry is
# reachable, scripts/images.sh builds on a base made from Debian's packages instead
# (BASE) and installs from a wheelhouse made on the host (PIP_OPTIONS).
ARG BASE=python:3.11-slim
FROM ${BASE}

# EGL + Mesa for MuJoCo's offscreen rendering on CPU, and the OpenMP runtime Pinocchio's
# wheels link against; nothing else is needed at run time. A base that has them already
# (scripts/images.sh's) needs no package index.
ARG RUNTIME_PACKAGES="libegl1 libgl1 libegl-mesa0 libgl1-mesa-dri libglib2.0-0 libgomp1"
RUN if ! dpkg-query -W ${RUNTIME_PACKAGES} >/dev/null 2>&1; then \
      apt-get update && apt-get install -y --no-install-recommends ${RUNTIME_PACKAGES} \
      && rm -rf /var/lib/apt/lists/*; \
    fi
# A virtual environment of its own: a Debian base's Python refuses system-wide installs.
RUN python3 -m venv /opt/robocopilot
ENV PATH=/opt/robocopilot/bin:$PATH

WORKDIR /app
ARG ROLE=all
# TORCH_SPEC: the default resolves to the registry's default build (CUDA-enabled on
# x86_64, which the GPU worker wants); pass a CPU-only spec for a smaller image. The
# server's image has no torch at all.
ARG TORCH_SPEC="torch>=2.4"
# PIP_OPTIONS: e.g. "--no-index --find-links /wheels" with a wheelhouse mounted there.
ARG PIP_OPTIONS=""
# The role's dependencies first, in a layer of their own: an edit to the code (or the
# README) rebuilds the small layers below, not this one (minutes per image).
COPY pyproject.toml scripts/images/requirements.py ./
RUN if [ "${ROLE}" != server ]; then \
      pip install --no-cache-dir ${PIP_OPTIONS} "${TORCH_SPEC}"; fi \
    && python3 requirements.py "${ROLE}" > /tmp/requirements.txt \
    && pip install --no-cache-dir ${PIP_OPTIONS} -r /tmp/requirements.txt \
    && rm requirements.py /tmp/requirements.txt
COPY README.md alembic.ini ./
COPY contract contract
COPY control control
COPY server server
COPY learning learning
COPY robocopilot robocopilot
COPY migrations migrations
COPY web web
# The project itself; its dependencies are all in already (pip checks they are).
RUN pip install --no-cache-dir --no-deps ${PIP_OPTIONS} . && pip check

ENV MUJOCO_GL=egl \
    ROBOCOPILOT_DATA_DIR=/data \
    PYTHONUNBUFFERED=1
RUN useradd --create-home robocopilot && mkdir -p /data /outbox \
    && chown robocopilot /data /outbox
USER robocopilot
ENTRYPOINT ["robocopilot"]
CMD ["server", "--host", "0.0.0.0"]
