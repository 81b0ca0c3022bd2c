# Alert rules for the pmg service. They use only the metrics the service
# exports (server/src/metrics.rs) and `up`, which Prometheus itself records
# for every scrape target. All rules select job="pmg" (the scrape job name in
# prometheus.yml and prometheus-k8s.yml).
#
# pmg_requests_total{outcome} values: ok, invalid (4xx rule violations),
# overloaded (429 / RESOURCE_EXHAUSTED), unavailable (503 not_ready or
# shutting_down), timeout (deadline exceeded), cancelled (client went away),
# error (internal).
#
# Check:  promtool check rules deploy/prometheus/alerts.yml
# Tests:  promtool test rules deploy/prometheus/alerts_test.yml
groups:
  - name: pmg.availability
    rules:
      - alert: PmgTargetDown
        expr: up{job="pmg"} == 0
        for: 2m
        labels:
          severity: critical
        annotations:
          summary: "pmg instance {{ $labels.instance }} is down"
          description: "Prometheus could not scrape {{ $labels.instance }} for 2 minutes: the process is gone or /metrics does not answer."

      - alert: PmgNotReady
        # A not-ready or draining instance answers 503 with outcome
        # "unavailable"; sustained refusals mean the model never became ready
        # or the instance is stuck shutting down.
        expr: sum by (instance) (rate(pmg_requests_total{job="pmg", outcome="unavailable"}[5m])) > 0
        for: 5m
        labels:
          severity: warning
        annotations:
          summary: "pmg instance {{ $labels.instance }} refuses requests as not ready"
          description: "{{ $labels.instance }} answered 503 (not_ready or shutting_down) for 5 minutes, {{ $value | humanize }} requests/s."

  - name: pmg.errors
    rules:
      - alert: PmgHighErrorRatio
        # Server-side failures only: internal errors and missed deadlines.
        # Client mistakes (invalid), 429s (overloaded, its own alert) and
        # client disconnects (cancelled) are not counted as errors.
        expr: |
          sum(rate(pmg_requests_total{job="pmg", outcome=~"error|timeout"}[5m]))
            /
          sum(rate(pmg_requests_total{job="pmg"}[5m]))
            > 0.05
        for: 5m
        labels:
          severity: critical
        annotations:
          summary: "pmg error ratio is high"
          description: "{{ $value | humanizePercentage }} of generation requests failed with an internal error or a timeout over the last 5 minutes (threshold 5%)."

      - alert: PmgOverloaded
        # The bounded queue is full and requests get 429 / RESOURCE_EXHAUSTED.
        expr: |
          sum(rate(pmg_requests_total{job="pmg", outcome="overloaded"}[5m]))
            /
          sum(rate(pmg_requests_total{job="pmg"}[5m]))
            > 0.01
        for: 5m
        labels:
          severity: warning
        annotations:
          summary: "pmg is shedding load (429)"
          description: "{{ $value | humanizePercentage }} of generation requests were refused because the queue was full (threshold 1%). Add replicas or raise the queue capacity."

      - alert: PmgCancellationsSpike
        # Clients giving up (disconnects, client timeouts) in large numbers
        # usually means latency went past what callers tolerate.
        expr: |
          (
            sum(rate(pmg_cancelled_jobs_total{job="pmg"}[5m]))
              /
            sum(rate(pmg_requests_total{job="pmg"}[5m]))
              > 0.1
          )
          and
          sum(increase(pmg_cancelled_jobs_total{job="pmg"}[5m])) >= 5
        for: 5m
        labels:
          severity: warning
        annotations:
          summary: "many pmg jobs are cancelled by their clients"
          description: "Cancelled jobs are {{ $value | humanizePercentage }} of requests over the last 5 minutes (threshold 10%): clients are disconnecting before their motion is done."

  - name: pmg.latency
    rules:
      - alert: PmgHighLatencyP95
        # Tune the bound to the bundle: the default model with its default
        # stages and steps is expected to finish well under it.
        expr: |
          histogram_quantile(0.95,
            sum by (le, protocol) (rate(pmg_request_duration_seconds_bucket{job="pmg"}[5m]))
          ) > 30
        for: 10m
        labels:
          severity: warning
        annotations:
          summary: "pmg p95 request latency is high ({{ $labels.protocol }})"
          description: "p95 of {{ $labels.protocol }} generation requests is {{ $value | humanizeDuration }} over the last 5 minutes (threshold 30s)."

      - alert: PmgQueueWaitHigh
        expr: |
          histogram_quantile(0.95,
            sum by (le) (rate(pmg_queue_duration_seconds_bucket{job="pmg"}[5m]))
          ) > 5
        for: 10m
        labels:
          severity: warning
        annotations:
          summary: "pmg jobs wait long in the queue"
          description: "p95 time before a job's first step is {{ $value | humanizeDuration }} (threshold 5s): the engine is saturated."

  - name: pmg.saturation
    rules:
      - alert: PmgQueueSaturated
        # 48 is 75% of the default queue capacity (64, shown as
        # limits.queue_capacity by GET /v1/model); adjust with the capacity.
        expr: max by (instance) (avg_over_time(pmg_queue_depth{job="pmg"}[5m])) >= 48
        for: 5m
        labels:
          severity: warning
        annotations:
          summary: "pmg queue on {{ $labels.instance }} is nearly full"
          description: "{{ $labels.instance }} averaged {{ $value | humanize }} queued jobs over 5 minutes (threshold 48 of a default capacity of 64); 429s follow when it fills."

      - alert: PmgQueueBacklog
        # The queue never emptied for 15 minutes: demand exceeds capacity.
        expr: min by (instance) (min_over_time(pmg_queue_depth{job="pmg"}[15m])) > 0
        for: 5m
        labels:
          severity: info
        annotations:
          summary: "pmg queue on {{ $labels.instance }} has not drained for 15 minutes"
          description: "{{ $labels.instance }} always had at least {{ $value | humanize }} queued jobs over the last 15 minutes."
