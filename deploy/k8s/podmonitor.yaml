# For the Prometheus Operator: scrapes /metrics on every pod's HTTP port.
apiVersion: monitoring.coreos.com/v1
kind: PodMonitor
metadata:
  name: vla-serve
  labels:
    app.kubernetes.io/name: vla-serve
spec:
  selector:
    matchLabels:
      app.kubernetes.io/name: vla-serve
  podMetricsEndpoints:
    - port: http
      path: /metrics
      interval: 5s
