#!/usr/bin/env bash
# Build the apc-gateway image (deploy/container/Containerfile) with podman or docker,
# with or without a container registry.
#
#   deploy/container/build.sh [--engine podman|docker] [--tag IMAGE] [--no-pull] [--rebuild-base]
#
# The base is PYTHON_IMAGE (default python:3.11-slim-bookworm) when the engine has it or
# can pull it within PULL_TIMEOUT seconds (default 30). Otherwise (no registry) it is
# localhost/py311-bookworm:base, made once by deploy/container/make-base.sh from the
# Debian mirror with debootstrap (root needed). podman builds in the docker image format,
# so the HEALTHCHECK survives (the OCI format drops it), and with BUILD_ISOLATION
# (default chroot: no OCI runtime needed to build). The build needs the package index
# (PyPI) for the binary wheels of the dependencies; PIP_CERT, when set, is the CA bundle
# pip trusts (a TLS-inspecting proxy) and goes in as a build secret, never into a layer.
# At the end the image must have its HEALTHCHECK; its size is printed.
#
# Environment: ENGINE, IMAGE (default localhost/apc-gateway:0.1.0), PYTHON_IMAGE,
# PULL_TIMEOUT, BUILD_ISOLATION (podman), PIP_CERT, DEBIAN_MIRROR and CACHE_DIR
# (make-base.sh).
set -euo pipefail

die() {
  echo "build.sh: $*" >&2
  exit 1
}
say() { echo "build.sh: $*" >&2; }

here=$(cd "$(dirname "$0")" && pwd)
root=$(cd "$here/../.." && pwd)
engine=${ENGINE:-}
image=${IMAGE:-localhost/apc-gateway:0.1.0}
base=${PYTHON_IMAGE:-python:3.11-slim-bookworm}
fallback=localhost/py311-bookworm:base
pull=1
rebuild_base=0
while [ $# -gt 0 ]; do
  case "$1" in
    --engine | --tag)
      [ $# -ge 2 ] || die "$1 needs a value"
      if [ "$1" = --engine ]; then engine=$2; else image=$2; fi
      shift
      ;;
    --no-pull) pull=0 ;;
    --rebuild-base) rebuild_base=1 ;;
    -h | --help)
      sed -n '2,19p' "$0" | sed 's/^# \{0,1\}//'
      exit 0
      ;;
    *) die "unknown argument $1 (see --help)" ;;
  esac
  shift
done

# shellcheck source=engine.sh
. "$(dirname "$0")/engine.sh"
pick_engine
[ -f "$root/pyproject.toml" ] && [ -d "$root/apc_gateway" ] ||
  die "$root is not an apc-gateway checkout (no pyproject.toml / apc_gateway/)"

have_image() {
  if [ "$engine" = podman ]; then
    podman image exists "$1"
  else
    docker image inspect "$1" >/dev/null 2>&1
  fi
}

# podman resolves a short name only through registries.conf; name Docker Hub explicitly.
if [ "$engine" = podman ]; then
  first=${base%%/*}
  if [ "$first" = "$base" ]; then
    base=docker.io/library/$base
  elif [ "$first" = "${first#*[.:]}" ] && [ "$first" != localhost ]; then
    base=docker.io/$base
  fi
fi

if [ "$rebuild_base" -eq 1 ]; then
  base=$fallback
elif have_image "$base"; then
  say "base $base (present)"
elif [ "$pull" -eq 1 ] && timeout "${PULL_TIMEOUT:-30}" "$engine" pull -q "$base" >/dev/null 2>&1; then
  say "base $base (pulled)"
else
  say "cannot pull $base (no registry?): using $fallback, a Debian bookworm base"
  base=$fallback
fi
if [ "$base" = "$fallback" ] && { [ "$rebuild_base" -eq 1 ] || ! have_image "$fallback"; }; then
  ENGINE=$engine "$here/make-base.sh" "$fallback"
fi

args=(build --build-arg "PYTHON_IMAGE=$base" -f deploy/container/Containerfile -t "$image")
# The CA bundle pip trusts here (a TLS-inspecting proxy's CA), as a build secret.
if [ -n "${PIP_CERT:-}" ]; then
  [ -r "$PIP_CERT" ] || die "PIP_CERT=$PIP_CERT is not a readable file"
  args+=(--secret "id=pip_cert,src=$PIP_CERT")
fi
if [ "$engine" = podman ]; then
  args+=(--format docker --isolation "${BUILD_ISOLATION:-chroot}"
    --ignorefile deploy/container/Containerfile.dockerignore)
fi
say "$engine ${args[*]} ."
start=$(date +%s)
(cd "$root" && "$engine" "${args[@]}" .) || die "the image build failed (output above)"

health=$("$engine" image inspect --format '{{json .Config.Healthcheck}}' "$image")
case "$health" in
  *apc-gateway*health*) ;;
  *) die "$image has no HEALTHCHECK (got: $health)" ;;
esac
size=$("$engine" image inspect --format '{{.Size}}' "$image")
say "built $image from $base in $(($(date +%s) - start)) s: $((size / 1000000)) MB, HEALTHCHECK kept"
