# Headless: Envoy resolves every ready pod's address from it and builds its hash ring.
apiVersion: v1
kind: Service
metadata:
  name: vla-serve-pods
  labels:
    app.kubernetes.io/name: vla-serve
spec:
  clusterIP: None
  selector:
    app.kubernetes.io/name: vla-serve
  ports:
    - name: http
      port: 8000
      targetPort: http
    - name: grpc
      port: 50051
      targetPort: grpc
---
# What clients connect to: Envoy, which routes each session to its pod.
apiVersion: v1
kind: Service
metadata:
  name: vla-serve
  labels:
    app.kubernetes.io/name: vla-serve-router
spec:
  selector:
    app.kubernetes.io/name: vla-serve-router
  ports:
    - name: http
      port: 8000
      targetPort: 8000
    - name: grpc
      port: 50051
      targetPort: 50051
