apiVersion: v1
kind: Namespace
metadata:
  name: drama
  labels:
    # the pods meet the restricted Pod Security Standard (non-root, no privilege escalation, no capabilities)
    pod-security.kubernetes.io/enforce: restricted
