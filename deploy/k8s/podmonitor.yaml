# Scrapes /metrics on every pod's HTTP port. A PodMonitor is a custom resource of the
# Prometheus Operator (monitoring.coreos.com/v1; installed with it, e.g. by the
# kube-prometheus-stack Helm chart): without the operator this file is refused
# ("no matches for kind PodMonitor"), and the HPA has no metric. The operator's
# Prometheus picks PodMonitors by label: kube-prometheus-stack's selects
# `release: <its Helm release>`, set below for a release named kube-prometheus-stack
# (or install it with prometheus.prometheusSpec.podMonitorSelectorNilUsesHelmValues=false
# to take every PodMonitor). The scraped series carry `namespace` and `pod` labels, which
# prometheus-adapter maps onto pods (../prometheus/adapter-values.yaml).
apiVersion: monitoring.coreos.com/v1
kind: PodMonitor
metadata:
  name: vla-serve
  labels:
    app.kubernetes.io/name: vla-serve
    release: kube-prometheus-stack
spec:
  selector:
    matchLabels:
      app.kubernetes.io/name: vla-serve
  podMetricsEndpoints:
    - port: http
      path: /metrics
      interval: 5s
