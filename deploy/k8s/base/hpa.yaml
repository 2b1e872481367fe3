# Scales on how busy the planners are, per pod, as prometheus-adapter serves the service's own gauges through
# the custom metrics API (../prometheus/adapter-rules.yaml): requests waiting in the batch queue and requests
# admitted but not answered. CPU is no signal here: a pod's CPU is saturated by one batch at any load.
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: drama-planner
spec:
  scaleTargetRef:
    apiVersion: apps/v1
    kind: Deployment
    name: drama-planner
  minReplicas: 2
  maxReplicas: 10
  metrics:
    - type: Pods
      pods:
        metric:
          name: drama_queue_depth
        target:
          type: AverageValue
          averageValue: "4"
    - type: Pods
      pods:
        metric:
          name: drama_inflight_requests
        target:
          type: AverageValue
          averageValue: "16"
  behavior:
    scaleUp:
      stabilizationWindowSeconds: 0
      policies:
        - type: Pods
          value: 2
          periodSeconds: 30
    scaleDown:
      stabilizationWindowSeconds: 300
      policies:
        - type: Pods
          value: 1
          periodSeconds: 60
