# CorrMamba recording and alerting rules. Thresholds assume the shipped settings (deadline 10 s, queue 256
# requests, 2 CPUs per pod); see docs/deploy.md. Only /filter and /pose are user traffic; probes and
# /metrics are excluded from latency and error ratios.
groups:
  - name: corrmamba.recording
    rules:
      - record: corrmamba:request_duration_seconds:p99_5m
        expr: >-
          histogram_quantile(0.99, sum by (job, endpoint, le)
            (rate(corrmamba_request_duration_seconds_bucket{endpoint=~"/filter|/pose"}[5m])))
      - record: corrmamba:requests:rate5m
        expr: sum by (job) (rate(corrmamba_request_duration_seconds_count{endpoint=~"/filter|/pose"}[5m]))
      - record: corrmamba:request_errors:ratio_5m
        # 5xx includes 503 (queue full) and 504 (deadline): what the client experiences as a failure.
        expr: >-
          sum by (job) (rate(corrmamba_request_duration_seconds_count{endpoint=~"/filter|/pose",status=~"5.."}[5m]))
          / sum by (job) (rate(corrmamba_request_duration_seconds_count{endpoint=~"/filter|/pose"}[5m]))
      - record: corrmamba:queue_wait_seconds:p95_5m
        expr: histogram_quantile(0.95, sum by (job, le) (rate(corrmamba_queue_wait_seconds_bucket[5m])))

  - name: corrmamba.alerts
    rules:
      - alert: CorrMambaDown
        expr: up{job="corrmamba"} == 0
        for: 2m
        labels:
          severity: critical
        annotations:
          summary: "CorrMamba target {{ $labels.instance }} is not being scraped"
          description: "Prometheus cannot scrape /metrics of {{ $labels.instance }} for 2 minutes."

      - alert: CorrMambaHighP99Latency
        # /filter is one batched forward pass (tens of ms at N = 2000); /pose adds a robust estimator.
        expr: >-
          corrmamba:request_duration_seconds:p99_5m{endpoint="/filter"} > 1
          or corrmamba:request_duration_seconds:p99_5m{endpoint="/pose"} > 2.5
        for: 10m
        labels:
          severity: warning
        annotations:
          summary: "CorrMamba {{ $labels.endpoint }} p99 latency is {{ $value | humanizeDuration }}"
          description: "p99 over 5 minutes has been above its objective for 10 minutes; check queue wait and CPU."

      - alert: CorrMambaHighErrorRatio
        expr: corrmamba:request_errors:ratio_5m > 0.05
        for: 5m
        labels:
          severity: critical
        annotations:
          summary: "CorrMamba answers {{ $value | humanizePercentage }} of requests with 5xx"
          description: "More than 5 % of /filter and /pose requests failed server-side for 5 minutes."

      - alert: CorrMambaQueueSaturated
        # A batch forms within max_delay_ms when the worker keeps up; waits of many batches mean it does not.
        expr: corrmamba:queue_wait_seconds:p95_5m > 0.25
        for: 5m
        labels:
          severity: warning
        annotations:
          summary: "CorrMamba p95 queue wait is {{ $value | humanizeDuration }}"
          description: "Requests wait for the model worker; the HPA should be adding pods (check maxReplicas)."

      - alert: CorrMambaQueueFull
        expr: sum by (job) (rate(corrmamba_rejections_total{reason="queue_full"}[5m])) > 0
        for: 5m
        labels:
          severity: warning
        annotations:
          summary: "CorrMamba is shedding load: {{ $value | humanize }} req/s rejected with 503 (queue full)"
          description: "The admission queue is full; clients get 503 + Retry-After. Scale out or raise maxReplicas."

      - alert: CorrMambaRejections
        # Server-side rejections other than client errors (invalid, too_large) and the queue_full alert above.
        expr: >-
          sum by (job, reason) (rate(corrmamba_rejections_total{reason=~"deadline|shutting_down|not_ready"}[5m]))
          / on (job) group_left () corrmamba:requests:rate5m > 0.01
        for: 10m
        labels:
          severity: warning
        annotations:
          summary: "CorrMamba rejects {{ $value | humanizePercentage }} of requests ({{ $labels.reason }})"
          description: "deadline: requests expired while queued; shutting_down/not_ready: traffic reached draining or cold pods."

      - alert: CorrMambaInvalidRequests
        expr: >-
          sum by (job) (rate(corrmamba_rejections_total{reason=~"invalid|too_large"}[5m]))
          / corrmamba:requests:rate5m > 0.2
        for: 15m
        labels:
          severity: info
        annotations:
          summary: "{{ $value | humanizePercentage }} of CorrMamba requests are malformed or too large"
          description: "Usually a client bug or a client sending more correspondences than max_correspondences."

      - alert: CorrMambaUntrainedWeights
        expr: max by (job, version) (corrmamba_model_info{trained="false"}) == 1
        for: 15m
        labels:
          severity: warning
        annotations:
          summary: "CorrMamba serves untrained weights (version {{ $labels.version }})"
          description: "The image was built without trained weights in model/weights/; predictions are meaningless."
