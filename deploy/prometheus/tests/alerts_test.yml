# promtool test rules deploy/prometheus/tests/alerts_test.yml  — unit tests of ../alerts.yml on synthetic series.
rule_files:
  - ../alerts.yml
evaluation_interval: 1m

tests:
  # 10 of 70 requests a minute fail with 503: the error-ratio alert fires once the 5 min `for` has passed.
  - interval: 1m
    input_series:
      - series: 'corrmamba_request_duration_seconds_count{job="corrmamba",endpoint="/filter",status="200"}'
        values: '0+60x30'
      - series: 'corrmamba_request_duration_seconds_count{job="corrmamba",endpoint="/filter",status="503"}'
        values: '0+10x30'
      # Probes are not user traffic and must not dilute the ratio.
      - series: 'corrmamba_request_duration_seconds_count{job="corrmamba",endpoint="/healthz",status="200"}'
        values: '0+6000x30'
      - series: 'corrmamba_rejections_total{job="corrmamba",reason="queue_full"}'
        values: '0+10x30'
    alert_rule_test:
      - eval_time: 3m
        alertname: CorrMambaHighErrorRatio
        exp_alerts: []
      - eval_time: 12m
        alertname: CorrMambaHighErrorRatio
        exp_alerts:
          - exp_labels: {severity: critical, job: corrmamba}
            exp_annotations:
              summary: "CorrMamba answers 14.29% of requests with 5xx"
              description: "More than 5 % of /filter and /pose requests failed server-side for 5 minutes."
      - eval_time: 12m
        alertname: CorrMambaQueueFull
        exp_alerts:
          - exp_labels: {severity: warning, job: corrmamba}
            exp_annotations:
              summary: "CorrMamba is shedding load: 166.7m req/s rejected with 503 (queue full)"
              description: "The admission queue is full; clients get 503 + Retry-After. Scale out or raise maxReplicas."

  # Healthy traffic: nothing fires.
  - interval: 1m
    input_series:
      - series: 'corrmamba_request_duration_seconds_count{job="corrmamba",endpoint="/pose",status="200"}'
        values: '0+100x30'
      - series: 'corrmamba_request_duration_seconds_count{job="corrmamba",endpoint="/pose",status="422"}'
        values: '0+1x30'
      - series: 'corrmamba_rejections_total{job="corrmamba",reason="queue_full"}'
        values: '0x30'
      - series: 'corrmamba_rejections_total{job="corrmamba",reason="deadline"}'
        values: '0x30'
    alert_rule_test:
      - eval_time: 20m
        alertname: CorrMambaHighErrorRatio
        exp_alerts: []
      - eval_time: 20m
        alertname: CorrMambaQueueFull
        exp_alerts: []
      - eval_time: 20m
        alertname: CorrMambaRejections
        exp_alerts: []

  # All /filter requests take 1-2.5 s: p99 is above the 1 s objective; the same latency on /pose is within 2.5 s.
  - interval: 1m
    input_series:
      - series: 'corrmamba_request_duration_seconds_bucket{job="corrmamba",endpoint="/filter",status="200",le="1.0"}'
        values: '0x30'
      - series: 'corrmamba_request_duration_seconds_bucket{job="corrmamba",endpoint="/filter",status="200",le="2.5"}'
        values: '0+10x30'
      - series: 'corrmamba_request_duration_seconds_bucket{job="corrmamba",endpoint="/filter",status="200",le="+Inf"}'
        values: '0+10x30'
      - series: 'corrmamba_request_duration_seconds_bucket{job="corrmamba",endpoint="/pose",status="200",le="1.0"}'
        values: '0x30'
      - series: 'corrmamba_request_duration_seconds_bucket{job="corrmamba",endpoint="/pose",status="200",le="2.5"}'
        values: '0+10x30'
      - series: 'corrmamba_request_duration_seconds_bucket{job="corrmamba",endpoint="/pose",status="200",le="+Inf"}'
        values: '0+10x30'
    alert_rule_test:
      - eval_time: 20m
        alertname: CorrMambaHighP99Latency
        exp_alerts:
          - exp_labels: {severity: warning, job: corrmamba, endpoint: /filter}
            exp_annotations:
              summary: "CorrMamba /filter p99 latency is 2.485s"
              description: "p99 over 5 minutes has been above its objective for 10 minutes; check queue wait and CPU."

  # Deadline misses at 2 % of traffic; queue wait p95 of about 0.5 s; untrained weights.
  - interval: 1m
    input_series:
      - series: 'corrmamba_request_duration_seconds_count{job="corrmamba",endpoint="/filter",status="200"}'
        values: '0+98x30'
      - series: 'corrmamba_request_duration_seconds_count{job="corrmamba",endpoint="/filter",status="504"}'
        values: '0+2x30'
      - series: 'corrmamba_rejections_total{job="corrmamba",reason="deadline"}'
        values: '0+2x30'
      - series: 'corrmamba_queue_wait_seconds_bucket{job="corrmamba",le="0.25"}'
        values: '0x30'
      - series: 'corrmamba_queue_wait_seconds_bucket{job="corrmamba",le="0.5"}'
        values: '0+100x30'
      - series: 'corrmamba_queue_wait_seconds_bucket{job="corrmamba",le="+Inf"}'
        values: '0+100x30'
      - series: 'corrmamba_model_info{job="corrmamba",version="0.1.0",scan_impl="cpp",dtype="fp32",trained="false"}'
        values: '1x30'
    alert_rule_test:
      - eval_time: 20m
        alertname: CorrMambaRejections
        exp_alerts:
          - exp_labels: {severity: warning, job: corrmamba, reason: deadline}
            exp_annotations:
              summary: "CorrMamba rejects 2% of requests (deadline)"
              description: "deadline: requests expired while queued; shutting_down/not_ready: traffic reached draining or cold pods."
      - eval_time: 20m
        alertname: CorrMambaQueueSaturated
        exp_alerts:
          - exp_labels: {severity: warning, job: corrmamba}
            exp_annotations:
              summary: "CorrMamba p95 queue wait is 487.5ms"
              description: "Requests wait for the model worker; the HPA should be adding pods (check maxReplicas)."
      - eval_time: 20m
        alertname: CorrMambaUntrainedWeights
        exp_alerts:
          - exp_labels: {severity: warning, job: corrmamba, version: 0.1.0}
            exp_annotations:
              summary: "CorrMamba serves untrained weights (version 0.1.0)"
              description: "The image was built without trained weights in model/weights/; predictions are meaningless."
