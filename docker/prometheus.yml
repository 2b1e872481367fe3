# Prometheus scraping the planning service (docker/compose.yaml).
global:
  scrape_interval: 5s
  evaluation_interval: 15s

scrape_configs:
  - job_name: drama-planner
    metrics_path: /metrics
    static_configs:
      - targets: ["planner:8080"]
