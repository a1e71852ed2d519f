# Standalone Prometheus (no Operator) scraping CorrMamba pods in Kubernetes. With the Operator use
# deploy/k8s/servicemonitor.yaml instead; both yield the `namespace` and `pod` labels the HPA adapter needs.
global:
  scrape_interval: 15s
  evaluation_interval: 15s
  external_labels:
    service: corrmamba

rule_files:
  - alerts.yml

scrape_configs:
  - job_name: corrmamba
    metrics_path: /metrics
    scrape_timeout: 10s
    kubernetes_sd_configs:
      - role: pod
    relabel_configs:
      # Only CorrMamba pods, only their `http` port.
      - source_labels: [__meta_kubernetes_pod_label_app_kubernetes_io_name]
        regex: corrmamba
        action: keep
      - source_labels: [__meta_kubernetes_pod_container_port_name]
        regex: http
        action: keep
      - source_labels: [__meta_kubernetes_namespace]
        target_label: namespace
      - source_labels: [__meta_kubernetes_pod_name]
        target_label: pod
      - source_labels: [__meta_kubernetes_pod_node_name]
        target_label: node
