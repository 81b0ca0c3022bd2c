# Grafana dashboard provider: loads every dashboard JSON under the mounted
# folder (deploy/grafana/dashboards, mounted at /etc/grafana/dashboards by
# deploy/docker-compose.yml).
apiVersion: 1

providers:
  - name: pmg
    orgId: 1
    folder: pmg
    type: file
    disableDeletion: false
    allowUiUpdates: true
    updateIntervalSeconds: 30
    options:
      path: /etc/grafana/dashboards
      foldersFromFilesStructure: false
