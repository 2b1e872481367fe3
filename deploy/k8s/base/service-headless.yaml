# The pods' own addresses in DNS, for client-side gRPC load balancing
# (e.g. grpc-go's "dns:///drama-planner-headless:50051" with round_robin). Only ready pods are listed.
apiVersion: v1
kind: Service
metadata:
  name: drama-planner-headless
spec:
  clusterIP: None
  publishNotReadyAddresses: false
  selector:
    app.kubernetes.io/name: drama-planner
  ports:
    - name: grpc
      port: 50051
      targetPort: grpc
      protocol: TCP
      appProtocol: kubernetes.io/h2c
