# Scales on two load signals that grow in proportion to the load a pod carries, plus CPU as a backstop; the
# HPA acts on whichever asks for the most replicas (desired = ceil(current x value / target)).
# The Pods metrics are served by prometheus-adapter with the rules in deploy/prometheus-adapter/values.yaml.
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
    # Model-worker busyness: seconds of batch compute per second on the pod's single model thread (0..1).
    # At 0.7 a pod still absorbs a 40 % burst before requests queue behind whole batches. Queue wait is not
    # used here: it grows without bound once a pod saturates, so any burst would jump to maxReplicas.
    - type: Pods
      pods:
        metric:
          name: corrmamba_model_busy_ratio
        target:
          type: AverageValue
          averageValue: 700m
    # Concurrency per pod (queued + computing + pose estimation): reacts to slow /pose traffic, which the
    # model worker does not see. 16 = one full batch (max_batch_requests) computing and one waiting.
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
          averageUtilization: 80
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
      selectPolicy: Max
      policies:
        - type: Pods
          value: 1
          periodSeconds: 60
        - type: Percent
          value: 25
          periodSeconds: 60
