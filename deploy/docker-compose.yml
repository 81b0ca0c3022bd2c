# The pmg service with Prometheus (scraping it, with the alert rules) and
# Grafana (with the pmg dashboard provisioned).
#
#   docker compose -f deploy/docker-compose.yml up --build
#   # tiny test bundle instead of the default model:
#   PMG_BUNDLE_DIR=models/bundles/tiny docker compose -f deploy/docker-compose.yml up --build
#
# Then: the API on http://localhost:8080 (gRPC on localhost:50051),
# Prometheus on http://localhost:9090 (Alerts tab), Grafana on
# http://localhost:3000 (dashboard "pmg: motion generation service";
# anonymous viewing, admin password from GRAFANA_ADMIN_PASSWORD).
name: pmg

services:
  pmg:
    build:
      context: ..
      dockerfile: Dockerfile
      args:
        BUNDLE: ${PMG_BUNDLE_DIR:-models/bundles/default}
    image: pmg:${PMG_IMAGE_TAG:-0.1.0}
    environment:
      PMG_QUEUE_CAPACITY: "64"
      PMG_MAX_BATCH: "8"
      PMG_REQUEST_TIMEOUT: "300"
      PMG_DRAIN_TIMEOUT: "30"
      PMG_LOG_FORMAT: json
      RUST_LOG: info
    ports:
      - "8080:8080"
      - "50051:50051"
    # Longer than PMG_DRAIN_TIMEOUT, so in-flight requests finish on `down`.
    stop_grace_period: 40s
    read_only: true
    tmpfs:
      - /tmp
    cap_drop:
      - ALL
    security_opt:
      - no-new-privileges:true
    restart: unless-stopped

  prometheus:
    image: prom/prometheus:v2.55.1
    command:
      - --config.file=/etc/prometheus/prometheus.yml
      - --storage.tsdb.path=/prometheus
      - --storage.tsdb.retention.time=7d
    volumes:
      - ./prometheus:/etc/prometheus:ro
      - prometheus-data:/prometheus
    ports:
      - "9090:9090"
    depends_on:
      - pmg
    restart: unless-stopped

  grafana:
    image: grafana/grafana:11.5.2
    environment:
      GF_SECURITY_ADMIN_PASSWORD: ${GRAFANA_ADMIN_PASSWORD:-admin}
      GF_AUTH_ANONYMOUS_ENABLED: "true"
      GF_AUTH_ANONYMOUS_ORG_ROLE: Viewer
      GF_DASHBOARDS_DEFAULT_HOME_DASHBOARD_PATH: /etc/grafana/dashboards/pmg.json
    volumes:
      - ./grafana/provisioning:/etc/grafana/provisioning:ro
      - ./grafana/dashboards:/etc/grafana/dashboards:ro
      - grafana-data:/var/lib/grafana
    ports:
      - "3000:3000"
    depends_on:
      - prometheus
    restart: unless-stopped

volumes:
  prometheus-data:
  grafana-data:
