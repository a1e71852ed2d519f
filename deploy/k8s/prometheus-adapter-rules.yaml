# prometheus-adapter custom-metrics rules for the HPA's Pods metrics (apply in the adapter's namespace and point
# the adapter's --config at config.yaml, or paste `rules` into the Helm chart's `rules.custom`).
# Series carry `namespace` and `pod` labels from the ServiceMonitor (or from deploy/prometheus/prometheus.yml).
apiVersion: v1
kind: ConfigMap
metadata:
  name: prometheus-adapter-corrmamba
  namespace: monitoring
  labels:
    app.kubernetes.io/name: prometheus-adapter
    app.kubernetes.io/part-of: corrmamba
data:
  config.yaml: |
    rules:
      # Mean time an admitted request waited in the batcher queue, per pod, over 2 minutes.
      # clamp_min keeps an idle pod at 0 instead of NaN (0/0), which the HPA would drop.
      - seriesQuery: 'corrmamba_queue_wait_seconds_count{namespace!="",pod!=""}'
        resources:
          overrides:
            namespace: {resource: "namespace"}
            pod: {resource: "pod"}
        name:
          matches: "^corrmamba_queue_wait_seconds_count$"
          as: "corrmamba_queue_wait_seconds_mean"
        metricsQuery: >-
          sum(rate(corrmamba_queue_wait_seconds_sum{<<.LabelMatchers>>}[2m])) by (<<.GroupBy>>)
          / clamp_min(sum(rate(corrmamba_queue_wait_seconds_count{<<.LabelMatchers>>}[2m])) by (<<.GroupBy>>), 1e-9)
      # Requests being handled (queued, computing, or in pose estimation), per pod, smoothed over 1 minute.
      - seriesQuery: 'corrmamba_in_flight_requests{namespace!="",pod!=""}'
        resources:
          overrides:
            namespace: {resource: "namespace"}
            pod: {resource: "pod"}
        name:
          matches: "^corrmamba_in_flight_requests$"
          as: "corrmamba_in_flight_requests"
        metricsQuery: >-
          sum(avg_over_time(corrmamba_in_flight_requests{<<.LabelMatchers>>}[1m])) by (<<.GroupBy>>)
