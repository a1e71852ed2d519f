# For the Prometheus Operator (kube-prometheus-stack). Its `release` label must match the Prometheus
# resource's serviceMonitorSelector; adjust it to your install.
apiVersion: monitoring.coreos.com/v1
kind: ServiceMonitor
metadata:
  name: corrmamba
  labels:
    app.kubernetes.io/name: corrmamba
    release: kube-prometheus-stack
spec:
  selector:
    matchLabels:
      app.kubernetes.io/name: corrmamba
  endpoints:
    - port: http
      path: /metrics
      interval: 15s
      scrapeTimeout: 10s
