apiVersion: 1
providers:
  - name: cddm
    folder: cddm
    type: file
    options:
      path: /var/lib/grafana/dashboards
