# Sourced by build.sh and make-base.sh: pick_engine sets $engine (podman or docker) from
# --engine/ENGINE, else the first of podman and docker on PATH; calls die() on failure.
# shellcheck shell=bash

pick_engine() {
  if [ -z "$engine" ]; then
    if command -v podman >/dev/null 2>&1; then
      engine=podman
    elif command -v docker >/dev/null 2>&1; then
      engine=docker
    else
      die "no container engine found: apt-get install podman (or docker.io)"
    fi
  fi
  case "$engine" in
    podman | docker) ;;
    *) die "--engine must be podman or docker, got '$engine'" ;;
  esac
  if ! command -v "$engine" >/dev/null 2>&1; then
    [ "$engine" = docker ] && die "docker not found: apt-get install docker.io (or use podman)"
    die "$engine not found: apt-get install $engine"
  fi
}
