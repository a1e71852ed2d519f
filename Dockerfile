# CorrMamba CPU service image, in two stages. `build` installs the locked dependencies into a virtual
# environment and compiles the selective-scan kernel with g++; the runtime stage gets that environment and
# the compiled kernel, and no compiler. The kernel imports directly from CORRMAMBA_EXT_DIR, so the image
# runs on a read-only root filesystem.
#
#   docker build -t corrmamba:0.1.0 .
#   docker run --rm -p 8000:8000 --cpus 2 corrmamba:0.1.0            # extra args go to `corrmamba serve`
#   deploy/image/build.sh                     # no registry: Debian base from mmdebstrap, buildah, local wheels
#
# PYTHON_IMAGE: any Debian-based image with CPython 3.11 and its venv module. Pin it by digest for
# reproducible builds: --build-arg PYTHON_IMAGE=python:3.11-slim-bookworm@sha256:<digest> (docs/deploy.md).
ARG PYTHON_IMAGE=python:3.11-slim-bookworm

FROM ${PYTHON_IMAGE} AS build
# Where the CPU torch wheel comes from (a PEP 503 index); any other source of torch pulls a CUDA build.
ARG TORCH_INDEX_URL=https://download.pytorch.org/whl/cpu
# Unset by default; deploy/image/build.sh passes the host's wheel sources here (mounted read-only).
ARG PIP_FIND_LINKS
ARG PIP_EXTRA_INDEX_URL
ARG PIP_CERT
ENV PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    VIRTUAL_ENV=/opt/venv \
    PATH=/opt/venv/bin:${PATH} \
    CORRMAMBA_EXT_DIR=/opt/corrmamba/ext

# g++ for the kernel; Python's headers too where the base lacks them (Debian's python3 ships none).
# hadolint ignore=DL3008
RUN apt-get update \
    && apt-get install -y --no-install-recommends g++ \
    && { python3 -c 'import os, sys, sysconfig; sys.exit(not os.path.exists(sysconfig.get_paths()["include"] + "/Python.h"))' \
         || apt-get install -y --no-install-recommends python3-dev; } \
    && rm -rf /var/lib/apt/lists/* \
    && python3 -m venv /opt/venv

# Dependencies before any source, so a .py change reuses these layers. torch alone first: by far the largest
# layer, and fetched from the CPU index only (--no-deps: its dependencies are pinned in the lock file).
COPY deploy/image/requirements.lock /tmp/requirements.lock
RUN pip install --no-deps --index-url "${TORCH_INDEX_URL}" "$(grep -E '^torch==' /tmp/requirements.lock)"
RUN pip install -r /tmp/requirements.lock && pip check

WORKDIR /src
COPY pyproject.toml README.md ./
COPY model ./model
COPY service ./service
# A failed kernel build fails the image: otherwise the image would serve the ~100x slower reference scan.
# Only the .so is kept; the runtime imports it directly (build name = hash of sources, flags and torch).
# -P: import the installed package, not ./model.
RUN pip install --no-deps . \
    && python -P -m model.native --build \
    && python -P -c 'import sys, model.scan as s; sys.exit(s.scan_implementation() != "cpu_kernel")' \
    && find "${CORRMAMBA_EXT_DIR}" -type f ! -name '*.so' -delete

FROM ${PYTHON_IMAGE}
# Must match the runtime user of deploy/k8s/deployment.yaml (runAsUser), which can only check numeric ids.
ARG APP_UID=10001
ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    VIRTUAL_ENV=/opt/venv \
    PATH=/opt/venv/bin:${PATH} \
    CORRMAMBA_EXT_DIR=/opt/corrmamba/ext \
    CORRMAMBA_HOST=0.0.0.0 \
    CORRMAMBA_PORT=8000 \
    HOME=/tmp \
    MPLCONFIGDIR=/tmp/matplotlib

RUN useradd --uid "${APP_UID}" --user-group --no-create-home --home-dir /tmp --shell /usr/sbin/nologin corrmamba
COPY --from=build /opt/venv /opt/venv
COPY --from=build /opt/corrmamba/ext /opt/corrmamba/ext
# No compiler in this stage: prove the prebuilt kernel imports as it is, or fail the build.
RUN python -c 'import shutil, sys, model.scan as s; sys.exit(s.scan_implementation() != "cpu_kernel" or any(map(shutil.which, ("g++", "gcc", "c++", "cc"))))'

USER ${APP_UID}:${APP_UID}
WORKDIR /tmp
EXPOSE 8000
# Host and port come from CORRMAMBA_HOST/CORRMAMBA_PORT so the health check always probes the served port.
HEALTHCHECK --interval=15s --timeout=3s --start-period=120s --retries=3 \
    CMD ["python", "-c", "import os, urllib.request; urllib.request.urlopen('http://127.0.0.1:%s/healthz' % os.environ['CORRMAMBA_PORT'], timeout=2)"]
ENTRYPOINT ["corrmamba", "serve"]
