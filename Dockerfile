# The gcrl image: every role (learner, detector, actor; `gcrl` is the entry point), and with
# --target router a small one for the Zenoh router alone (no torch, no MuJoCo).
#
#   podman build -t gcrl:0.1.0 .                               # CPU build of torch (the default)
#   podman build -t gcrl:0.1.0-gpu --build-arg VARIANT=gpu .   # CUDA build of torch + the detector extra
#   podman build -t gcrl-router:0.1.0 --target router .
#   (docker build takes the same arguments)
#
# BASE is any Debian-like image with Python 3.10+ and its venv module, the same for every
# stage (the virtual environment is copied between them): the public python:3.11-slim-bookworm
# by default; deploy/container_check.sh builds one locally from Debian's packages
# (--build-arg BASE=localhost/gcrl-base:bookworm) where no image registry is reachable.
# TORCH_CPU_INDEX is where the CPU build of torch comes from (PyTorch's own CPU wheel index;
# empty: pip's own configuration, e.g. PIP_FIND_LINKS pointing at a directory with the wheel).
ARG BASE=python:3.11-slim-bookworm

FROM ${BASE} AS build
ARG VARIANT=cpu
ARG TORCH_VERSION=2.13.0
ARG TORCH_CPU_INDEX=https://download.pytorch.org/whl/cpu
ARG PIP_FIND_LINKS=
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1 PIP_ROOT_USER_ACTION=ignore
RUN python3 -m venv /opt/gcrl
ENV PATH=/opt/gcrl/bin:$PATH
# torch first and pinned, so the project's bare "torch>=2.2" finds it installed.
RUN case "$VARIANT" in \
      cpu) pip install ${TORCH_CPU_INDEX:+--extra-index-url "$TORCH_CPU_INDEX"} "torch==${TORCH_VERSION}+cpu" ;; \
      gpu) pip install "torch==${TORCH_VERSION}" ;; \
      *) echo "VARIANT is cpu or gpu, not '$VARIANT'" >&2; exit 2 ;; \
    esac
COPY pyproject.toml README.md LICENSE /src/
COPY protocol /src/protocol
COPY actors /src/actors
COPY learner /src/learner
COPY detector_service /src/detector_service
COPY inference_service /src/inference_service
COPY deploy /src/deploy
RUN if [ "$VARIANT" = gpu ]; then extras="[detector]"; else extras=""; fi \
    && pip install "/src${extras}" \
    && python -c "import torch, mujoco, zenoh, mcap; print('torch', torch.__version__)"

# The router's environment: Zenoh and numpy, and gcrl without its heavy dependencies
# (`gcrl router` imports neither torch nor MuJoCo).
FROM ${BASE} AS router-build
ARG PIP_FIND_LINKS=
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1 PIP_ROOT_USER_ACTION=ignore
RUN python3 -m venv /opt/gcrl
ENV PATH=/opt/gcrl/bin:$PATH
COPY pyproject.toml README.md LICENSE /src/
COPY protocol /src/protocol
COPY actors /src/actors
COPY learner /src/learner
COPY detector_service /src/detector_service
COPY inference_service /src/inference_service
COPY deploy /src/deploy
RUN pip install "eclipse-zenoh>=1.0,<2" "numpy>=1.24" "protobuf>=4.25" \
    && pip install --no-deps /src \
    && gcrl router --help >/dev/null

FROM ${BASE} AS runtime-base
# A non-root user; /work/runs is where the roles write (a volume mounted there starts as
# this directory, owned by that user).
RUN useradd --uid 10001 --user-group --create-home --home-dir /home/gcrl --shell /usr/sbin/nologin gcrl \
    && mkdir -p /work/runs && chown -R 10001:10001 /work
ENV PATH=/opt/gcrl/bin:$PATH PYTHONUNBUFFERED=1 PYTHONDONTWRITEBYTECODE=1
WORKDIR /work
ENTRYPOINT ["gcrl"]
CMD ["--help"]

FROM runtime-base AS router
COPY --from=router-build /opt/gcrl /opt/gcrl
USER 10001
EXPOSE 7447

# The default target: every role. MuJoCo renders headless through EGL (Mesa's software
# renderer on a CPU, the NVIDIA driver's EGL where the container toolkit mounts it); a base
# image that has these libraries already (the local one) skips apt-get.
FROM runtime-base AS gcrl
USER root
RUN gl="libegl1 libegl-mesa0 libgl1 libopengl0 libgl1-mesa-dri" \
    && if ! dpkg -s $gl >/dev/null 2>&1; then \
         apt-get update && apt-get install -y --no-install-recommends $gl && rm -rf /var/lib/apt/lists/*; \
       fi
COPY --from=build /opt/gcrl /opt/gcrl
ENV MUJOCO_GL=egl
USER 10001
