# autoil, CPU image: every service (router, store, success, reset, actor with robosuite/MuJoCo,
# learner on CPU). Build from the repository root:
#   docker build -f deploy/Dockerfile -t autoil:0.1.0 .
# Run: docker run --rm autoil:0.1.0 --help        (the entrypoint is the `autoil` command)
FROM python:3.11-slim-bookworm

# EGL/OSMesa for headless MuJoCo rendering (image observations), libgomp for torch/numba.
RUN apt-get update && apt-get install -y --no-install-recommends \
        libegl1 libgl1 libgles2 libosmesa6 libglib2.0-0 libgomp1 openssl ca-certificates \
    && rm -rf /var/lib/apt/lists/*

ENV PYTHONUNBUFFERED=1 PIP_NO_CACHE_DIR=1 MUJOCO_GL=egl PYOPENGL_PLATFORM=egl \
    AUTOIL_SPOOL_DIR=/var/lib/autoil/spool
WORKDIR /app

# torch first and pinned, from the CPU index: a looser request pulls a multi-GB CUDA build.
ARG TORCH_INDEX=https://download.pytorch.org/whl/cpu
RUN pip install --index-url ${TORCH_INDEX} torch==2.13.0

COPY pyproject.toml README.md ./
COPY autoil ./autoil
COPY bus ./bus
COPY actors ./actors
COPY replay_store ./replay_store
COPY success ./success
COPY learner ./learner
COPY reset_service ./reset_service
COPY policies ./policies
COPY episodes ./episodes
COPY telemetry ./telemetry
COPY broker_cfg ./broker_cfg
COPY configs ./configs
# robosuite without its numpy<2 pin (see docs/dependencies.md); its run-time needs are listed
# in pyproject.toml.
RUN pip install ".[lerobot]" && pip install --no-deps robosuite==1.5.2

RUN useradd --create-home --uid 10001 autoil \
    && mkdir -p /data /var/lib/autoil/spool /etc/autoil/zenoh \
    && chown -R autoil /data /var/lib/autoil
USER autoil
VOLUME ["/data", "/var/lib/autoil/spool"]
# Zenoh router port (autoil router / zenohd)
EXPOSE 7447
ENTRYPOINT ["autoil"]
CMD ["--help"]
