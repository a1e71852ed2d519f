#!/usr/bin/env bash
# Builds the service image without a container registry or daemon: a Debian bookworm base made by mmdebstrap,
# then the repository's Dockerfile with buildah under chroot isolation (no runc, no extra capabilities).
# pip inside the build sees the same wheel sources as pip on this host: local find-links folders and file://
# indexes from pip's configuration are mounted read-only at the same paths and passed as build arguments.
#
#   deploy/image/build.sh [TAG]      (default corrmamba:0.1.0; needs root, buildah, podman, mmdebstrap)
#
# Environment: DEBIAN_SUITE (bookworm), DEBIAN_MIRROR (mmdebstrap's default when unset),
# BASE_IMAGE (skip mmdebstrap and build on this image instead), PYTHON (python3, only to read pip's config).
set -euo pipefail
cd "$(dirname "$0")/../.."
tag=${1:-corrmamba:0.1.0}
suite=${DEBIAN_SUITE:-bookworm}
py=${PYTHON:-python3}

base=${BASE_IMAGE:-localhost/corrmamba-base:$suite}
if [ -z "${BASE_IMAGE:-}" ] && ! buildah inspect --type image "$base" >/dev/null 2>&1; then
  tar=$(mktemp --suffix .tar)
  trap 'rm -f "$tar"' EXIT
  # What python:3.11-slim offers the Dockerfile: CPython 3.11 with venv, CA certificates, useradd, apt.
  # shellcheck disable=SC2086
  mmdebstrap --quiet --variant=minbase --include=python3,python3-venv,ca-certificates,passwd \
    "$suite" "$tar" ${DEBIAN_MIRROR:-}
  podman import --quiet "$tar" "$base" >/dev/null
  echo "base image $base: $(podman image inspect --format '{{.Size}}' "$base") bytes" >&2
fi

# pip's own precedence: environment variable first, then configuration files.
pip_setting() {
  local env_name=$1 key=$2
  if [ -n "${!env_name:-}" ]; then echo "${!env_name}"; else "$py" -m pip config get "global.$key" 2>/dev/null || true; fi
}
volumes=()
mount_local() {  # mount each local folder among pip locations read-only at the same path
  local loc path
  for loc in "$@"; do
    path=${loc#file://}
    [ "$path" = "$loc" ] && [ "${loc#/}" = "$loc" ] && continue  # a remote URL: reached over the network
    while [ -n "$path" ] && [ ! -d "$path" ]; do path=$(dirname "$path"); done
    # A file:// index links its files relative to itself (../../files): mount the folder above simple/.
    [ "$(basename "$path")" = simple ] && path=$(dirname "$path")
    [ -d "$path" ] && volumes+=(-v "$path:$path:ro")
  done
}
find_links=$(pip_setting PIP_FIND_LINKS find-links)
extra_index=$(pip_setting PIP_EXTRA_INDEX_URL extra-index-url)
index=$(pip_setting PIP_INDEX_URL index-url)
# shellcheck disable=SC2086
mount_local $find_links $extra_index $index
build_args=(--build-arg "PYTHON_IMAGE=$base")
# A CA bundle pip is told to trust (e.g. a TLS-inspecting proxy's) must be trusted inside the build too.
cert=$(pip_setting PIP_CERT cert)
if [ -n "$cert" ] && [ -f "$cert" ]; then
  volumes+=(-v "$cert:/run/pip-ca.crt:ro")
  build_args+=(--build-arg "PIP_CERT=/run/pip-ca.crt")
fi
[ -n "$find_links" ] && build_args+=(--build-arg "PIP_FIND_LINKS=$find_links")
[ -n "$extra_index" ] && build_args+=(--build-arg "PIP_EXTRA_INDEX_URL=$extra_index")
# The CPU torch wheel: from the host's sources when they have it (pip picks +cpu over PyPI's CUDA build by
# its local version label), else from the default CPU index in the Dockerfile.
if [ -n "${TORCH_INDEX_URL:-}" ]; then
  build_args+=(--build-arg "TORCH_INDEX_URL=$TORCH_INDEX_URL")
elif [ -n "$find_links" ]; then
  build_args+=(--build-arg "TORCH_INDEX_URL=${index:-https://pypi.org/simple}")
fi

# --format docker keeps HEALTHCHECK (the OCI image format has no field for it); --layers caches each step.
buildah bud --isolation chroot --format docker --layers --quiet "${build_args[@]}" "${volumes[@]}" \
  -f Dockerfile -t "$tag" . >/dev/null
size=$(podman image inspect --format '{{.Size}}' "$tag")
echo "built $tag: $size bytes ($((size / 1024 / 1024)) MiB)"
