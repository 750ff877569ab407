global:
  scrape_interval: 10s
scrape_configs:
  - job_name: oilpipe-controller
    metrics_path: /metrics
    static_configs:
      - targets: ["controller:9100"]
