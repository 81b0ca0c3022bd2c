# Prometheus scrape configuration for the pmg service (used by
# deploy/docker-compose.yml; for Kubernetes see deploy/k8s/podmonitor.yaml).
# Check with: promtool check config deploy/prometheus/prometheus.yml
global:
  scrape_interval: 15s
  evaluation_interval: 15s
  external_labels:
    service: pmg

rule_files:
  - alerts.yml

scrape_configs:
  - job_name: pmg
    metrics_path: /metrics
    scheme: http
    # Generation requests take seconds; a scrape must not wait on them (the
    # /metrics handler never does), so a short timeout is fine.
    scrape_timeout: 5s
    static_configs:
      - targets: ["pmg:8080"]
        labels:
          deployment: compose

  - job_name: prometheus
    static_configs:
      - targets: ["localhost:9090"]
