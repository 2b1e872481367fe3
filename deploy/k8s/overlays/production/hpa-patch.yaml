apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: drama-planner
spec:
  minReplicas: 3
  maxReplicas: 30
