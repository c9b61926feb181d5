# Loads every dashboard JSON in the mounted folder (deploy/grafana).
apiVersion: 1
providers:
  - name: vla-serve
    folder: vla-serve
    type: file
    disableDeletion: false
    options:
      path: /var/lib/grafana/dashboards/vla-serve
