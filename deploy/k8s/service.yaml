apiVersion: v1
kind: Service
metadata:
  name: pmg
  labels:
    app.kubernetes.io/name: pmg
spec:
  type: ClusterIP
  selector:
    app.kubernetes.io/name: pmg
  ports:
    - name: http
      port: 8080
      targetPort: http
      protocol: TCP
    - name: grpc
      port: 50051
      targetPort: grpc
      protocol: TCP
      # gRPC is HTTP/2: meshes and gateways pick the protocol from this.
      appProtocol: grpc
