# hostpg image for Ray cluster nodes (KubeRay head and GPU workers, see kuberay-raycluster.yaml)
# and the control container (Prefect server, MLflow server, Prefect worker). Build from the
# repository root, so the build context is the repo:
#
#   docker build -f deploy/Dockerfile -t hostpg:0.1.0 .
#
# deploy/Dockerfile.dockerignore keeps .venv, .hostpg and other local state out of the context.
# The torch wheel from PyPI bundles its CUDA libraries: the node only needs the NVIDIA driver
# (the device plugin / container toolkit mounts it); on a CPU node the same image runs on CPU.
FROM python:3.11-slim

# open3d needs libusb, libGL, libEGL (as in deploy/install_system_deps.sh); deploy/services.sh
# needs ps, curl and setsid; KubeRay's default health probes need wget.
RUN apt-get update \
 && apt-get install -y --no-install-recommends libusb-1.0-0 libgl1 libegl1 libgomp1 procps curl wget util-linux \
 && rm -rf /var/lib/apt/lists/*

WORKDIR /opt/hostpg
COPY pyproject.toml README.md ./
COPY flows flows
COPY tasks tasks
COPY models models
COPY storage storage
COPY deploy deploy

# The venv lives where deploy/services.sh and the Makefile expect it (<repo>/.venv). Editable
# install: Prefect loads entrypoints by file path (flows/process.py) and they must be the same
# modules Ray workers import. Ray is pinned so every node, driver and client run one version.
RUN python -m venv .venv \
 && .venv/bin/pip install --no-cache-dir torch==2.13.0 \
 && .venv/bin/pip install --no-cache-dir -e . "ray[default]==2.61.0"

ENV PATH=/opt/hostpg/.venv/bin:$PATH \
    HOSTPG_HOME=/data/hostpg \
    PREFECT_SERVER_ANALYTICS_ENABLED=false \
    RAY_USAGE_STATS_ENABLED=0
