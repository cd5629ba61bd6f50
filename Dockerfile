# planner_service image. The checkpoint is not baked in: mount it at /checkpoint (see docs/operations.md, "Docker").
#   docker build -t planner-service .                                # CPU torch
#   docker build --build-arg TORCH=cu126 -t planner-service:cuda .   # CUDA torch (run with --gpus, PLANNER_DEVICE=cuda)
ARG PYTHON=3.11
FROM python:${PYTHON}-slim

# The PyTorch wheel index to take torch from: cpu, or a CUDA build such as cu126 (its runtime libraries come
# with the wheel; the driver comes from the host).
ARG TORCH=cpu
ARG TORCH_VERSION=2.13.0
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1 PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1

RUN pip install "torch==${TORCH_VERSION}" --index-url "https://download.pytorch.org/whl/${TORCH}"

WORKDIR /app
COPY pyproject.toml README.md ./
COPY planner_service ./planner_service
RUN pip install . && useradd --system --uid 10001 --no-create-home planner && mkdir /checkpoint

# The action steps' float32 kernels for AVX2 CPUs (planner_service/kernels), built here with a
# compiler that is then removed; on other CPUs, or in the CUDA image, they are simply not used.
ENV PLANNER_KERNEL_DIR=/opt/planner-kernels
RUN if [ "${TORCH}" = "cpu" ]; then \
      apt-get update && apt-get install -y --no-install-recommends gcc libc6-dev libgomp1 \
      && python -m planner_service.kernels \
      && apt-get purge -y --auto-remove gcc libc6-dev && rm -rf /var/lib/apt/lists/*; fi

USER planner
VOLUME ["/checkpoint"]
ENV PLANNER_CHECKPOINT=/checkpoint PLANNER_HOST=0.0.0.0 PLANNER_PORT=8000 PLANNER_HEALTH_PORT=8002 PLANNER_DEVICE=cpu
# 8000: the API; 8002: the health listener (/v2/health/*, /metrics), which a flood of the API port cannot reach.
EXPOSE 8000 8002

# Liveness only: a large checkpoint loads for a while, and readiness (/v2/health/ready) is the load balancer's.
HEALTHCHECK --interval=10s --timeout=3s --start-period=30s --retries=3 CMD \
    python -c "import os, urllib.request; urllib.request.urlopen('http://127.0.0.1:%s/v2/health/live' % os.environ['PLANNER_HEALTH_PORT'], timeout=2)"

ENTRYPOINT ["planner-service", "serve"]
