# A Prometheus datasource for the vla-serve dashboard; point url at your server.
apiVersion: 1
datasources:
  - name: Prometheus
    type: prometheus
    access: proxy
    url: http://localhost:9090
    isDefault: true
