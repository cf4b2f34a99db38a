# A Debian bookworm root that boots systemd, with apc-gateway installed the README's way
# (a venv in /opt/apc-gateway, `pip install` of the checkout) and both units enabled:
# the image deploy/systemd/smoke.py starts with /sbin/init to exercise the units under a
# real systemd (READY, STATUS, the watchdog, stop and restart, the journal).
#
# Built by deploy/systemd/smoke.py from the repository root (podman only):
#   podman build --format docker --isolation chroot -f deploy/systemd/smoke.Containerfile \
#       --ignorefile deploy/systemd/smoke.Containerfile.dockerignore \
#       --build-arg SYSTEMD_IMAGE=localhost/bookworm-systemd:base -t localhost/apc-gateway-systemd:smoke .
# SYSTEMD_IMAGE: deploy/container/make-base.sh --systemd. A test image, not a product.

ARG SYSTEMD_IMAGE=localhost/bookworm-systemd:base
FROM ${SYSTEMD_IMAGE}
ENV PIP_DISABLE_PIP_VERSION_CHECK=1
WORKDIR /src
COPY pyproject.toml ./
RUN --mount=type=secret,id=pip_cert,target=/run/secrets/pip_cert \
    if [ -s /run/secrets/pip_cert ]; then export PIP_CERT=/run/secrets/pip_cert; fi \
 && python3 -m venv /opt/apc-gateway \
 && python3 -c "import tomllib; print(*tomllib.load(open('pyproject.toml', 'rb'))['project']['dependencies'], sep='\n')" > requirements.txt \
 && /opt/apc-gateway/bin/pip install --no-cache-dir --requirement requirements.txt
COPY README.md ./
COPY apc_gateway/ apc_gateway/
COPY plant_emulators/ plant_emulators/
RUN --mount=type=secret,id=pip_cert,target=/run/secrets/pip_cert \
    if [ -s /run/secrets/pip_cert ]; then export PIP_CERT=/run/secrets/pip_cert; fi \
 && /opt/apc-gateway/bin/pip install --no-cache-dir --no-deps . \
 && rm -rf /src
WORKDIR /
COPY deploy/systemd/apc-gateway@.service deploy/systemd/apc-plant-emulator@.service /etc/systemd/system/
COPY configs/quadtank-modbus.toml /etc/apc-gateway/quadtank.toml
# Enabled as on a host; a container has no consoles to spawn gettys on.
RUN systemctl enable apc-plant-emulator@quadtank.service apc-gateway@quadtank.service \
 && systemctl mask getty@tty1.service console-getty.service systemd-logind.service \
 && /opt/apc-gateway/bin/apc-gateway check /etc/apc-gateway/quadtank.toml
STOPSIGNAL SIGRTMIN+3
CMD ["/sbin/init"]
