apiVersion: apps/v1
kind: Deployment
metadata:
  name: corrmamba
  labels:
    app.kubernetes.io/name: corrmamba
    app.kubernetes.io/component: correspondence-filter
spec:
  # The HPA owns the replica count; this is only the initial size.
  replicas: 2
  revisionHistoryLimit: 5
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
      # > preStop sleep (10 s) + CORRMAMBA_DRAIN_TIMEOUT_S (20 s): admitted requests are answered before SIGKILL.
      terminationGracePeriodSeconds: 45
      automountServiceAccountToken: false
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      topologySpreadConstraints:
        - maxSkew: 1
          topologyKey: kubernetes.io/hostname
          whenUnsatisfiable: ScheduleAnyway
          labelSelector:
            matchLabels:
              app.kubernetes.io/name: corrmamba
      initContainers:
        # torch's extension loader writes a lock file next to the prebuilt kernel, which a read-only root
        # filesystem forbids (the service would fall back to the slow reference scan). Copy the kernel the
        # image built into a writable emptyDir, keeping timestamps so ninja sees it up to date: no rebuild.
        - name: kernel-cache
          image: corrmamba:0.1.0
          imagePullPolicy: IfNotPresent
          command: ["cp", "-R", "--preserve=mode,timestamps", "/opt/corrmamba/ext/.", "/kernel-cache/"]
          resources:
            requests:
              cpu: 100m
              memory: 64Mi
            limits:
              cpu: "1"
              memory: 128Mi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: kernel-cache
              mountPath: /kernel-cache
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
            # Torch intra-op threads = the CPU limit (resourceFieldRef rounds up to whole cores with divisor 1);
            # more threads than the cgroup quota only adds throttling.
            - name: CORRMAMBA_THREADS
              valueFrom:
                resourceFieldRef:
                  containerName: corrmamba
                  resource: limits.cpu
                  divisor: "1"
            - name: OMP_NUM_THREADS
              valueFrom:
                resourceFieldRef:
                  containerName: corrmamba
                  resource: limits.cpu
                  divisor: "1"
            - name: CORRMAMBA_DRAIN_TIMEOUT_S
              value: "20"
            # matplotlib and friends want a writable config/cache dir; the root filesystem is read-only.
            - name: HOME
              value: /tmp
            - name: MPLCONFIGDIR
              value: /tmp/matplotlib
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
            # Model load + kernel load + warm-up; up to 150 s before liveness takes over.
            httpGet:
              path: /healthz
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
            - name: tmp
              mountPath: /tmp
            # Shadows the image's copy with the writable one the init container filled (same path as the
            # image's CORRMAMBA_EXT_DIR).
            - name: kernel-cache
              mountPath: /opt/corrmamba/ext
      volumes:
        - name: tmp
          emptyDir:
            sizeLimit: 256Mi
        - name: kernel-cache
          emptyDir:
            sizeLimit: 256Mi
