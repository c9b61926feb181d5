# Values for the prometheus-adapter Helm chart (prometheus-community/prometheus-adapter):
# serves vla_inflight_requests, scraped from every pod by k8s/podmonitor.yaml, to the
# custom metrics API (custom.metrics.k8s.io), per pod, for k8s/hpa.yaml.
#
#   helm repo add prometheus-community https://prometheus-community.github.io/helm-charts
#   helm install prometheus-adapter prometheus-community/prometheus-adapter \
#       -n monitoring -f deploy/prometheus/adapter-values.yaml
#   kubectl get --raw "/apis/custom.metrics.k8s.io/v1beta1/namespaces/default/pods/*/vla_inflight_requests"
#
# Set prometheus.url to your Prometheus (this is kube-prometheus-stack's service).
prometheus:
  url: http://kube-prometheus-stack-prometheus.monitoring.svc
  port: 9090
rules:
  default: false
  custom:
    # The Prometheus Operator labels each scraped series with the pod's namespace and
    # name, which the adapter maps onto the pod the HPA asks about.
    - seriesQuery: 'vla_inflight_requests{namespace!="",pod!=""}'
      resources:
        overrides:
          namespace: { resource: namespace }
          pod: { resource: pod }
      name:
        matches: ^vla_inflight_requests$
        as: vla_inflight_requests
      # A gauge: its value now, summed over the pod's series (there is one).
      metricsQuery: sum(<<.Series>>{<<.LabelMatchers>>}) by (<<.GroupBy>>)
