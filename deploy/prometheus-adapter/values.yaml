# Helm values for the prometheus-community/prometheus-adapter chart: the custom-metrics rules behind the
# HPA's Pods metrics (deploy/k8s/hpa.yaml). `rules.custom` is added to the chart's standard rules; an adapter
# started with only these rules (--config) would lose the standard ones, and with them any resource metrics
# the adapter serves.
#
#   helm upgrade --install prometheus-adapter prometheus-community/prometheus-adapter \
#     -n monitoring -f deploy/prometheus-adapter/values.yaml --set prometheus.url=http://prometheus.monitoring.svc
#
# Series carry `namespace` and `pod` labels from the ServiceMonitor (or deploy/prometheus/prometheus.yml).
rules:
  default: true
  custom:
    # Seconds of model compute per second on the pod's single model worker, over 1 minute (0 = idle, 1 = busy).
    - seriesQuery: 'corrmamba_batch_compute_seconds_sum{namespace!="",pod!=""}'
      resources:
        overrides:
          namespace: {resource: "namespace"}
          pod: {resource: "pod"}
      name:
        matches: "^corrmamba_batch_compute_seconds_sum$"
        as: "corrmamba_model_busy_ratio"
      metricsQuery: >-
        sum(rate(corrmamba_batch_compute_seconds_sum{<<.LabelMatchers>>}[1m])) by (<<.GroupBy>>)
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
