# Per-request load balancing for clients that keep connections open (HTTP keep-alive, HTTP/2). Behind the
# ClusterIP Service, kube-proxy balances connections, not requests: a long-lived client stays on the pod it
# first reached, so new pods get no share of its load and a rollout's old pods keep it until they drain.
# An L7 proxy (any Gateway API implementation, e.g. Envoy Gateway or Istio) balances each request instead.
# Not in deploy/k8s's kustomization: it needs a Gateway (here `inference-gateway`) that your cluster provides.
#
#   kubectl apply -n NAMESPACE -f deploy/gateway/httproute.yaml
apiVersion: gateway.networking.k8s.io/v1
kind: HTTPRoute
metadata:
  name: corrmamba
  labels:
    app.kubernetes.io/name: corrmamba
spec:
  parentRefs:
    - name: inference-gateway
  rules:
    - matches:
        - path:
            type: PathPrefix
            value: /filter
        - path:
            type: PathPrefix
            value: /pose
        - path:
            type: PathPrefix
            value: /v1/model
      backendRefs:
        - name: corrmamba
          port: 80
      # Longer than the default 10 s queueing deadline plus a /pose estimate, so the server answers first
      # (504 with a reason) instead of the proxy.
      timeouts:
        request: 30s
