# For the Prometheus Operator: scrape every planner pod behind the Service.
apiVersion: monitoring.coreos.com/v1
kind: ServiceMonitor
metadata:
  name: drama-planner
spec:
  selector:
    matchLabels:
      app.kubernetes.io/name: drama-planner
  endpoints:
    - port: http
      path: /metrics
      interval: 10s
      scrapeTimeout: 5s
