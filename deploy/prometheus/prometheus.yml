# Prometheus scrape configuration for apc-gateway (docs/metrics.md).
# The gateway serves /metrics only on loopback (apc-gateway run --metrics 127.0.0.1:9108):
# run Prometheus (or its agent / node-level scraper) on the gateway's host, one port per
# gateway process (one per loop under systemd: 9108, 9109, ...).
global:
  scrape_interval: 15s
  evaluation_interval: 15s

scrape_configs:
  - job_name: apc-gateway
    metrics_path: /metrics
    static_configs:
      - targets: ["127.0.0.1:9108"]
        labels:
          host: gateway-1

rule_files: []
# Example alerts (put in a rules file):
#   - alert: ApcLoopDown
#     expr: apc_loop_up == 0
#     for: 1m
#   - alert: ApcOverruns
#     expr: rate(apc_overruns_total[5m]) > 0
#   - alert: ApcTelemetryDrops
#     expr: rate(apc_telemetry_dropped_total[5m]) > 0
