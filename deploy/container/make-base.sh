#!/usr/bin/env bash
# Make a Debian bookworm base image with Python 3.11 from the Debian mirror, without a
# container registry: debootstrap a root file system, import it into podman or docker.
#
#   deploy/container/make-base.sh [--systemd] [--engine podman|docker] [TAG]
#
#   TAG        default localhost/py311-bookworm:base (localhost/bookworm-systemd:base
#              with --systemd)
#   --systemd  add systemd, systemd-sysv and dbus: a root that boots /sbin/init in a
#              container (deploy/systemd/smoke.sh)
#
# The Python base holds python3 (3.11), python3-venv, python-is-python3 (`python`) and
# ca-certificates: what deploy/container/Containerfile needs of PYTHON_IMAGE. Needs root
# and debootstrap (apt-get install debootstrap). Environment: DEBIAN_MIRROR (default
# http://deb.debian.org/debian), CACHE_DIR (downloaded packages and the root trees,
# default /var/tmp/apc-gateway-build).
set -euo pipefail

die() {
  echo "make-base.sh: $*" >&2
  exit 1
}

engine=${ENGINE:-}
systemd=0
tag=
while [ $# -gt 0 ]; do
  case "$1" in
    --systemd) systemd=1 ;;
    --engine)
      [ $# -ge 2 ] || die "--engine needs a value (podman or docker)"
      engine=$2
      shift
      ;;
    -h | --help)
      sed -n '2,17p' "$0" | sed 's/^# \{0,1\}//'
      exit 0
      ;;
    -*) die "unknown option $1 (see --help)" ;;
    *)
      [ -z "$tag" ] || die "one TAG only (got '$tag' and '$1')"
      tag=$1
      ;;
  esac
  shift
done

# shellcheck source=engine.sh
. "$(dirname "$0")/engine.sh"
pick_engine
[ "$(id -u)" -eq 0 ] || die "debootstrap needs root: run as root (sudo $0 ...)"
command -v debootstrap >/dev/null 2>&1 || die "debootstrap not found: apt-get install debootstrap"

mirror=${DEBIAN_MIRROR:-http://deb.debian.org/debian}
cache=${CACHE_DIR:-/var/tmp/apc-gateway-build}
packages=python3,python3-venv,python-is-python3,ca-certificates
name=py311-bookworm
if [ "$systemd" -eq 1 ]; then
  packages=$packages,systemd,systemd-sysv,dbus
  name=bookworm-systemd
fi
tag=${tag:-localhost/$name:base}

mkdir -p "$cache/debs"
rootfs=$cache/$name.rootfs
rm -rf "$rootfs"
trap 'rm -rf "$rootfs"' EXIT
echo "make-base.sh: debootstrap bookworm ($packages) from $mirror into $rootfs" >&2
if ! debootstrap --variant=minbase --include="$packages" --cache-dir="$cache/debs" \
  bookworm "$rootfs" "$mirror" >"$cache/$name.debootstrap.log" 2>&1; then
  tail -n 20 "$cache/$name.debootstrap.log" >&2
  die "debootstrap failed (full log: $cache/$name.debootstrap.log); is $mirror reachable?"
fi

version=$(chroot "$rootfs" python --version 2>&1) || die "python does not run in the new root"
case "$version" in
  "Python 3.11."*) ;;
  *) die "the new root has $version, not Python 3.11" ;;
esac

# An image, not a host: no package caches, documentation, host name or machine id.
rm -rf "$rootfs"/var/cache/apt/archives/*.deb "$rootfs"/var/lib/apt/lists/* \
  "$rootfs"/usr/share/doc/* "$rootfs"/usr/share/man/* "$rootfs"/usr/share/info/* \
  "$rootfs"/var/log/*.log "$rootfs"/var/log/apt/*
: >"$rootfs/etc/hostname"
: >"$rootfs/etc/machine-id"
rm -f "$rootfs/var/lib/dbus/machine-id"

if [ "$systemd" -eq 1 ]; then
  changes=(--change 'CMD ["/sbin/init"]' --change 'STOPSIGNAL SIGRTMIN+3')
else
  changes=(--change 'CMD ["python3"]')
fi
changes+=(--change 'ENV LANG=C.UTF-8')
[ "$engine" = podman ] && changes+=(--quiet)
tar --numeric-owner -C "$rootfs" -c . | "$engine" import "${changes[@]}" - "$tag" >/dev/null
echo "make-base.sh: $tag ($version, $(du -sh --apparent-size "$rootfs" | cut -f1) unpacked)" >&2
