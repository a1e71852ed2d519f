# syntax=docker/dockerfile:1
# CorrMamba CPU service image. Installs exactly like the Makefile: the CPU torch wheel first (any other torch
# spec pulls a multi-GB CUDA build), then the package, then the selective-scan C++ extension, built here once
# so no pod ever compiles at start-up.
#
#   docker build -t corrmamba:0.1.0 .
#   docker build --build-arg TORCH_INDEX_URL=http://mirror.internal/whl/cpu -t corrmamba:0.1.0 .
#   docker run --rm -p 8000:8000 --cpus 2 corrmamba:0.1.0            # extra args go to `corrmamba serve`
ARG PYTHON_IMAGE=python:3.11-slim
FROM ${PYTHON_IMAGE}

# Where the torch wheel comes from: a PEP 503 index serving the CPU build. Default: the PyTorch CPU index;
# override for a mirror when that is unreachable.
ARG TORCH_INDEX_URL=https://download.pytorch.org/whl/cpu
ARG TORCH_VERSION=2.13.0
# Must match the runtime user of deploy/k8s/deployment.yaml (runAsUser), which can only check numeric ids.
ARG APP_UID=10001

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    CORRMAMBA_EXT_DIR=/opt/corrmamba/ext \
    CORRMAMBA_HOST=0.0.0.0 \
    CORRMAMBA_PORT=8000

# g++ stays in the image: torch's JIT extension loader re-checks (and would rebuild) the cached kernel if its
# sources or flags ever differed from the build below; without a compiler the service would fall
# back (with a warning) to the slow reference scan.
# hadolint ignore=DL3008
RUN apt-get update \
    && apt-get install -y --no-install-recommends g++ \
    && rm -rf /var/lib/apt/lists/*

# Own layer: the torch wheel is by far the largest download and changes least often.
RUN pip install --index-url "${TORCH_INDEX_URL}" "torch==${TORCH_VERSION}"

WORKDIR /app
COPY pyproject.toml README.md ./
COPY model ./model
COPY service ./service
RUN useradd --uid "${APP_UID}" --user-group --no-create-home --home-dir /tmp --shell /usr/sbin/nologin corrmamba
# Editable, as the Makefile does: the kernel is built from /app/model/csrc and loaded from the same path at
# run time. torch is already satisfied (2.13.0+cpu matches ==2.13.0), so pip takes the rest from PyPI.
# The app user owns the kernel cache: torch's loader takes a lock file in it even when nothing is rebuilt
# (on a read-only filesystem it fails and the service falls back to the ~100x slower reference scan; the
# Kubernetes Deployment therefore copies this folder into an emptyDir, see deploy/k8s/deployment.yaml).
RUN pip install -e . \
    && python -m model.scan --build \
    && chown -R "${APP_UID}:${APP_UID}" "${CORRMAMBA_EXT_DIR}"

USER ${APP_UID}:${APP_UID}

EXPOSE 8000
# Host and port come from CORRMAMBA_HOST/CORRMAMBA_PORT so the health check always probes the served port.
HEALTHCHECK --interval=15s --timeout=3s --start-period=120s --retries=3 \
    CMD ["python", "-c", "import os, urllib.request; urllib.request.urlopen('http://127.0.0.1:%s/healthz' % os.environ['CORRMAMBA_PORT'], timeout=2)"]
ENTRYPOINT ["corrmamba", "serve"]
