# Ingress only to the http port (clients, Prometheus, the gateway; kubelet probes are not subject to it).
# No egress at all: the service loads its weights from the image and calls nothing.
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: corrmamba
  labels:
    app.kubernetes.io/name: corrmamba
spec:
  podSelector:
    matchLabels:
      app.kubernetes.io/name: corrmamba
  policyTypes: ["Ingress", "Egress"]
  ingress:
    - ports:
        - port: http
          protocol: TCP
  egress: []
