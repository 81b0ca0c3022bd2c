# Optional, for clusters running the Prometheus Operator (monitoring.coreos.com
# CRDs): scrapes /metrics on every pmg pod's "http" port. Load the alert rules
# of deploy/prometheus/alerts.yml as a PrometheusRule or a rule file; they
# select job="pmg", which jobLabel below provides.
apiVersion: monitoring.coreos.com/v1
kind: PodMonitor
metadata:
  name: pmg
  labels:
    app.kubernetes.io/name: pmg
spec:
  jobLabel: app.kubernetes.io/name
  selector:
    matchLabels:
      app.kubernetes.io/name: pmg
  podMetricsEndpoints:
    - port: http
      path: /metrics
      interval: 15s
      scrapeTimeout: 5s
