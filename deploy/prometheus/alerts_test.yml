# Unit tests of alerts.yml: promtool test rules deploy/prometheus/alerts_test.yml
# Series values use promtool's expanding notation: "a+bxN" is a, a+b, ... (N+1
# samples), one per `interval`.
rule_files:
  - alerts.yml

evaluation_interval: 1m

tests:
  # A healthy service: steady traffic, a few client mistakes, fast requests,
  # a queue that empties. No alert may fire.
  - interval: 1m
    input_series:
      - series: 'up{job="pmg", instance="pmg:8080"}'
        values: '1x40'
      - series: 'pmg_requests_total{job="pmg", instance="pmg:8080", protocol="http", outcome="ok"}'
        values: '0+60x40'
      - series: 'pmg_requests_total{job="pmg", instance="pmg:8080", protocol="http", outcome="invalid"}'
        values: '0+60x40'
      - series: 'pmg_requests_total{job="pmg", instance="pmg:8080", protocol="grpc", outcome="ok"}'
        values: '0+30x40'
      - series: 'pmg_cancelled_jobs_total{job="pmg", instance="pmg:8080"}'
        values: '0+0.5x40'
      - series: 'pmg_queue_depth{job="pmg", instance="pmg:8080"}'
        values: '0 2 0 5 0 1 0 0 3 0 0 2 0 0 0 4 0 0 1 0 0 0 2 0 0 0 0 3 0 0 0 0 0 1 0 0 0 0 0 0 0'
      - series: 'pmg_request_duration_seconds_bucket{job="pmg", instance="pmg:8080", protocol="http", le="1"}'
        values: '0+120x40'
      - series: 'pmg_request_duration_seconds_bucket{job="pmg", instance="pmg:8080", protocol="http", le="30"}'
        values: '0+120x40'
      - series: 'pmg_request_duration_seconds_bucket{job="pmg", instance="pmg:8080", protocol="http", le="+Inf"}'
        values: '0+120x40'
      - series: 'pmg_queue_duration_seconds_bucket{job="pmg", instance="pmg:8080", le="1"}'
        values: '0+90x40'
      - series: 'pmg_queue_duration_seconds_bucket{job="pmg", instance="pmg:8080", le="+Inf"}'
        values: '0+90x40'
    alert_rule_test:
      - {eval_time: 30m, alertname: PmgTargetDown, exp_alerts: []}
      - {eval_time: 30m, alertname: PmgNotReady, exp_alerts: []}
      - {eval_time: 30m, alertname: PmgHighErrorRatio, exp_alerts: []}
      - {eval_time: 30m, alertname: PmgOverloaded, exp_alerts: []}
      - {eval_time: 30m, alertname: PmgCancellationsSpike, exp_alerts: []}
      - {eval_time: 30m, alertname: PmgHighLatencyP95, exp_alerts: []}
      - {eval_time: 30m, alertname: PmgQueueWaitHigh, exp_alerts: []}
      - {eval_time: 30m, alertname: PmgQueueSaturated, exp_alerts: []}
      - {eval_time: 30m, alertname: PmgQueueBacklog, exp_alerts: []}

  # The target stops answering scrapes at minute 2: pending at 3m, firing
  # once it has been down for 2 minutes.
  - interval: 1m
    input_series:
      - series: 'up{job="pmg", instance="pmg:8080"}'
        values: '1 1 0 0 0 0 0 0'
    alert_rule_test:
      - eval_time: 3m
        alertname: PmgTargetDown
        exp_alerts: []
      - eval_time: 5m
        alertname: PmgTargetDown
        exp_alerts:
          - exp_labels:
              severity: critical
              job: pmg
              instance: "pmg:8080"
            exp_annotations:
              summary: "pmg instance pmg:8080 is down"
              description: "Prometheus could not scrape pmg:8080 for 2 minutes: the process is gone or /metrics does not answer."

  # An instance that keeps refusing requests with 503 (outcome unavailable),
  # beside a healthy one.
  - interval: 1m
    input_series:
      - series: 'pmg_requests_total{job="pmg", instance="a:8080", protocol="http", outcome="unavailable"}'
        values: '0+30x20'
      - series: 'pmg_requests_total{job="pmg", instance="b:8080", protocol="http", outcome="ok"}'
        values: '0+30x20'
    alert_rule_test:
      - eval_time: 10m
        alertname: PmgNotReady
        exp_alerts:
          - exp_labels:
              severity: warning
              instance: "a:8080"
            exp_annotations:
              summary: "pmg instance a:8080 refuses requests as not ready"
              description: "a:8080 answered 503 (not_ready or shutting_down) for 5 minutes, 500m requests/s."

  # 6 internal errors for every 60 successes: 9.1% > 5%.
  - interval: 1m
    input_series:
      - series: 'pmg_requests_total{job="pmg", instance="pmg:8080", protocol="http", outcome="ok"}'
        values: '0+60x20'
      - series: 'pmg_requests_total{job="pmg", instance="pmg:8080", protocol="http", outcome="error"}'
        values: '0+6x20'
    alert_rule_test:
      - eval_time: 3m
        alertname: PmgHighErrorRatio
        exp_alerts: []
      - eval_time: 15m
        alertname: PmgHighErrorRatio
        exp_alerts:
          - exp_labels:
              severity: critical
            exp_annotations:
              summary: "pmg error ratio is high"
              description: "9.091% of generation requests failed with an internal error or a timeout over the last 5 minutes (threshold 5%)."

  # Timeouts count as errors too (gRPC here).
  - interval: 1m
    input_series:
      - series: 'pmg_requests_total{job="pmg", instance="pmg:8080", protocol="grpc", outcome="ok"}'
        values: '0+9x20'
      - series: 'pmg_requests_total{job="pmg", instance="pmg:8080", protocol="grpc", outcome="timeout"}'
        values: '0+1x20'
    alert_rule_test:
      - eval_time: 15m
        alertname: PmgHighErrorRatio
        exp_alerts:
          - exp_labels:
              severity: critical
            exp_annotations:
              summary: "pmg error ratio is high"
              description: "10% of generation requests failed with an internal error or a timeout over the last 5 minutes (threshold 5%)."

  # 20% of requests get 429.
  - interval: 1m
    input_series:
      - series: 'pmg_requests_total{job="pmg", instance="pmg:8080", protocol="http", outcome="ok"}'
        values: '0+48x20'
      - series: 'pmg_requests_total{job="pmg", instance="pmg:8080", protocol="http", outcome="overloaded"}'
        values: '0+12x20'
    alert_rule_test:
      - eval_time: 15m
        alertname: PmgOverloaded
        exp_alerts:
          - exp_labels:
              severity: warning
            exp_annotations:
              summary: "pmg is shedding load (429)"
              description: "20% of generation requests were refused because the queue was full (threshold 1%). Add replicas or raise the queue capacity."
      # 429s are load shedding, not errors.
      - eval_time: 15m
        alertname: PmgHighErrorRatio
        exp_alerts: []

  # Clients abandon 20 of every 80 requests.
  - interval: 1m
    input_series:
      - series: 'pmg_requests_total{job="pmg", instance="pmg:8080", protocol="http", outcome="ok"}'
        values: '0+60x20'
      - series: 'pmg_requests_total{job="pmg", instance="pmg:8080", protocol="http", outcome="cancelled"}'
        values: '0+20x20'
      - series: 'pmg_cancelled_jobs_total{job="pmg", instance="pmg:8080"}'
        values: '0+20x20'
    alert_rule_test:
      - eval_time: 15m
        alertname: PmgCancellationsSpike
        exp_alerts:
          - exp_labels:
              severity: warning
            exp_annotations:
              summary: "many pmg jobs are cancelled by their clients"
              description: "Cancelled jobs are 25% of requests over the last 5 minutes (threshold 10%): clients are disconnecting before their motion is done."

  # A high cancellation ratio on very little traffic does not page.
  - interval: 1m
    input_series:
      - series: 'pmg_requests_total{job="pmg", instance="pmg:8080", protocol="http", outcome="ok"}'
        values: '0+0.5x20'
      - series: 'pmg_cancelled_jobs_total{job="pmg", instance="pmg:8080"}'
        values: '0+0.5x20'
    alert_rule_test:
      - eval_time: 15m
        alertname: PmgCancellationsSpike
        exp_alerts: []

  # HTTP requests all take 30-60 s (p95 interpolates to 58.5 s); gRPC is fast.
  - interval: 1m
    input_series:
      - series: 'pmg_request_duration_seconds_bucket{job="pmg", instance="pmg:8080", protocol="http", le="1"}'
        values: '0x30'
      - series: 'pmg_request_duration_seconds_bucket{job="pmg", instance="pmg:8080", protocol="http", le="30"}'
        values: '0x30'
      - series: 'pmg_request_duration_seconds_bucket{job="pmg", instance="pmg:8080", protocol="http", le="60"}'
        values: '0+60x30'
      - series: 'pmg_request_duration_seconds_bucket{job="pmg", instance="pmg:8080", protocol="http", le="+Inf"}'
        values: '0+60x30'
      - series: 'pmg_request_duration_seconds_bucket{job="pmg", instance="pmg:8080", protocol="grpc", le="1"}'
        values: '0+60x30'
      - series: 'pmg_request_duration_seconds_bucket{job="pmg", instance="pmg:8080", protocol="grpc", le="30"}'
        values: '0+60x30'
      - series: 'pmg_request_duration_seconds_bucket{job="pmg", instance="pmg:8080", protocol="grpc", le="60"}'
        values: '0+60x30'
      - series: 'pmg_request_duration_seconds_bucket{job="pmg", instance="pmg:8080", protocol="grpc", le="+Inf"}'
        values: '0+60x30'
    alert_rule_test:
      - eval_time: 8m
        alertname: PmgHighLatencyP95
        exp_alerts: []
      - eval_time: 20m
        alertname: PmgHighLatencyP95
        exp_alerts:
          - exp_labels:
              severity: warning
              protocol: http
            exp_annotations:
              summary: "pmg p95 request latency is high (http)"
              description: "p95 of http generation requests is 58.5s over the last 5 minutes (threshold 30s)."

  # Jobs wait 5-10 s before their first step (p95 interpolates to 9.75 s).
  - interval: 1m
    input_series:
      - series: 'pmg_queue_duration_seconds_bucket{job="pmg", instance="pmg:8080", le="5"}'
        values: '0x30'
      - series: 'pmg_queue_duration_seconds_bucket{job="pmg", instance="pmg:8080", le="10"}'
        values: '0+60x30'
      - series: 'pmg_queue_duration_seconds_bucket{job="pmg", instance="pmg:8080", le="+Inf"}'
        values: '0+60x30'
    alert_rule_test:
      - eval_time: 20m
        alertname: PmgQueueWaitHigh
        exp_alerts:
          - exp_labels:
              severity: warning
            exp_annotations:
              summary: "pmg jobs wait long in the queue"
              description: "p95 time before a job's first step is 9.75s (threshold 5s): the engine is saturated."

  # One instance holds 60 queued jobs for 20 minutes; the other keeps up.
  - interval: 1m
    input_series:
      - series: 'pmg_queue_depth{job="pmg", instance="a:8080"}'
        values: '60x20'
      - series: 'pmg_queue_depth{job="pmg", instance="b:8080"}'
        values: '0 1 0 1 0 1 0 1 0 1 0 1 0 1 0 1 0 1 0 1 0'
    alert_rule_test:
      - eval_time: 15m
        alertname: PmgQueueSaturated
        exp_alerts:
          - exp_labels:
              severity: warning
              instance: "a:8080"
            exp_annotations:
              summary: "pmg queue on a:8080 is nearly full"
              description: "a:8080 averaged 60 queued jobs over 5 minutes (threshold 48 of a default capacity of 64); 429s follow when it fills."
      - eval_time: 15m
        alertname: PmgQueueBacklog
        exp_alerts:
          - exp_labels:
              severity: info
              instance: "a:8080"
            exp_annotations:
              summary: "pmg queue on a:8080 has not drained for 15 minutes"
              description: "a:8080 always had at least 60 queued jobs over the last 15 minutes."
