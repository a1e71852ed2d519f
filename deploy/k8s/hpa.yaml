# Scales on how long requests wait for the model worker (the batcher's queue), on requests in flight, and on
# CPU. The first two are Pods metrics served by prometheus-adapter (rules: prometheus-adapter-rules.yaml);
# the HPA acts on whichever asks for the most replicas.
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: corrmamba
  labels:
    app.kubernetes.io/name: corrmamba
spec:
  scaleTargetRef:
    apiVersion: apps/v1
    kind: Deployment
    name: corrmamba
  minReplicas: 2
  maxReplicas: 12
  metrics:
    # Mean queue wait over the adapter's window. A batch forms within a few ms when a pod keeps up; a mean of
    # 50 ms means requests queue behind whole batches, i.e. the single model worker is saturated.
    - type: Pods
      pods:
        metric:
          name: corrmamba_queue_wait_seconds_mean
        target:
          type: AverageValue
          averageValue: 50m
    # Concurrency per pod. Reacts before the rate window of the queue-wait mean fills.
    - type: Pods
      pods:
        metric:
          name: corrmamba_in_flight_requests
        target:
          type: AverageValue
          averageValue: "16"
    - type: Resource
      resource:
        name: cpu
        target:
          type: Utilization
          averageUtilization: 75
  behavior:
    scaleUp:
      # New pods need a minute to load and warm up: add capacity eagerly.
      stabilizationWindowSeconds: 0
      selectPolicy: Max
      policies:
        - type: Percent
          value: 100
          periodSeconds: 30
        - type: Pods
          value: 2
          periodSeconds: 30
    scaleDown:
      stabilizationWindowSeconds: 300
      selectPolicy: Min
      policies:
        - type: Pods
          value: 1
          periodSeconds: 60
