#!/usr/bin/env bash
# apc-hmi.service under a real systemd: the image of deploy/systemd/smoke.py
# (localhost/apc-gateway-systemd:smoke, built by it) plus this checkout, the hmi extra,
# the unit and a users file; booted with /sbin/init (podman, runc, root), it checks that
# the unit is active, serves /login, accepts a login (the users file as a credential,
# argon2 under the unit's seccomp filter and MemoryDenyWriteExecute), writes hmi.sqlite
# into its StateDirectory as its dynamic user and stops with status 0.
#   deploy/systemd/hmi-smoke.sh            (about a minute after smoke.py's first build)
# Behind a TLS-inspecting proxy PIP_CERT names the CA bundle (a build secret). Removes its
# container and image on the way out.
set -euo pipefail
cd "$(dirname "$0")/../.."
base=${APC_SMOKE_IMAGE:-localhost/apc-gateway-systemd:smoke}
tag=localhost/apc-hmi-smoke:$$
name=apc-hmi-smoke-$$
ctx=$(mktemp -d)
cleanup() {
  podman rm -f -t 5 "$name" >/dev/null 2>&1 || true
  podman rmi "$tag" >/dev/null 2>&1 || true
  rm -rf "$ctx"
}
trap cleanup EXIT
free_port() { python3 -c 'import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])'; }
port=$(free_port)
zport=$(free_port)
podman image exists "$base" || { echo "hmi-smoke: no $base (run deploy/systemd/smoke.py once)" >&2; exit 2; }
cp -r pyproject.toml README.md apc_gateway plant_emulators deploy/systemd/apc-hmi.service "$ctx/"
find "$ctx" -name __pycache__ -prune -exec rm -rf {} +
cat > "$ctx/Containerfile" <<EOC
FROM $base
WORKDIR /src
COPY pyproject.toml README.md ./
COPY apc_gateway/ apc_gateway/
COPY plant_emulators/ plant_emulators/
RUN --mount=type=secret,id=pip_cert,target=/run/secrets/pip_cert \\
    if [ -s /run/secrets/pip_cert ]; then export PIP_CERT=/run/secrets/pip_cert; fi \\
 && /opt/apc-gateway/bin/pip install --no-cache-dir 'starlette>=1.0,<2' 'uvicorn>=0.30,<1' 'argon2-cffi>=23.1,<26' \\
 && /opt/apc-gateway/bin/pip install --no-cache-dir --no-deps --force-reinstall . && rm -rf /src
WORKDIR /
COPY apc-hmi.service /etc/systemd/system/
RUN printf 'operator-pass\\n' | /opt/apc-gateway/bin/apc-gateway hmi-user add ann --role operator --users /etc/apc-gateway/hmi-users.json \\
 && systemctl enable apc-hmi.service \\
 && systemctl disable apc-plant-emulator@quadtank.service apc-gateway@quadtank.service \\
 && printf 'HMI_LISTEN=127.0.0.1:$port\\nHMI_ARGS=--connect tcp/127.0.0.1:$zport\\n' > /etc/apc-gateway/hmi.env
STOPSIGNAL SIGRTMIN+3
CMD ["/sbin/init"]
EOC
secret=()
[ -n "${PIP_CERT:-}" ] && secret=(--secret "id=pip_cert,src=$PIP_CERT")
podman build -q --format docker --isolation chroot "${secret[@]}" -t "$tag" "$ctx" >/dev/null 2>&1 || { echo "hmi-smoke: image build failed" >&2; exit 1; }
podman --runtime runc run -d --name "$name" --systemd=always --network=host \
  --ulimit nofile=1024:1024 --ulimit nproc=4096:4096 "$tag" /sbin/init >/dev/null
for _ in $(seq 60); do
  curl -sf -o /dev/null "http://127.0.0.1:$port/login" && break
  sleep 1
done
fail() { echo "hmi-smoke: FAIL: $*" >&2; podman exec "$name" journalctl -u apc-hmi --no-pager | tail -20 >&2; exit 1; }
[ "$(podman exec "$name" systemctl is-active apc-hmi.service)" = active ] || fail "apc-hmi not active"
PYTHONPATH=tests/hmi python3 -c "
from hmi_procs import Http
h = Http($port); h.login('ann', 'operator-pass')
assert h.json('/api/session')['role'] == 'operator'
" || fail "login"
podman exec "$name" test -s /var/lib/private/apc-hmi/hmi.sqlite || fail "no hmi.sqlite in the state directory"
owner=$(podman exec "$name" stat -c %u /var/lib/private/apc-hmi/hmi.sqlite)
[ "$owner" != 0 ] || fail "hmi.sqlite owned by root"
podman exec "$name" systemctl stop apc-hmi.service
status=$(podman exec "$name" systemctl show apc-hmi -p ExecMainStatus --value)
[ "$status" = 0 ] || fail "stop: exit status $status"
echo "hmi-smoke: ok: active, /login 200, login as operator, hmi.sqlite owned by UID $owner (dynamic), stop status 0"
