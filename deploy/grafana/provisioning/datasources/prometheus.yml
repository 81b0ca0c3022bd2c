# Grafana data source provisioning: the Prometheus of deploy/docker-compose.yml.
# The dashboard refers to this data source by its uid "prometheus" (as the
# default of its "datasource" variable).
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
      timeInterval: 15s
