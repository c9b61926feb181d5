# Scales on requests in flight per pod: vla_inflight_requests, a gauge each pod serves on
# /metrics. It reaches the HPA through the custom metrics API, which needs, beside the
# metrics-server of resource metrics: the Prometheus Operator scraping the pods
# (podmonitor.yaml) and prometheus-adapter with the rule in
# ../prometheus/adapter-values.yaml. Without them the HPA reports
# "unable to get metric vla_inflight_requests" and keeps the replica count. Scaling moves
# sessions: each moved session restarts cold once on its new pod.
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: vla-serve
spec:
  scaleTargetRef:
    apiVersion: apps/v1
    kind: Deployment
    name: vla-serve
  minReplicas: 2
  maxReplicas: 16
  metrics:
    - type: Pods
      pods:
        metric:
          name: vla_inflight_requests
        target:
          type: AverageValue
          averageValue: "2"
  behavior:
    scaleDown:
      stabilizationWindowSeconds: 300
