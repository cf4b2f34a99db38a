# The quadruple-tank emulator (a Modbus TCP "PLC") and the gateway controlling it.
#
#   docker compose -f deploy/container/compose.yaml up --build -d
#   podman compose -f deploy/container/compose.yaml up --build -d     (or podman-compose)
#
# The gateway reads deploy/container/quadtank.toml (plant host = the service name `plant`).
# From the host: telemetry with `apc-gateway tail --connect tcp/127.0.0.1:7447`; faults
# through the emulator's control socket, e.g.
#   printf '{"fault": "silence:30"}\n' | nc -q1 127.0.0.1 5021
# (the gateway container turns unhealthy 15-30 s later). See docs/deploy.md.
name: apc-gateway-demo

x-image: &image
  image: localhost/apc-gateway:0.1.0
  build:
    context: ../..
    dockerfile: deploy/container/Containerfile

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
    healthcheck:
      test:
        - CMD
        - python
        - -c
        - import socket; socket.create_connection(("127.0.0.1", 5020), timeout=2).close()
      interval: 5s
      timeout: 3s
      retries: 5
      start_period: 10s
    ports:
      - "127.0.0.1:5021:5021"  # control socket (no authentication: host loopback only)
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
    depends_on:
      plant:
        condition: service_healthy
    ports:
      - "127.0.0.1:7447:7447"  # Zenoh telemetry
    read_only: true
    tmpfs:
      - /tmp
    cap_drop: [ALL]
    security_opt: ["no-new-privileges:true"]
    stop_grace_period: 20s
    restart: unless-stopped

volumes:
  gateway-state: {}
