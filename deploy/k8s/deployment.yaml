apiVersion: apps/v1
kind: Deployment
metadata:
  name: corrmamba
  labels:
    app.kubernetes.io/name: corrmamba
    app.kubernetes.io/component: correspondence-filter
spec:
  # No `replicas`: the HPA owns the count, and a `replicas` here would reset a scaled-out Deployment to that
  # value on every `kubectl apply -k`. Without it a new Deployment starts at 1 until the HPA raises it to its
  # minimum.
  revisionHistoryLimit: 5
  # A new pod must stay ready this long before the rollout moves on: catches pods that pass /readyz once and
  # then crash under their first traffic.
  minReadySeconds: 10
  # A rollout that has not progressed in 10 minutes is marked failed (`kubectl rollout status` exits non-zero).
  progressDeadlineSeconds: 600
  selector:
    matchLabels:
      app.kubernetes.io/name: corrmamba
  strategy:
    type: RollingUpdate
    rollingUpdate:
      # Never drop below the current capacity while a new pod loads and warms up its model.
      maxUnavailable: 0
      maxSurge: 1
  template:
    metadata:
      labels:
        app.kubernetes.io/name: corrmamba
        app.kubernetes.io/component: correspondence-filter
    spec:
      serviceAccountName: corrmamba
      automountServiceAccountToken: false
      # Shutdown: preStop sleep (10 s), then SIGTERM: open connections and the batcher share one drain budget,
      # CORRMAMBA_DRAIN_TIMEOUT_S (25 s; request deadlines are capped to it): 10 + 25 = 35 s < 45 s.
      terminationGracePeriodSeconds: 45
      # The kernel is built for x86-64 (AVX2 / AVX-512); an arm64 node would pull an image that cannot start.
      nodeSelector:
        kubernetes.io/arch: amd64
      # Nodes with AMX-BF16 run a forward several times faster than AVX2-only ones (docs/model.md, "CPUs without
      # AVX-512"), so they are preferred where Node Feature Discovery labels them; any amd64 node still serves.
      # Without NFD no node carries the label and the preference changes nothing.
      affinity:
        nodeAffinity:
          preferredDuringSchedulingIgnoredDuringExecution:
            - weight: 100
              preference:
                matchExpressions:
                  - key: feature.node.kubernetes.io/cpu-cpuid.AMXBF16
                    operator: In
                    values: ["true"]
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      topologySpreadConstraints:
        # One zone or one node going down takes out as few replicas as possible.
        - maxSkew: 1
          topologyKey: topology.kubernetes.io/zone
          whenUnsatisfiable: ScheduleAnyway
          labelSelector:
            matchLabels:
              app.kubernetes.io/name: corrmamba
        - maxSkew: 1
          topologyKey: kubernetes.io/hostname
          whenUnsatisfiable: ScheduleAnyway
          labelSelector:
            matchLabels:
              app.kubernetes.io/name: corrmamba
      containers:
        - name: corrmamba
          image: corrmamba:0.1.0
          imagePullPolicy: IfNotPresent
          ports:
            - name: http
              containerPort: 8000
              protocol: TCP
          env:
            - name: CORRMAMBA_HOST
              value: 0.0.0.0
            - name: CORRMAMBA_PORT
              value: "8000"
            # Torch intra-op threads = the CPU request, rounded up to whole cores by divisor 1. The request,
            # not the limit: with no CPU limit the downward API would report the node's whole capacity.
            - name: CORRMAMBA_THREADS
              valueFrom:
                resourceFieldRef:
                  containerName: corrmamba
                  resource: requests.cpu
                  divisor: "1"
            - name: OMP_NUM_THREADS
              valueFrom:
                resourceFieldRef:
                  containerName: corrmamba
                  resource: requests.cpu
                  divisor: "1"
            - name: CORRMAMBA_DRAIN_TIMEOUT_S
              value: "25"
          resources:
            # requests == limits: Guaranteed QoS, so the static CPU manager can pin whole cores for torch.
            # Memory: peak RSS 0.85 GiB measured with a request at the N limit (8192); 2x headroom.
            requests:
              cpu: "2"
              memory: 2Gi
            limits:
              cpu: "2"
              memory: 2Gi
          startupProbe:
            # /readyz: 200 only once the model is loaded and warmed. A load that hangs fails this probe after
            # 30 x 5 s = 150 s and the kubelet restarts the container (/healthz would say 200 while loading).
            httpGet:
              path: /readyz
              port: http
            periodSeconds: 5
            timeoutSeconds: 3
            failureThreshold: 30
          livenessProbe:
            httpGet:
              path: /healthz
              port: http
            periodSeconds: 10
            timeoutSeconds: 3
            failureThreshold: 3
          readinessProbe:
            # Not ready until the model is loaded and warmed, and again while draining.
            httpGet:
              path: /readyz
              port: http
            periodSeconds: 5
            timeoutSeconds: 3
            failureThreshold: 2
          lifecycle:
            preStop:
              # Keep serving while endpoints controllers and kube-proxy drop this pod, then SIGTERM drains.
              exec:
                command: ["sleep", "10"]
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            # HOME and MPLCONFIGDIR point here (image ENV): the only path the process writes.
            - name: tmp
              mountPath: /tmp
      volumes:
        - name: tmp
          emptyDir:
            sizeLimit: 256Mi
