#!/usr/bin/env bash
# Checks the monitoring files: Prometheus config and alert rules (promtool),
# the alert rules' unit tests, and that the Grafana dashboard and the alerts
# use only metrics the service exports (deploy/check_dashboard.py, against
# server/src/metrics.rs, or against a /metrics text given as $1 or
# $PMG_METRICS_TEXT: a file or an http:// URL).
# Installs promtool (Debian package `prometheus`) when it is absent.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"

if ! command -v promtool >/dev/null 2>&1; then
  echo "deploy/check.sh: installing promtool (Debian package prometheus)" >&2
  if [ "$(id -u)" -eq 0 ]; then sudo=""; else sudo="sudo"; fi
  export DEBIAN_FRONTEND=noninteractive
  $sudo apt-get update -qq >&2
  $sudo apt-get install -y -qq --no-install-recommends prometheus >&2
  # The package's service must not run on a build machine; promtool is all
  # that is needed. (Without systemd nothing was started in the first place.)
  if command -v systemctl >/dev/null 2>&1 && systemctl is-active --quiet prometheus 2>/dev/null; then
    $sudo systemctl stop prometheus || true
  fi
fi
promtool --version 2>&1 | head -n 1

echo "== promtool check config"
promtool check config deploy/prometheus/prometheus.yml
echo "== promtool check rules"
promtool check rules deploy/prometheus/alerts.yml
echo "== promtool test rules"
promtool test rules deploy/prometheus/alerts_test.yml

echo "== dashboard checker tests"
python3 -m unittest discover -s deploy -p "test_*.py" 2>&1

echo "== dashboard and alerts against the exported metrics"
metrics="${1:-${PMG_METRICS_TEXT:-}}"
if [ -n "$metrics" ]; then
  python3 deploy/check_dashboard.py --metrics "$metrics"
else
  python3 deploy/check_dashboard.py
fi

echo "== JSON and provisioning files parse"
python3 - <<'PY'
import json, sys
d = json.load(open("deploy/grafana/dashboards/pmg.json"))
ids = [p["id"] for p in d["panels"]]
assert len(ids) == len(set(ids)), "panel ids must be unique"
assert d["uid"] == "pmg-service"
print(f"dashboard {d['uid']}: {len(ids)} panels")
PY
echo "deploy/check.sh: all checks passed"
