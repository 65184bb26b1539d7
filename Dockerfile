# The GenDP policy server image: CUDA runtime + torch (CUDA build) + protocols, client, server.
#
#   docker build -t gendp-server .
#   docker run --gpus all --network host -v /path/to/checkpoint:/checkpoint:ro gendp-server
#
# Settings: GENDP_SERVER_* environment variables (e.g. -e GENDP_SERVER_SERVER_ID=gpu-1,
# -e GENDP_SERVER_ZENOH__LISTEN='["tcp/0.0.0.0:7447"]'), a YAML file passed with
# --config, or flags after the image name (they are appended to `gendp-server serve`).
ARG CUDA_IMAGE=nvidia/cuda:12.8.1-cudnn-runtime-ubuntu24.04
FROM ${CUDA_IMAGE}

# torch's CUDA build comes from the PyTorch index (never the CPU wheel from PyPI).
ARG TORCH_SPEC="torch==2.13.0"
ARG TORCH_INDEX_URL=https://download.pytorch.org/whl/cu128

ENV DEBIAN_FRONTEND=noninteractive \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    VIRTUAL_ENV=/opt/gendp \
    PATH=/opt/gendp/bin:$PATH

RUN apt-get update \
 && apt-get install -y --no-install-recommends python3 python3-venv ca-certificates \
 && rm -rf /var/lib/apt/lists/* \
 && python3 -m venv "$VIRTUAL_ENV" \
 && pip install --upgrade pip \
 && pip install "$TORCH_SPEC" --index-url "$TORCH_INDEX_URL"

# Dependencies change less often than code: install the three distributions' folders
# (the same `pip install protocols client server` the tests check builds and runs).
COPY protocols /src/protocols
COPY client /src/client
COPY server /src/server
RUN pip install /src/protocols /src/client /src/server \
 && python -c "import torch, gendp_server.service.server, gendp_server.cli" \
 && useradd --system --create-home --home-dir /home/gendp gendp

USER gendp
WORKDIR /home/gendp
ENV GENDP_SERVER_CHECKPOINT=/checkpoint \
    GENDP_SERVER_DEVICE=auto \
    GENDP_SERVER_LOG_FORMAT=json \
    HF_HOME=/home/gendp/.cache/huggingface

# zenoh (peer listening on every interface) and the Prometheus endpoint.
EXPOSE 7447 9464 50051

# Queries this server's info over zenoh (same settings as `serve`); healthy when "ready".
HEALTHCHECK --interval=15s --timeout=10s --start-period=180s --retries=3 \
  CMD ["gendp-server", "health", "--timeout", "5"]

ENTRYPOINT ["gendp-server", "serve"]
CMD []
