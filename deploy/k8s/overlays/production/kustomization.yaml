# A production overlay: its own namespace and image, bigger pods (two workers of four threads), and an
# autoscaler range to match. `kubectl apply -k deploy/k8s/overlays/production`
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
namespace: drama
bases:
  - ../../base
resources:
  - namespace.yaml
images:
  - name: drama-planner
    newName: registry.example.internal/drama-planner
    newTag: "0.1.0"
patchesStrategicMerge:
  - deployment-patch.yaml
  - hpa-patch.yaml
