#!/usr/bin/env bash
# Start, stop or check the scale-out services on loopback: a Prefect server and an MLflow
# tracking server sized for a small machine. The embedded default needs neither; point hostpg
# at them with HOSTPG_PREFECT_API_URL / HOSTPG_MLFLOW_TRACKING_URI (printed by `start`).
#   deploy/local_services.sh start|stop|status
set -euo pipefail
cd "$(dirname "$0")/.."
HOME_DIR=${HOSTPG_HOME:-.hostpg}
RUN_DIR="$HOME_DIR/services"
PREFECT_PORT=${PREFECT_PORT:-4200}
MLFLOW_PORT=${MLFLOW_PORT:-5000}
BIN=.venv/bin
mkdir -p "$RUN_DIR"

start() {
  export PREFECT_HOME="$HOME_DIR/prefect" PREFECT_SERVER_ANALYTICS_ENABLED=false
  nohup "$BIN/prefect" server start --host 127.0.0.1 --port "$PREFECT_PORT" >"$RUN_DIR/prefect.log" 2>&1 &
  echo $! >"$RUN_DIR/prefect.pid"
  # One worker and no job runner: 2 processes (~0.6 GB) instead of 16 (~4 GB).
  MLFLOW_SERVER_ENABLE_JOB_EXECUTION=false nohup "$BIN/mlflow" server --host 127.0.0.1 --port "$MLFLOW_PORT" \
    --workers 1 --backend-store-uri "sqlite:///$(realpath "$HOME_DIR")/mlflow.db" \
    --artifacts-destination "$(realpath "$HOME_DIR")/mlartifacts" >"$RUN_DIR/mlflow.log" 2>&1 &
  echo $! >"$RUN_DIR/mlflow.pid"
  for _ in $(seq 60); do
    if curl -sf "http://127.0.0.1:$PREFECT_PORT/api/health" >/dev/null && curl -sf "http://127.0.0.1:$MLFLOW_PORT/health" >/dev/null; then
      echo "export HOSTPG_PREFECT_API_URL=http://127.0.0.1:$PREFECT_PORT/api"
      echo "export HOSTPG_MLFLOW_TRACKING_URI=http://127.0.0.1:$MLFLOW_PORT"
      return 0
    fi
    sleep 1
  done
  echo "services did not become healthy; see $RUN_DIR/*.log" >&2
  return 1
}

stop() {
  for svc in prefect mlflow; do
    if [ -f "$RUN_DIR/$svc.pid" ]; then
      kill -- "$(cat "$RUN_DIR/$svc.pid")" 2>/dev/null || true
      rm -f "$RUN_DIR/$svc.pid"
    fi
  done
}

status() {
  curl -sf "http://127.0.0.1:$PREFECT_PORT/api/health" >/dev/null && echo "prefect: up" || echo "prefect: down"
  curl -sf "http://127.0.0.1:$MLFLOW_PORT/health" >/dev/null && echo "mlflow: up" || echo "mlflow: down"
}

case "${1:-status}" in
  start) start ;; stop) stop ;; status) status ;;
  *) echo "usage: $0 start|stop|status" >&2; exit 2 ;;
esac
