# Grafana datasource for deploy/compose.yaml (profile monitoring): the Prometheus of the same compose
# project. The dashboard deploy/grafana/dashboards/oilpipe.json refers to it by its uid.
apiVersion: 1
datasources:
  - name: Prometheus
    uid: prometheus
    type: prometheus
    access: proxy
    url: http://prometheus:9090
    isDefault: true
    editable: false
    jsonData:
      timeInterval: 10s   # the scrape interval of deploy/prometheus.yml
