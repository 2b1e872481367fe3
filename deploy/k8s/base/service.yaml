# One Service for both surfaces. gRPC over a ClusterIP balances per connection: clients that want per-request
# balancing use the headless Service (service-headless.yaml) with client-side round robin.
apiVersion: v1
kind: Service
metadata:
  name: drama-planner
spec:
  type: ClusterIP
  selector:
    app.kubernetes.io/name: drama-planner
  ports:
    - name: http
      port: 8080
      targetPort: http
      protocol: TCP
    - name: grpc
      port: 50051
      targetPort: grpc
      protocol: TCP
      appProtocol: kubernetes.io/h2c
