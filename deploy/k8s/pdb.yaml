apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: corrmamba
  labels:
    app.kubernetes.io/name: corrmamba
spec:
  # With the HPA's minimum of 2 replicas a node drain can take at most one pod at a time.
  maxUnavailable: 1
  # A pod that is running but not ready (crash-looping, stuck loading) serves nothing: let a drain evict it
  # instead of blocking the node drain on it.
  unhealthyPodEvictionPolicy: AlwaysAllow
  selector:
    matchLabels:
      app.kubernetes.io/name: corrmamba
