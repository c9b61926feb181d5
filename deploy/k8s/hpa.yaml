# Scales on requests in flight per pod (vla_inflight_requests, exposed to the custom
# metrics API by prometheus-adapter). Scaling moves sessions: each moved session restarts
# cold once on its new pod.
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
