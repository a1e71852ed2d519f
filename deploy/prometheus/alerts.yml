# CorrMamba recording and alerting rules. Thresholds assume the shipped settings (deadline 10 s, queue 256
# requests, 2 CPUs per pod); see docs/deploy.md. Only /filter and /pose are user traffic; probes and
# /metrics are excluded from latency and error ratios. Every aggregation keeps `namespace` and `job`, so
# staging and production never merge, and every alert names its namespace.
# The Prometheus Operator gets the same rules as deploy/k8s/prometheusrule.yaml, generated from this file by
# deploy/prometheus/prometheusrule.py.
groups:
  - name: corrmamba.recording
    rules:
      - record: corrmamba:request_duration_seconds:p99_5m
        # 503s (load shedding, not ready, draining) answer at once: counting them would flatter the latency
        # objective exactly when the service is overloaded. The error-ratio alert counts them instead.
        expr: >-
          histogram_quantile(0.99, sum by (namespace, job, endpoint, le)
            (rate(corrmamba_request_duration_seconds_bucket{endpoint=~"/filter|/pose",status!="503"}[5m])))
      - record: corrmamba:requests:rate5m
        expr: >-
          sum by (namespace, job) (rate(corrmamba_request_duration_seconds_count{endpoint=~"/filter|/pose"}[5m]))
      - record: corrmamba:request_errors:ratio_5m
        # 5xx includes 503 (queue full) and 504 (deadline): what the client experiences as a failure.
        expr: >-
          sum by (namespace, job)
            (rate(corrmamba_request_duration_seconds_count{endpoint=~"/filter|/pose",status=~"5.."}[5m]))
          / sum by (namespace, job) (rate(corrmamba_request_duration_seconds_count{endpoint=~"/filter|/pose"}[5m]))
      - record: corrmamba:queue_wait_seconds:p95_5m
        expr: histogram_quantile(0.95, sum by (namespace, job, le) (rate(corrmamba_queue_wait_seconds_bucket[5m])))

  - name: corrmamba.alerts
    rules:
      - alert: CorrMambaDown
        # absent(): no target at all (every pod gone, or the scrape config lost them) is down too.
        expr: up{job="corrmamba"} == 0 or absent(up{job="corrmamba"})
        for: 2m
        labels:
          severity: critical
        annotations:
          summary: "CorrMamba target {{ $labels.instance }} in {{ $labels.namespace }} is down or absent"
          description: "Prometheus has not scraped /metrics of a CorrMamba pod (or sees no pod) for 2 minutes."
          runbook_url: "docs/runbook.md#corrmambadown"

      - alert: CorrMambaHighP99Latency
        # /filter is one batched forward pass (tens of ms at N = 2000); /pose adds a robust estimator.
        expr: >-
          corrmamba:request_duration_seconds:p99_5m{endpoint="/filter"} > 1
          or corrmamba:request_duration_seconds:p99_5m{endpoint="/pose"} > 2.5
        for: 10m
        labels:
          severity: warning
        annotations:
          summary: "CorrMamba {{ $labels.endpoint }} p99 latency is {{ $value | humanizeDuration }} in {{ $labels.namespace }}"
          description: "p99 of answered requests over 5 minutes has been above its objective for 10 minutes; check queue wait and CPU."
          runbook_url: "docs/runbook.md#corrmambahighp99latency"

      - alert: CorrMambaHighErrorRatio
        # At least 0.2 req/s: at a handful of requests one failure is not 5 % of anything meaningful.
        expr: >-
          corrmamba:request_errors:ratio_5m > 0.05
          and on (namespace, job) corrmamba:requests:rate5m > 0.2
        for: 5m
        labels:
          severity: critical
        annotations:
          summary: "CorrMamba answers {{ $value | humanizePercentage }} of requests with 5xx in {{ $labels.namespace }}"
          description: "More than 5 % of /filter and /pose requests failed server-side for 5 minutes."
          runbook_url: "docs/runbook.md#corrmambahigherrorratio"

      - alert: CorrMambaQueueSaturated
        # A batch forms within max_delay_ms when the worker keeps up; waits of many batches mean it does not.
        expr: corrmamba:queue_wait_seconds:p95_5m > 0.25
        for: 5m
        labels:
          severity: warning
        annotations:
          summary: "CorrMamba p95 queue wait is {{ $value | humanizeDuration }} in {{ $labels.namespace }}"
          description: "Requests wait for the model worker; the HPA should be adding pods (check maxReplicas)."
          runbook_url: "docs/runbook.md#corrmambaqueuesaturated"

      - alert: CorrMambaQueueFull
        expr: sum by (namespace, job) (rate(corrmamba_rejections_total{reason="queue_full"}[5m])) > 0
        for: 5m
        labels:
          severity: warning
        annotations:
          summary: "CorrMamba is shedding load: {{ $value | humanize }} req/s rejected with 503 (queue full)"
          description: "The admission queue is full; clients get 503 + Retry-After. Scale out or raise maxReplicas."
          runbook_url: "docs/runbook.md#corrmambaqueuefull"

      - alert: CorrMambaRejections
        # Server-side rejections other than client errors (invalid, too_large) and the queue_full alert above.
        expr: >-
          sum by (namespace, job, reason) (rate(corrmamba_rejections_total{reason=~"deadline|shutting_down|not_ready"}[5m]))
          / on (namespace, job) group_left () corrmamba:requests:rate5m > 0.01
        for: 10m
        labels:
          severity: warning
        annotations:
          summary: "CorrMamba rejects {{ $value | humanizePercentage }} of requests ({{ $labels.reason }})"
          description: "deadline: requests expired while queued; shutting_down/not_ready: traffic reached draining or cold pods."
          runbook_url: "docs/runbook.md#corrmambarejections"

      - alert: CorrMambaInvalidRequests
        expr: >-
          sum by (namespace, job) (rate(corrmamba_rejections_total{reason=~"invalid|too_large"}[5m]))
          / on (namespace, job) corrmamba:requests:rate5m > 0.2
        for: 15m
        labels:
          severity: info
        annotations:
          summary: "{{ $value | humanizePercentage }} of CorrMamba requests are malformed or too large"
          description: "Usually a client bug or a client sending more correspondences than max_correspondences."
          runbook_url: "docs/runbook.md#corrmambainvalidrequests"

      - alert: CorrMambaUntrainedWeights
        expr: max by (namespace, job, version) (corrmamba_model_info{trained="false"}) == 1
        for: 15m
        labels:
          severity: warning
        annotations:
          summary: "CorrMamba serves untrained weights (version {{ $labels.version }})"
          description: "The image was built without trained weights in model/weights/; predictions are meaningless."
          runbook_url: "docs/runbook.md#corrmambauntrainedweights"

      - alert: CorrMambaReferenceScan
        # The C++ kernel failed to load (wrong CPU, broken image): the pure-PyTorch scan is ~100x slower.
        expr: max by (namespace, job, pod) (corrmamba_model_info{scan_impl="reference"}) == 1
        for: 5m
        labels:
          severity: critical
        annotations:
          summary: "CorrMamba pod {{ $labels.pod }} runs the slow reference scan"
          description: "The selective-scan kernel did not load; the pod's log says why (CPU without AVX2, or a broken image)."
          runbook_url: "docs/runbook.md#corrmambareferencescan"

      # The alerts below read kube-state-metrics and the kubelet's cAdvisor metrics (kube-prometheus-stack).
      - alert: CorrMambaHPAAtMaxReplicas
        expr: >-
          kube_horizontalpodautoscaler_status_current_replicas{horizontalpodautoscaler="corrmamba"}
          >= on (namespace, horizontalpodautoscaler)
          kube_horizontalpodautoscaler_spec_max_replicas{horizontalpodautoscaler="corrmamba"}
        for: 15m
        labels:
          severity: warning
        annotations:
          summary: "CorrMamba in {{ $labels.namespace }} has run at maxReplicas ({{ $value }}) for 15 minutes"
          description: "The autoscaler cannot add capacity; queueing and 503s follow. Raise maxReplicas or check node capacity."
          runbook_url: "docs/runbook.md#corrmambahpaatmaxreplicas"

      - alert: CorrMambaRestarting
        expr: increase(kube_pod_container_status_restarts_total{container="corrmamba"}[15m]) > 2
        labels:
          severity: warning
        annotations:
          summary: "CorrMamba pod {{ $labels.pod }} restarted {{ $value | humanize }} times in 15 minutes"
          description: "Crash loop, failed start-up probe (model load over 150 s) or failed liveness probe."
          runbook_url: "docs/runbook.md#corrmambarestarting"

      - alert: CorrMambaOOMKilled
        expr: >-
          max by (namespace, pod, container)
            (kube_pod_container_status_last_terminated_reason{container="corrmamba",reason="OOMKilled"}) == 1
          and on (namespace, pod, container)
          increase(kube_pod_container_status_restarts_total{container="corrmamba"}[15m]) > 0
        labels:
          severity: warning
        annotations:
          summary: "CorrMamba pod {{ $labels.pod }} was OOM-killed"
          description: "The container exceeded its memory limit; requests in flight were lost."
          runbook_url: "docs/runbook.md#corrmambaoomkilled"

      - alert: CorrMambaCPUThrottled
        # Torch threads = the CPU request; throttling means something else in the pod uses CPU, or the limit
        # is below the request's whole cores.
        expr: >-
          sum by (namespace, pod) (rate(container_cpu_cfs_throttled_periods_total{container="corrmamba"}[5m]))
          / sum by (namespace, pod) (rate(container_cpu_cfs_periods_total{container="corrmamba"}[5m])) > 0.25
        for: 15m
        labels:
          severity: warning
        annotations:
          summary: "CorrMamba pod {{ $labels.pod }} is CPU-throttled in {{ $value | humanizePercentage }} of periods"
          description: "Throttled model threads stall whole batches; check CORRMAMBA_THREADS against the CPU limit."
          runbook_url: "docs/runbook.md#corrmambacputhrottled"
