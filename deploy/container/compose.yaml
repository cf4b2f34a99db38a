# The quadruple-tank emulator (a Modbus TCP "PLC") and the gateway controlling it.
#
#   deploy/container/build.sh                                   # the image, HEALTHCHECK kept
#   podman-compose -p apc-gateway-demo -f deploy/container/compose.yaml up -d --no-build
#   docker compose -f deploy/container/compose.yaml up -d       (Docker's compose plugin)
#
# Build the image with build.sh first and start without --build: podman-compose builds in
# podman's default OCI format, which drops the image's HEALTHCHECK (the gateway's health
# check is therefore declared here as well, where every compose keeps it).
#
# The gateway reads deploy/container/quadtank.toml (plant host = the service name `plant`).
# From the host: telemetry with `apc-gateway tail --connect tcp/127.0.0.1:7447`; faults
# through the emulator's control socket, e.g.
#   printf '{"fault": "silence:30"}\n' | nc -q1 127.0.0.1 5021
# (the gateway turns unhealthy 15-30 s later). Host ports: APC_CONTROL_PORT (default
# 5021) and APC_ZENOH_PORT (default 7447), both on the host's loopback. See docs/deploy.md.
name: apc-gateway-demo

x-image: &image
  image: ${APC_IMAGE:-localhost/apc-gateway:0.1.0}
  build:
    context: ../..
    dockerfile: deploy/container/Containerfile
    args:
      PYTHON_IMAGE: ${PYTHON_IMAGE:-python:3.11-slim-bookworm}

services:
  plant:
    <<: *image
    entrypoint: ["plant-emulator"]
    command:
      - quadtank
      - --modbus
      - 0.0.0.0:5020
      - --control
      - 0.0.0.0:5021
      - --noise
      - "0.002"
    # The image's health check is the gateway's; the emulator is healthy when it listens.
    # (String form = CMD-SHELL: podman-compose 1.0 mangles the CMD list form.)
    healthcheck:
      test: python -c 'import socket; socket.create_connection(("127.0.0.1", 5020), timeout=2).close()'
      interval: 5s
      timeout: 3s
      retries: 5
      start_period: 10s
    ports:
      - "127.0.0.1:${APC_CONTROL_PORT:-5021}:5021"  # control socket (no authentication)
    read_only: true
    cap_drop: [ALL]
    security_opt: ["no-new-privileges:true"]
    restart: unless-stopped

  gateway:
    <<: *image
    # The image's CMD: run --health-file /tmp/apc-gateway.health
    #   --state-dir /var/lib/apc-gateway /etc/apc-gateway/loop.toml
    volumes:
      - ./quadtank.toml:/etc/apc-gateway/loop.toml:ro
      - gateway-state:/var/lib/apc-gateway
    # podman-compose 1.0 starts in this order but does not wait for `plant` to be healthy;
    # the gateway retries the connection (reconnect backoff) until the plant answers.
    depends_on:
      plant:
        condition: service_healthy
    # The image's HEALTHCHECK, declared again for compose (kept whatever the image format).
    healthcheck:
      test: apc-gateway health --file /tmp/apc-gateway.health --max-age 10
      interval: 5s
      timeout: 3s
      retries: 3
      start_period: 60s
    ports:
      - "127.0.0.1:${APC_ZENOH_PORT:-7447}:7447"  # Zenoh telemetry
    read_only: true
    tmpfs:
      - /tmp
    cap_drop: [ALL]
    security_opt: ["no-new-privileges:true"]
    stop_grace_period: 20s
    restart: unless-stopped

  historian:
    <<: *image
    # Records the gateway's telemetry and events into the historian-data volume (SQLite,
    # WAL); `apc-gateway export` reads it (docs/historian.md); the `hmi` service draws its
    # trends from it.
    entrypoint: ["apc-gateway"]
    command:
      - historian
      - --db
      - /var/lib/apc-historian/historian.sqlite
      - --connect
      - tcp/gateway:7447
    volumes:
      - historian-data:/var/lib/apc-historian
    depends_on:
      gateway:
        condition: service_started
    healthcheck:
      test: python -c 'import sqlite3; sqlite3.connect("file:/var/lib/apc-historian/historian.sqlite?mode=ro", uri=True).execute("select 1 from streams")'
      interval: 30s
      timeout: 5s
      retries: 3
      start_period: 30s
    read_only: true
    tmpfs:
      - /tmp
    cap_drop: [ALL]
    security_opt: ["no-new-privileges:true"]
    stop_grace_period: 20s
    restart: unless-stopped

  hmi:
    <<: *image
    # The web HMI (docs/hmi.md), in the `hmi` profile because it needs two things from you
    # in deploy/container/hmi/ (the directory is mounted read-only):
    #   apc-gateway hmi-user add ann --role operator --users deploy/container/hmi/hmi-users.json
    #   openssl req -x509 -newkey ec -pkeyopt ec_paramgen_curve:P-256 -nodes -days 365 \
    #     -subj /CN=localhost -keyout deploy/container/hmi/tls.key -out deploy/container/hmi/tls.crt
    # (files readable by UID 10001). Inside its container the HMI listens on 0.0.0.0,
    # which it refuses without TLS; the host sees it on its loopback only:
    #   podman-compose -p apc-gateway-demo -f deploy/container/compose.yaml --profile hmi up -d
    #   https://127.0.0.1:8443/   (APC_HMI_PORT)
    profiles: ["hmi"]
    entrypoint: ["apc-gateway"]
    command:
      - hmi
      - --users
      - /etc/apc-gateway/hmi/hmi-users.json
      - --listen
      - 0.0.0.0:8443
      - --cert
      - /etc/apc-gateway/hmi/tls.crt
      - --key
      - /etc/apc-gateway/hmi/tls.key
      - --connect
      - tcp/gateway:7447
      - --db
      - /var/lib/apc-historian/historian.sqlite
      - --state-dir
      - /var/lib/apc-hmi
    volumes:
      - ./hmi:/etc/apc-gateway/hmi:ro
      - historian-data:/var/lib/apc-historian
      - hmi-state:/var/lib/apc-hmi
    depends_on:
      historian:
        condition: service_started
    healthcheck:
      test: python -c 'import ssl, urllib.request as u; u.urlopen("https://127.0.0.1:8443/login", timeout=3, context=ssl._create_unverified_context())'
      interval: 30s
      timeout: 5s
      retries: 3
      start_period: 20s
    ports:
      - "127.0.0.1:${APC_HMI_PORT:-8443}:8443"
    read_only: true
    tmpfs:
      - /tmp
    cap_drop: [ALL]
    security_opt: ["no-new-privileges:true"]
    stop_grace_period: 20s
    restart: unless-stopped

volumes:
  gateway-state: {}
  historian-data: {}
  hmi-state: {}
