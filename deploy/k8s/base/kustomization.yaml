# The base: one namespace-agnostic planner deployment with its Services, disruption budget, autoscaler and
# ServiceMonitor. `kubectl apply -k deploy/k8s/base` (or an overlay). The keys (commonLabels, bases,
# patchesStrategicMerge) are the ones every kustomize since kubectl 1.14 reads; kustomize v5 warns that they are
# deprecated and builds the same objects.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
commonLabels:
  app.kubernetes.io/name: drama-planner
  app.kubernetes.io/part-of: drama
resources:
  - deployment.yaml
  - service.yaml
  - service-headless.yaml
  - pdb.yaml
  - hpa.yaml
  - servicemonitor.yaml
