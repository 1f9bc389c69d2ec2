# The model servers (deploy/models) for a GPU host. Build from the repository root:
#   docker build -f deploy/models/Dockerfile -t la3d-models .
# Run with the host's GPUs (the NVIDIA Container Toolkit) and the weights mounted:
#   docker run --gpus all -p 8080:8080 -v "$PWD/weights:/weights:ro" \
#     -v "$PWD/deploy/models/compose:/etc/la3d:ro" la3d-models
#
# The CUDA runtime comes with torch's PyPI wheels (CUDA 13.2 for torch 2.15: cuBLAS, cuDNN
# and the rest, about 3 GB), the same wheels the tests run on CPU. A CUDA base image would
# carry a second copy of those libraries; what the host must give is the NVIDIA driver
# (580 or newer for CUDA 13), which the container toolkit mounts in.
FROM python:3.11-slim-bookworm
ENV NVIDIA_VISIBLE_DEVICES=all \
    NVIDIA_DRIVER_CAPABILITIES=compute,utility \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PYTHONUNBUFFERED=1 \
    HF_HOME=/weights/huggingface \
    HF_HUB_OFFLINE=1
# HF_HUB_OFFLINE: a hub id is read from the mounted cache only; the servers never download.
RUN apt-get update \
    && apt-get install -y --no-install-recommends libglib2.0-0 \
    && rm -rf /var/lib/apt/lists/* \
    && useradd --system --uid 10001 la3d
WORKDIR /opt/la3d-models
COPY deploy/models/requirements.txt deploy/models/requirements-nodeps.txt ./
RUN pip install -r requirements.txt \
    && pip install --no-deps -r requirements-nodeps.txt
COPY deploy/models/la3d_models ./la3d_models
USER la3d
EXPOSE 8080
ENTRYPOINT ["python", "-m", "la3d_models"]
CMD ["--config", "/etc/la3d/servers.toml"]
