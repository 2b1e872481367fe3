# Two model workers of four threads each (8 cores for the model, matched by the CPU request and by
# --cpu-threads), a longer drain for a fleet's connection pools, and the grace period that covers it.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: drama-planner
spec:
  template:
    spec:
      # drain grace 10 s + shutdown timeout 20 s, plus margin
      terminationGracePeriodSeconds: 40
      containers:
        - name: planner
          args:
            - serve
            - --http-addr=0.0.0.0:8080
            - --grpc-addr=0.0.0.0:50051
            - --workers=2
            - --threads-per-worker=4
            - --cpu-threads=8
            - --max-batch-size=8
            - --max-queue-size=128
            - --drain-grace-ms=10000
            - --shutdown-timeout-ms=20000
            - --log-json
          resources:
            requests:
              cpu: "8"
              memory: 6Gi
            limits:
              cpu: "8"
              memory: 8Gi
