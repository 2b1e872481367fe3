# prometheus-adapter rules (its `rules:` config, e.g. the Helm chart's `rules.custom`) that serve the planner's
# own gauges through the custom metrics API, per pod, under their Prometheus names: what the HorizontalPodAutoscaler
# (../base/hpa.yaml) reads. The series carry `namespace` and `pod` labels from the scrape (the ServiceMonitor, or
# the plain scrape config beside this file). Each query first takes one value per pod (and planner), so a pod
# scraped twice (a ServiceMonitor and an annotation-driven job in one Prometheus) is not counted twice.
rules:
  # Requests waiting in the batch queue, summed over the pod's planners.
  - seriesQuery: 'drama_queue_depth{namespace!="",pod!=""}'
    resources:
      overrides:
        namespace: {resource: "namespace"}
        pod: {resource: "pod"}
    name:
      matches: "^drama_queue_depth$"
      as: "drama_queue_depth"
    metricsQuery: 'sum by (<<.GroupBy>>) (max by (namespace, pod, planner) (<<.Series>>{<<.LabelMatchers>>}))'
  # Requests admitted and not yet answered.
  - seriesQuery: 'drama_inflight_requests{namespace!="",pod!=""}'
    resources:
      overrides:
        namespace: {resource: "namespace"}
        pod: {resource: "pod"}
    name:
      matches: "^drama_inflight_requests$"
      as: "drama_inflight_requests"
    metricsQuery: 'max by (<<.GroupBy>>) (<<.Series>>{<<.LabelMatchers>>})'
