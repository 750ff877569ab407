# Prometheus for deploy/compose.yaml (profile monitoring): scrapes the controller service's /metrics and
# evaluates the alert rules of deploy/prometheus/alerts.yml (docs/observability.md). Paths are relative to
# this file: compose mounts it at /etc/prometheus/prometheus.yml and deploy/prometheus/ at
# /etc/prometheus/prometheus/, so `promtool check config deploy/prometheus.yml` checks the same files here.
global:
  scrape_interval: 10s
  evaluation_interval: 10s
rule_files:
  - prometheus/alerts.yml
scrape_configs:
  - job_name: oilpipe-controller
    metrics_path: /metrics
    static_configs:
      - targets: ["controller:9108"]
