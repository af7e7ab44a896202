# The ViDiHand image for every node of a cluster (Ray head and workers, KubeRay pods, SLURM
# nodes through Apptainer/Enroot): exactly the locked environment `make setup` installs, then
# the project. docs/cluster.md#launching-on-a-cluster says how it is used.
#
#   docker build -f deploy/Dockerfile -t REGISTRY/vidihand:cuda .                          # GPU nodes
#   docker build -f deploy/Dockerfile --build-arg TORCH_VARIANT=cpu -t REGISTRY/vidihand:cpu .
#
# Python 3.11: requirements/lock.txt was resolved on Linux, Python 3.11 (its header), and pins
# ray==2.61.0 (with the default and train extras: the job server and Ray Train), so the Ray of
# every node is the lock's. The GPU build needs no CUDA base image: PyPI's torch 2.13.0 brings
# its CUDA runtime as nvidia-* wheels, and the node's driver comes from the host (NVIDIA
# container toolkit / KubeRay's GPU pods). Not built in this repository's CI: that machine has
# no registry access for base images.
ARG BASE_IMAGE=python:3.11-slim-bookworm
FROM ${BASE_IMAGE}

# cuda: PyPI's torch (CUDA on Linux); cpu: the CPU build of the same release.
ARG TORCH_VARIANT=cuda
ENV PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1

RUN apt-get update \
    && apt-get install -y --no-install-recommends procps \
    && rm -rf /var/lib/apt/lists/*

WORKDIR /app
COPY requirements/ requirements/

# The Makefile's `make setup`, step by step (its comments say why):
# 1. the lock, every file checked against its hash; --no-deps: the lock is the whole set.
RUN python -m pip install --require-hashes --no-deps -r requirements/lock.txt
# 2. torch at the pinned version (not in the lock: its build differs per machine).
RUN if [ "$TORCH_VARIANT" = "cpu" ]; then \
        python -m pip install --index-url https://download.pytorch.org/whl/cpu -r requirements/torch.txt; \
    else \
        python -m pip install -r requirements/torch.txt; \
    fi
# 3. the project, editable as `make setup` installs it (the CLI reads conf/ beside pipeline/),
#    without dependencies, built with the locked setuptools; 4. nothing missing.
COPY pyproject.toml README.md ./
COPY cache_schema/ cache_schema/
COPY conf/ conf/
COPY hydra_plugins/ hydra_plugins/
COPY pipeline/ pipeline/
COPY stages/ stages/
COPY vidihand/ vidihand/
RUN python -m pip install --no-deps --no-build-isolation -e . && python -m pip check

# Node-local scratch (staged inputs and outputs of an object-store run, the feature cache):
# mount a local disk here; `storage.scratch_dir` or VIDIHAND_SCRATCH name another.
ENV VIDIHAND_SCRATCH=/scratch
RUN mkdir -p /scratch
