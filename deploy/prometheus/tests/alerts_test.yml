# promtool test rules deploy/prometheus/tests/alerts_test.yml  — unit tests of ../alerts.yml on synthetic series.
# Every alert has a case where it fires and one where it stays silent (tests/test_deploy.py checks that).
rule_files:
  - ../alerts.yml
evaluation_interval: 1m

tests:
  # 10 of 70 requests a minute fail with 503: the error-ratio alert fires once the 5 min `for` has passed.
  - interval: 1m
    input_series:
      - series: 'corrmamba_request_duration_seconds_count{namespace="prod",job="corrmamba",endpoint="/filter",status="200"}'
        values: '0+60x30'
      - series: 'corrmamba_request_duration_seconds_count{namespace="prod",job="corrmamba",endpoint="/filter",status="503"}'
        values: '0+10x30'
      # Probes are not user traffic and must not dilute the ratio.
      - series: 'corrmamba_request_duration_seconds_count{namespace="prod",job="corrmamba",endpoint="/healthz",status="200"}'
        values: '0+6000x30'
      - series: 'corrmamba_rejections_total{namespace="prod",job="corrmamba",reason="queue_full"}'
        values: '0+10x30'
    alert_rule_test:
      - eval_time: 3m
        alertname: CorrMambaHighErrorRatio
        exp_alerts: []
      - eval_time: 12m
        alertname: CorrMambaHighErrorRatio
        exp_alerts:
          - exp_labels: {severity: critical, namespace: prod, job: corrmamba}
            exp_annotations:
              summary: "CorrMamba answers 14.29% of requests with 5xx in prod"
              description: "More than 5 % of /filter and /pose requests failed server-side for 5 minutes."
              runbook_url: "docs/runbook.md#corrmambahigherrorratio"
      - eval_time: 12m
        alertname: CorrMambaQueueFull
        exp_alerts:
          - exp_labels: {severity: warning, namespace: prod, job: corrmamba}
            exp_annotations:
              summary: "CorrMamba is shedding load: 166.7m req/s rejected with 503 (queue full)"
              description: "The admission queue is full; clients get 503 + Retry-After. Scale out or raise maxReplicas."
              runbook_url: "docs/runbook.md#corrmambaqueuefull"

  # Staging fails 10 % of its little traffic while production, ten times busier, fails nothing: the alert is
  # staging's alone (summed over both it would be under 1 %). And a trickle of 2 requests a minute, half of
  # them failing, is under the minimum traffic: silent.
  - interval: 1m
    input_series:
      - series: 'corrmamba_request_duration_seconds_count{namespace="staging",job="corrmamba",endpoint="/filter",status="200"}'
        values: '0+54x30'
      - series: 'corrmamba_request_duration_seconds_count{namespace="staging",job="corrmamba",endpoint="/filter",status="500"}'
        values: '0+6x30'
      - series: 'corrmamba_request_duration_seconds_count{namespace="prod",job="corrmamba",endpoint="/filter",status="200"}'
        values: '0+600x30'
      - series: 'corrmamba_request_duration_seconds_count{namespace="dev",job="corrmamba",endpoint="/filter",status="200"}'
        values: '0+1x30'
      - series: 'corrmamba_request_duration_seconds_count{namespace="dev",job="corrmamba",endpoint="/filter",status="500"}'
        values: '0+1x30'
    alert_rule_test:
      - eval_time: 20m
        alertname: CorrMambaHighErrorRatio
        exp_alerts:
          - exp_labels: {severity: critical, namespace: staging, job: corrmamba}
            exp_annotations:
              summary: "CorrMamba answers 10% of requests with 5xx in staging"
              description: "More than 5 % of /filter and /pose requests failed server-side for 5 minutes."
              runbook_url: "docs/runbook.md#corrmambahigherrorratio"

  # Healthy traffic on a healthy pod: nothing fires.
  - interval: 1m
    input_series:
      - series: 'up{namespace="prod",job="corrmamba",instance="10.0.0.1:8000",pod="corrmamba-0"}'
        values: '1x30'
      - series: 'corrmamba_request_duration_seconds_count{namespace="prod",job="corrmamba",endpoint="/pose",status="200"}'
        values: '0+100x30'
      - series: 'corrmamba_request_duration_seconds_count{namespace="prod",job="corrmamba",endpoint="/pose",status="422"}'
        values: '0+1x30'
      - series: 'corrmamba_request_duration_seconds_bucket{namespace="prod",job="corrmamba",endpoint="/pose",status="200",le="0.5"}'
        values: '0+100x30'
      - series: 'corrmamba_request_duration_seconds_bucket{namespace="prod",job="corrmamba",endpoint="/pose",status="200",le="+Inf"}'
        values: '0+100x30'
      - series: 'corrmamba_queue_wait_seconds_bucket{namespace="prod",job="corrmamba",le="0.01"}'
        values: '0+100x30'
      - series: 'corrmamba_queue_wait_seconds_bucket{namespace="prod",job="corrmamba",le="+Inf"}'
        values: '0+100x30'
      - series: 'corrmamba_rejections_total{namespace="prod",job="corrmamba",reason="queue_full"}'
        values: '0x30'
      - series: 'corrmamba_rejections_total{namespace="prod",job="corrmamba",reason="deadline"}'
        values: '0x30'
      - series: 'corrmamba_rejections_total{namespace="prod",job="corrmamba",reason="invalid"}'
        values: '0+1x30'
      - series: 'corrmamba_model_info{namespace="prod",job="corrmamba",pod="corrmamba-0",version="0.1.0",scan_impl="cpu_kernel",dtype="fp32",trained="true"}'
        values: '1x30'
      - series: 'kube_horizontalpodautoscaler_status_current_replicas{namespace="prod",job="kube-state-metrics",horizontalpodautoscaler="corrmamba"}'
        values: '4x30'
      - series: 'kube_horizontalpodautoscaler_spec_max_replicas{namespace="prod",job="kube-state-metrics",horizontalpodautoscaler="corrmamba"}'
        values: '12x30'
      - series: 'kube_pod_container_status_restarts_total{namespace="prod",job="kube-state-metrics",pod="corrmamba-0",container="corrmamba"}'
        values: '1x30'
      # An OOM kill long ago (the restart counter no longer moves): not news.
      - series: 'kube_pod_container_status_last_terminated_reason{namespace="prod",job="kube-state-metrics",pod="corrmamba-0",container="corrmamba",reason="OOMKilled"}'
        values: '1x30'
      - series: 'container_cpu_cfs_throttled_periods_total{namespace="prod",pod="corrmamba-0",container="corrmamba"}'
        values: '0+2x30'
      - series: 'container_cpu_cfs_periods_total{namespace="prod",pod="corrmamba-0",container="corrmamba"}'
        values: '0+600x30'
    alert_rule_test:
      - {eval_time: 20m, alertname: CorrMambaDown, exp_alerts: []}
      - {eval_time: 20m, alertname: CorrMambaHighP99Latency, exp_alerts: []}
      - {eval_time: 20m, alertname: CorrMambaHighErrorRatio, exp_alerts: []}
      - {eval_time: 20m, alertname: CorrMambaQueueSaturated, exp_alerts: []}
      - {eval_time: 20m, alertname: CorrMambaQueueFull, exp_alerts: []}
      - {eval_time: 20m, alertname: CorrMambaRejections, exp_alerts: []}
      - {eval_time: 20m, alertname: CorrMambaInvalidRequests, exp_alerts: []}
      - {eval_time: 20m, alertname: CorrMambaUntrainedWeights, exp_alerts: []}
      - {eval_time: 20m, alertname: CorrMambaReferenceScan, exp_alerts: []}
      - {eval_time: 20m, alertname: CorrMambaHPAAtMaxReplicas, exp_alerts: []}
      - {eval_time: 20m, alertname: CorrMambaRestarting, exp_alerts: []}
      - {eval_time: 20m, alertname: CorrMambaOOMKilled, exp_alerts: []}
      - {eval_time: 20m, alertname: CorrMambaCPUThrottled, exp_alerts: []}

  # All /filter requests take 1-2.5 s: p99 is above the 1 s objective; the same latency on /pose is within 2.5 s.
  # Many instant 503s on /filter must not pull the p99 under the objective.
  - interval: 1m
    input_series:
      - series: 'corrmamba_request_duration_seconds_bucket{namespace="prod",job="corrmamba",endpoint="/filter",status="200",le="1.0"}'
        values: '0x30'
      - series: 'corrmamba_request_duration_seconds_bucket{namespace="prod",job="corrmamba",endpoint="/filter",status="200",le="2.5"}'
        values: '0+10x30'
      - series: 'corrmamba_request_duration_seconds_bucket{namespace="prod",job="corrmamba",endpoint="/filter",status="200",le="+Inf"}'
        values: '0+10x30'
      - series: 'corrmamba_request_duration_seconds_bucket{namespace="prod",job="corrmamba",endpoint="/filter",status="503",le="0.001"}'
        values: '0+1000x30'
      - series: 'corrmamba_request_duration_seconds_bucket{namespace="prod",job="corrmamba",endpoint="/filter",status="503",le="1.0"}'
        values: '0+1000x30'
      - series: 'corrmamba_request_duration_seconds_bucket{namespace="prod",job="corrmamba",endpoint="/filter",status="503",le="2.5"}'
        values: '0+1000x30'
      - series: 'corrmamba_request_duration_seconds_bucket{namespace="prod",job="corrmamba",endpoint="/filter",status="503",le="+Inf"}'
        values: '0+1000x30'
      - series: 'corrmamba_request_duration_seconds_bucket{namespace="prod",job="corrmamba",endpoint="/pose",status="200",le="1.0"}'
        values: '0x30'
      - series: 'corrmamba_request_duration_seconds_bucket{namespace="prod",job="corrmamba",endpoint="/pose",status="200",le="2.5"}'
        values: '0+10x30'
      - series: 'corrmamba_request_duration_seconds_bucket{namespace="prod",job="corrmamba",endpoint="/pose",status="200",le="+Inf"}'
        values: '0+10x30'
    alert_rule_test:
      - eval_time: 20m
        alertname: CorrMambaHighP99Latency
        exp_alerts:
          - exp_labels: {severity: warning, namespace: prod, job: corrmamba, endpoint: /filter}
            exp_annotations:
              summary: "CorrMamba /filter p99 latency is 2.485s in prod"
              description: "p99 of answered requests over 5 minutes has been above its objective for 10 minutes; check queue wait and CPU."
              runbook_url: "docs/runbook.md#corrmambahighp99latency"

  # Deadline misses at 2 % of traffic; queue wait p95 of about 0.5 s; untrained weights on the reference scan;
  # a quarter of requests malformed.
  - interval: 1m
    input_series:
      - series: 'corrmamba_request_duration_seconds_count{namespace="prod",job="corrmamba",endpoint="/filter",status="200"}'
        values: '0+98x30'
      - series: 'corrmamba_request_duration_seconds_count{namespace="prod",job="corrmamba",endpoint="/filter",status="504"}'
        values: '0+2x30'
      - series: 'corrmamba_rejections_total{namespace="prod",job="corrmamba",reason="deadline"}'
        values: '0+2x30'
      - series: 'corrmamba_rejections_total{namespace="prod",job="corrmamba",reason="invalid"}'
        values: '0+25x30'
      - series: 'corrmamba_queue_wait_seconds_bucket{namespace="prod",job="corrmamba",le="0.25"}'
        values: '0x30'
      - series: 'corrmamba_queue_wait_seconds_bucket{namespace="prod",job="corrmamba",le="0.5"}'
        values: '0+100x30'
      - series: 'corrmamba_queue_wait_seconds_bucket{namespace="prod",job="corrmamba",le="+Inf"}'
        values: '0+100x30'
      - series: 'corrmamba_model_info{namespace="prod",job="corrmamba",pod="corrmamba-0",version="0.1.0",scan_impl="reference",dtype="fp32",trained="false"}'
        values: '1x30'
    alert_rule_test:
      - eval_time: 20m
        alertname: CorrMambaRejections
        exp_alerts:
          - exp_labels: {severity: warning, namespace: prod, job: corrmamba, reason: deadline}
            exp_annotations:
              summary: "CorrMamba rejects 2% of requests (deadline)"
              description: "deadline: requests expired while queued; shutting_down/not_ready: traffic reached draining or cold pods."
              runbook_url: "docs/runbook.md#corrmambarejections"
      - eval_time: 20m
        alertname: CorrMambaQueueSaturated
        exp_alerts:
          - exp_labels: {severity: warning, namespace: prod, job: corrmamba}
            exp_annotations:
              summary: "CorrMamba p95 queue wait is 487.5ms in prod"
              description: "Requests wait for the model worker; the HPA should be adding pods (check maxReplicas)."
              runbook_url: "docs/runbook.md#corrmambaqueuesaturated"
      - eval_time: 20m
        alertname: CorrMambaUntrainedWeights
        exp_alerts:
          - exp_labels: {severity: warning, namespace: prod, job: corrmamba, version: 0.1.0}
            exp_annotations:
              summary: "CorrMamba serves untrained weights (version 0.1.0)"
              description: "The image was built without trained weights in model/weights/; predictions are meaningless."
              runbook_url: "docs/runbook.md#corrmambauntrainedweights"
      - eval_time: 3m
        alertname: CorrMambaReferenceScan
        exp_alerts: []
      - eval_time: 20m
        alertname: CorrMambaReferenceScan
        exp_alerts:
          - exp_labels: {severity: critical, namespace: prod, job: corrmamba, pod: corrmamba-0}
            exp_annotations:
              summary: "CorrMamba pod corrmamba-0 runs the slow reference scan"
              description: "The selective-scan kernel did not load; the pod's log says why (CPU without AVX2, or a broken image)."
              runbook_url: "docs/runbook.md#corrmambareferencescan"
      - eval_time: 20m
        alertname: CorrMambaInvalidRequests
        exp_alerts:
          - exp_labels: {severity: info, namespace: prod, job: corrmamba}
            exp_annotations:
              summary: "25% of CorrMamba requests are malformed or too large"
              description: "Usually a client bug or a client sending more correspondences than max_correspondences."
              runbook_url: "docs/runbook.md#corrmambainvalidrequests"

  # A target that stops answering, and a job with no target at all.
  - interval: 1m
    input_series:
      - series: 'up{namespace="prod",job="corrmamba",instance="10.0.0.1:8000",pod="corrmamba-0"}'
        values: '1 1 0x10'
    alert_rule_test:
      - eval_time: 6m
        alertname: CorrMambaDown
        exp_alerts:
          - exp_labels: {severity: critical, namespace: prod, job: corrmamba, instance: "10.0.0.1:8000", pod: corrmamba-0}
            exp_annotations:
              summary: "CorrMamba target 10.0.0.1:8000 in prod is down or absent"
              description: "Prometheus has not scraped /metrics of a CorrMamba pod (or sees no pod) for 2 minutes."
              runbook_url: "docs/runbook.md#corrmambadown"
  - interval: 1m
    input_series:
      - series: 'up{namespace="prod",job="redis",instance="10.0.0.9:6379"}'
        values: '1x10'
    alert_rule_test:
      - eval_time: 5m
        alertname: CorrMambaDown
        exp_alerts:
          - exp_labels: {severity: critical, job: corrmamba}
            exp_annotations:
              summary: "CorrMamba target  in  is down or absent"
              description: "Prometheus has not scraped /metrics of a CorrMamba pod (or sees no pod) for 2 minutes."
              runbook_url: "docs/runbook.md#corrmambadown"

  # Stuck at maxReplicas; a crash-looping pod, OOM-killed; CPU throttled in 40 % of periods.
  - interval: 1m
    input_series:
      - series: 'kube_horizontalpodautoscaler_status_current_replicas{namespace="prod",job="kube-state-metrics",horizontalpodautoscaler="corrmamba"}'
        values: '12x30'
      - series: 'kube_horizontalpodautoscaler_spec_max_replicas{namespace="prod",job="kube-state-metrics",horizontalpodautoscaler="corrmamba"}'
        values: '12x30'
      - series: 'kube_pod_container_status_restarts_total{namespace="prod",job="kube-state-metrics",pod="corrmamba-1",container="corrmamba"}'
        values: '0+1x30'
      - series: 'kube_pod_container_status_last_terminated_reason{namespace="prod",job="kube-state-metrics",pod="corrmamba-1",container="corrmamba",reason="OOMKilled"}'
        values: '1x30'
      - series: 'container_cpu_cfs_throttled_periods_total{namespace="prod",pod="corrmamba-1",container="corrmamba"}'
        values: '0+240x30'
      - series: 'container_cpu_cfs_periods_total{namespace="prod",pod="corrmamba-1",container="corrmamba"}'
        values: '0+600x30'
    alert_rule_test:
      - eval_time: 10m
        alertname: CorrMambaHPAAtMaxReplicas
        exp_alerts: []
      - eval_time: 20m
        alertname: CorrMambaHPAAtMaxReplicas
        exp_alerts:
          - exp_labels: {severity: warning, namespace: prod, horizontalpodautoscaler: corrmamba}
            exp_annotations:
              summary: "CorrMamba in prod has run at maxReplicas (12) for 15 minutes"
              description: "The autoscaler cannot add capacity; queueing and 503s follow. Raise maxReplicas or check node capacity."
              runbook_url: "docs/runbook.md#corrmambahpaatmaxreplicas"
      - eval_time: 20m
        alertname: CorrMambaRestarting
        exp_alerts:
          - exp_labels: {severity: warning, namespace: prod, job: kube-state-metrics, pod: corrmamba-1, container: corrmamba}
            exp_annotations:
              summary: "CorrMamba pod corrmamba-1 restarted 15 times in 15 minutes"
              description: "Crash loop, failed start-up probe (model load over 150 s) or failed liveness probe."
              runbook_url: "docs/runbook.md#corrmambarestarting"
      - eval_time: 20m
        alertname: CorrMambaOOMKilled
        exp_alerts:
          - exp_labels: {severity: warning, namespace: prod, pod: corrmamba-1, container: corrmamba}
            exp_annotations:
              summary: "CorrMamba pod corrmamba-1 was OOM-killed"
              description: "The container exceeded its memory limit; requests in flight were lost."
              runbook_url: "docs/runbook.md#corrmambaoomkilled"
      - eval_time: 20m
        alertname: CorrMambaCPUThrottled
        exp_alerts:
          - exp_labels: {severity: warning, namespace: prod, pod: corrmamba-1}
            exp_annotations:
              summary: "CorrMamba pod corrmamba-1 is CPU-throttled in 40% of periods"
              description: "Throttled model threads stall whole batches; check CORRMAMBA_THREADS against the CPU limit."
              runbook_url: "docs/runbook.md#corrmambacputhrottled"
