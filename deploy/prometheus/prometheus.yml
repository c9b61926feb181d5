# Scrapes every vla-serve replica's /metrics (the HTTP port).
global:
  scrape_interval: 5s
  evaluation_interval: 5s

scrape_configs:
  - job_name: vla-serve
    metrics_path: /metrics
    static_configs:
      # One entry per replica; on Kubernetes use deploy/k8s/podmonitor.yaml instead.
      - targets:
          - localhost:8000
