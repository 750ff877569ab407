# Grafana dashboard provider for deploy/compose.yaml (profile monitoring): loads the dashboards of
# deploy/grafana/dashboards/ (mounted read-only at /etc/grafana/dashboards) into the folder "oilpipe".
apiVersion: 1
providers:
  - name: oilpipe
    folder: oilpipe
    type: file
    disableDeletion: true
    allowUiUpdates: false
    updateIntervalSeconds: 30
    options:
      path: /etc/grafana/dashboards
      foldersFromFilesStructure: false
