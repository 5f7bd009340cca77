#!/usr/bin/env bash
# Start, stop or check hostpg's scale-out services on loopback: a Prefect server, an MLflow
# tracking server and a Ray head node (Ray's ports also listen on the host's other addresses,
# guarded by Ray's token authentication). The embedded default needs none of them; `up` prints the
# `export ...` lines that point hostpg (and the prefect/ray CLIs) at them:
#
#   eval "$(deploy/services.sh up)"     # start all three, wait until healthy, print exports
#   deploy/services.sh status           # one line per service; exit 1 if any is down
#   deploy/services.sh down             # stop all three and wait until every process is gone
#
# Data lives under $HOSTPG_HOME (default ./.hostpg, resolved against the current directory
# like storage/settings.py does); logs, PID files and URLs under $HOSTPG_HOME/services/.
# Ports: HOSTPG_PREFECT_PORT (4200), HOSTPG_MLFLOW_PORT (5000), HOSTPG_RAY_PORT (6379).
# Ray: HOSTPG_RAY_CPUS (all cores), HOSTPG_RAY_GPUS (autodetected), HOSTPG_RAY_START_ARGS
# (extra `ray start` flags, e.g. fixed ports when two heads share a host).
# HOSTPG_SERVICES: which to start and check (default "prefect mlflow ray"; on a Ray cluster's
# head, whose Ray is started by `ray up`, use "prefect mlflow"). HOSTPG_SERVICES_TIMEOUT: seconds
# `up` waits for health (120). HOSTPG_BIN: where prefect/mlflow/ray are (default: repo .venv/bin).
#
# Each service starts as its own session (setsid), so `down` can find every process it spawned
# (Prefect's and MLflow's web workers, Ray's raylet/GCS/agents/workers) by session id and stop
# exactly those. `ray stop` is not used: it kills every Ray process on the machine, including
# other users' and other HOSTPG_HOMEs'.
set -euo pipefail

REPO=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
HOME_DIR=$(realpath -m "${HOSTPG_HOME:-.hostpg}")
export HOSTPG_HOME=$HOME_DIR  # absolute, for the services and Ray's workers
RUN_DIR=$HOME_DIR/services
HOST=127.0.0.1
PREFECT_PORT=${HOSTPG_PREFECT_PORT:-4200}
MLFLOW_PORT=${HOSTPG_MLFLOW_PORT:-5000}
RAY_PORT=${HOSTPG_RAY_PORT:-6379}
RAY_CPUS=${HOSTPG_RAY_CPUS:-$(nproc)}
TIMEOUT=${HOSTPG_SERVICES_TIMEOUT:-120}
BIN=${HOSTPG_BIN:-$REPO/.venv/bin}
read -ra SERVICES <<<"${HOSTPG_SERVICES:-prefect mlflow ray}"
for name in "${SERVICES[@]}"; do
  case $name in prefect | mlflow | ray) ;; *) echo "services: error: unknown service '$name' in HOSTPG_SERVICES" >&2; exit 2 ;; esac
done
# Ray's unix sockets live under its temp dir and socket paths are limited to 107 bytes, so the
# temp dir is a short symlink in /tmp pointing at $RUN_DIR/ray (logs stay with the others).
RAY_LINK=/tmp/hostpg-ray-$(id -u)-$RAY_PORT
# Ray 2.61 requires token authentication by default: one token per data root, owner-only; Ray
# reads it from RAY_AUTH_TOKEN_PATH (passed to each ray command, printed by `up` for clients).
RAY_TOKEN=$RUN_DIR/ray-auth-token

log() { echo "services: $*" >&2; }
wanted() { [[ " ${SERVICES[*]} " == *" $1 "* ]]; }
die() { log "error: $*"; exit 1; }

# ---- process bookkeeping -------------------------------------------------------------------
pid_of() { [ -f "$RUN_DIR/$1.pid" ] && cat "$RUN_DIR/$1.pid" || true; }
url_of() { [ -f "$RUN_DIR/$1.url" ] && cat "$RUN_DIR/$1.url" || true; }
# Every process still in the session led by $1 (the leader may already be gone).
session_pids() { ps -eo pid=,sid= | awk -v s="$1" '$2 == s { print $1 }'; }
# True if the session recorded for service $1 still has processes. A leader that is alive but
# runs something else is a recycled PID (a stale PID file, e.g. after a container restart).
running() {
  local pid; pid=$(pid_of "$1")
  [ -n "$pid" ] && [ -n "$(session_pids "$pid")" ] || return 1
  [ ! -r "/proc/$pid/cmdline" ] || tr '\0' ' ' <"/proc/$pid/cmdline" | grep -- "$1" >/dev/null
}

health() { # service -> 0 if it answers
  local url; url=$(url_of "$1"); [ -n "$url" ] || return 1
  case $1 in
    prefect) curl -sf --max-time 5 "$url/health" >/dev/null ;;
    mlflow) curl -sf --max-time 5 "$url/health" >/dev/null ;;
    # `ray status` costs a Python start-up (seconds of CPU), so poll it only once the GCS port
    # is open and the raylet socket exists. It exits 0 even before the node registered;
    # "Active:" appears once it has (grep without -q: -q + pipefail would fail on SIGPIPE).
    ray) ! port_free "${url##*:}" && [ -S "$(cat "$RUN_DIR/ray.link" 2>/dev/null)/session_latest/sockets/raylet" ] &&
      RAY_AUTH_TOKEN_PATH=$RAY_TOKEN timeout 30 "$BIN/ray" status --address "$url" 2>/dev/null |
      grep '^Active:' >/dev/null ;;
  esac
}

port_free() { ! (exec 3<>"/dev/tcp/$HOST/$1") 2>/dev/null; }

port_of() { case $1 in prefect) echo "$PREFECT_PORT" ;; mlflow) echo "$MLFLOW_PORT" ;; ray) echo "$RAY_PORT" ;; esac; }

check_port() { # service: fail before starting anything if its port is taken
  port_free "$(port_of "$1")" || die "$1: port $(port_of "$1") on $HOST is already in use (set HOSTPG_${1^^}_PORT)"
}

launch() { # service url command... : start command in a new session, record PID and URL
  local name=$1 url=$2; shift 2
  check_port "$name"
  rm -f "$RUN_DIR/$name.pid"
  # The inner shell writes its own PID after setsid made it the session leader, then execs.
  # shellcheck disable=SC2016  # $$ and $@ are the inner shell's
  setsid bash -c 'echo $$ >"$0"; exec "$@"' "$RUN_DIR/$name.pid" "$@" >"$RUN_DIR/$name.log" 2>&1 </dev/null &
  for _ in $(seq 50); do [ -s "$RUN_DIR/$name.pid" ] && break; sleep 0.1; done
  [ -s "$RUN_DIR/$name.pid" ] || die "$name: did not start; see $RUN_DIR/$name.log"
  echo "$url" >"$RUN_DIR/$name.url"
  STARTED+=("$name")
  log "$name: started (pid $(pid_of "$name"), log $RUN_DIR/$name.log)"
}

stop_one() { # service: SIGTERM, wait, then SIGKILL whatever is left of its session
  local name=$1 pid left=()
  pid=$(pid_of "$name")
  if running "$name"; then
    if [ "$name" = ray ]; then
      kill -TERM "$pid" 2>/dev/null || true  # `ray start --block` drains, then stops its children
    else
      kill -TERM -- "-$pid" 2>/dev/null || true  # the whole group: web server and its workers
    fi
    for _ in $(seq 150); do [ -z "$(session_pids "$pid")" ] && break; sleep 0.2; done
    mapfile -t left < <(session_pids "$pid")
    if [ "${#left[@]}" -gt 0 ]; then
      log "$name: still running after 30 s, killing: ${left[*]}"
      kill -KILL "${left[@]}" 2>/dev/null || true
      for _ in $(seq 50); do [ -z "$(session_pids "$pid")" ] && break; sleep 0.1; done
      mapfile -t left < <(session_pids "$pid")
      [ "${#left[@]}" -eq 0 ] || { log "$name: could not stop ${left[*]}"; return 1; }
    fi
    log "$name: stopped"
  fi
  rm -f "$RUN_DIR/$name.pid" "$RUN_DIR/$name.url"
  if [ "$name" = ray ] && [ -f "$RUN_DIR/ray.link" ]; then
    rm -f "$(cat "$RUN_DIR/ray.link")" "$RUN_DIR/ray.link"
  fi
}

# ---- commands ------------------------------------------------------------------------------
rollback() { # `up` failed or was interrupted: stop what this invocation started
  local rc=$?
  trap - EXIT INT TERM
  if [ "$rc" -ne 0 ] && [ "${#STARTED[@]}" -gt 0 ]; then
    log "up $([ "$rc" -ge 128 ] && echo interrupted || echo failed); stopping ${STARTED[*]}"
    for name in "${STARTED[@]}"; do stop_one "$name" || true; done
  fi
  exit "$rc"
}

up() {
  local name
  for exe in "${SERVICES[@]}"; do
    [ -x "$BIN/$exe" ] || die "$BIN/$exe not found: run 'make setup' or set HOSTPG_BIN"
  done
  for name in "${SERVICES[@]}"; do running "$name" || check_port "$name"; done
  mkdir -p "$RUN_DIR/ray"
  STARTED=()
  trap rollback EXIT
  trap 'exit 130' INT TERM

  if ! wanted prefect; then :; elif running prefect; then log "prefect: already running (pid $(pid_of prefect))"; else
    # Its own PREFECT_HOME (database, UI build) so it never shares SQLite with the embedded
    # ephemeral API under $HOSTPG_HOME/prefect; a stray PREFECT_API_URL must not leak in.
    launch prefect "http://$HOST:$PREFECT_PORT/api" env -u PREFECT_API_URL \
      PREFECT_HOME="$HOME_DIR/prefect-server" PREFECT_SERVER_ANALYTICS_ENABLED=false \
      "$BIN/prefect" server start --host "$HOST" --port "$PREFECT_PORT"
  fi

  if ! wanted mlflow; then :; elif running mlflow; then log "mlflow: already running (pid $(pid_of mlflow))"; else
    # Same SQLite file as the embedded default, so runs and the model registry (champion
    # alias) carry over. One web worker and no job runner: 2 processes (~0.6 GB), not 16 (~4 GB).
    launch mlflow "http://$HOST:$MLFLOW_PORT" env MLFLOW_SERVER_ENABLE_JOB_EXECUTION=false \
      "$BIN/mlflow" server --host "$HOST" --port "$MLFLOW_PORT" --workers 1 \
      --backend-store-uri "sqlite:///$HOME_DIR/mlflow.db" --artifacts-destination "$HOME_DIR/mlartifacts"
  fi

  if ! wanted ray; then :; elif running ray; then log "ray: already running (pid $(pid_of ray))"; else
    [ -s "$RAY_TOKEN" ] || (umask 077 && od -An -tx1 -N32 /dev/urandom | tr -d ' \n' >"$RAY_TOKEN")
    if [ -e "$RAY_LINK" ] && [ ! -L "$RAY_LINK" ]; then
      die "ray: $RAY_LINK exists and is not hostpg's symlink; remove it or set HOSTPG_RAY_PORT"
    fi
    ln -sfn "$RUN_DIR/ray" "$RAY_LINK" && echo "$RAY_LINK" >"$RUN_DIR/ray.link"
    local gpus=()
    [ -n "${HOSTPG_RAY_GPUS:-}" ] && gpus=(--num-gpus "$HOSTPG_RAY_GPUS")
    # --block keeps `ray start` as the session leader, so SIGTERM to it drains and stops the node.
    # Ray cannot be confined to loopback (it swaps 127.0.0.1 for the host's routable IP and its
    # GCS listens on all interfaces); the token above is what keeps other hosts out.
    # shellcheck disable=SC2086  # HOSTPG_RAY_START_ARGS is a list of flags
    launch ray "$HOST:$RAY_PORT" env RAY_AUTH_TOKEN_PATH="$RAY_TOKEN" RAY_USAGE_STATS_ENABLED=0 \
      "$BIN/ray" start --head --block \
      --port "$RAY_PORT" --num-cpus "$RAY_CPUS" "${gpus[@]}" --include-dashboard=false \
      --disable-usage-stats --temp-dir "$RAY_LINK" ${HOSTPG_RAY_START_ARGS:-}
  fi

  local start=$SECONDS pending=("${SERVICES[@]}") waiting
  while [ "${#pending[@]}" -gt 0 ]; do
    waiting=()
    for name in "${pending[@]}"; do
      running "$name" || die "$name: exited during startup; last log lines:
$(tail -n 15 "$RUN_DIR/$name.log" 2>/dev/null)"
      if health "$name"; then log "$name: healthy after $((SECONDS - start)) s"; else waiting+=("$name"); fi
    done
    pending=("${waiting[@]}")
    [ "${#pending[@]}" -eq 0 ] && break
    [ $((SECONDS - start)) -lt "$TIMEOUT" ] || die "not healthy after ${TIMEOUT}s: ${pending[*]}; see $RUN_DIR/*.log"
    sleep 1
  done
  trap - EXIT INT TERM

  {
    echo "export HOSTPG_HOME=$HOME_DIR"
    # PREFECT_API_URL too: the prefect CLI (deploy, worker) reads it, not HOSTPG_*.
    if wanted prefect; then
      echo "export HOSTPG_PREFECT_API_URL=$(url_of prefect)"
      echo "export PREFECT_API_URL=$(url_of prefect)"
    fi
    if wanted mlflow; then echo "export HOSTPG_MLFLOW_TRACKING_URI=$(url_of mlflow)"; fi
    if wanted ray; then
      echo "export HOSTPG_RAY_ADDRESS=$(url_of ray)"
      echo "export RAY_AUTH_TOKEN_PATH=$RAY_TOKEN"
    fi
  } >"$RUN_DIR/env"
  log "all services healthy (exports also in $RUN_DIR/env)"
  cat "$RUN_DIR/env"
}

down() {
  local rc=0 name
  # All three whatever HOSTPG_SERVICES says; Ray first, its workers may still use the others.
  for name in ray mlflow prefect; do stop_one "$name" || rc=1; done
  rm -f "$RUN_DIR/env"
  return "$rc"
}

status() {
  local rc=0 name
  for name in "${SERVICES[@]}"; do
    if running "$name" && health "$name"; then
      echo "$name: up pid=$(pid_of "$name") url=$(url_of "$name")"
    elif running "$name"; then
      echo "$name: down (pid $(pid_of "$name") running but not answering at $(url_of "$name"))"; rc=1
    else
      echo "$name: down"; rc=1
    fi
  done
  return "$rc"
}

case "${1:-}" in
  up) up ;;
  down) down ;;
  status) status ;;
  *) echo "usage: $0 up|down|status" >&2; exit 2 ;;
esac
