# The planner pods. Configuration is on the command line (the same flags as `drama serve --help`), so that
# tests/deploy.rs can parse it with the binary's own parser and check the values that must agree with it.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: drama-planner
spec:
  # no `replicas`: the HorizontalPodAutoscaler owns the count (hpa.yaml, at least 2), and an apply must not
  # reset it
  revisionHistoryLimit: 5
  strategy:
    type: RollingUpdate
    rollingUpdate:
      maxUnavailable: 0
      maxSurge: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: drama-planner
  template:
    metadata:
      labels:
        app.kubernetes.io/name: drama-planner
      annotations:
        # for the plain Prometheus scrape config (../prometheus/scrape-config.yaml)
        prometheus.io/scrape: "true"
        prometheus.io/port: "8080"
        prometheus.io/path: /metrics
    spec:
      # drain grace (readiness off, still accepting) + shutdown timeout (answer what was admitted), plus margin
      terminationGracePeriodSeconds: 35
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
              app.kubernetes.io/name: drama-planner
      containers:
        - name: planner
          image: drama-planner:latest
          imagePullPolicy: IfNotPresent
          args:
            - serve
            - --http-addr=0.0.0.0:8080
            - --grpc-addr=0.0.0.0:50051
            - --workers=1
            - --threads-per-worker=2
            - --cpu-threads=2
            - --max-batch-size=8
            - --max-queue-size=64
            - --drain-grace-ms=5000
            - --shutdown-timeout-ms=20000
            - --log-json
          env:
            - name: RUST_LOG
              value: info
          ports:
            - name: http
              containerPort: 8080
              protocol: TCP
            - name: grpc
              containerPort: 50051
              protocol: TCP
          # the model loads and runs its warm-up batch before the ports open: up to 5 minutes
          startupProbe:
            httpGet:
              path: /healthz
              port: http
            periodSeconds: 5
            timeoutSeconds: 3
            failureThreshold: 60
          # a pod busy with a batch still answers its probes from the reactor; the timeouts leave room for a
          # saturated node
          readinessProbe:
            httpGet:
              path: /readyz
              port: http
            periodSeconds: 5
            timeoutSeconds: 3
            failureThreshold: 2
          livenessProbe:
            httpGet:
              path: /healthz
              port: http
            periodSeconds: 10
            timeoutSeconds: 3
            failureThreshold: 3
          # CPU: workers x threads per worker for the model, matched by --cpu-threads for decoding and scoring
          # on the same cores (the service warns when workers x threads exceed the cores it sees).
          # Memory: peak RSS 2.1 GiB (fp32) under a 4x overload soak with the full model (README, "Overload").
          resources:
            requests:
              cpu: "2"
              memory: 3Gi
            limits:
              cpu: "2"
              memory: 4Gi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            privileged: false
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: tmp
              mountPath: /tmp
      volumes:
        - name: tmp
          emptyDir:
            sizeLimit: 64Mi
