# Prometheus scrape configuration for the RaC console (GET /metrics on the API port).
# The bearer token is RAC_METRICS_TOKEN of the server (it can only scrape); keep it in a file
# readable by Prometheus alone, e.g. /etc/prometheus/rac-metrics-token.
global:
  scrape_interval: 15s
  evaluation_interval: 15s

scrape_configs:
  - job_name: rac-console
    metrics_path: /metrics
    authorization:
      type: Bearer
      credentials_file: /etc/prometheus/rac-metrics-token
    static_configs:
      - targets: ["127.0.0.1:8000"]  # one entry per `rac serve` (each runs its stations)
