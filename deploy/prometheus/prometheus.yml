# Prometheus for deploy/compose.yaml: scrapes diffclone_server's metrics port
# (http://server:9090/metrics, the server's --metrics_port; docs/api.md, "Metrics").
global:
  scrape_interval: 5s
  evaluation_interval: 15s
scrape_configs:
  - job_name: diffclone
    metrics_path: /metrics
    static_configs:
      - targets: ["server:9090"]
