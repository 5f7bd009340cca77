# Prefect deployments of hostpg's flows, run by a process worker on the `hostpg-process` pool.
#
# Run from the repository root (entrypoints are relative to the directory `prefect deploy` runs
# in), with the environment `deploy/services.sh up` prints:
#
#   eval "$(deploy/services.sh up)"            # PREFECT_API_URL, HOSTPG_* ...
#   export HOSTPG_REPO=$PWD
#   .venv/bin/prefect work-pool create hostpg-process --type process   # once
#   .venv/bin/prefect --no-prompt deploy --all --prefect-file deploy/prefect.yaml
#   .venv/bin/prefect worker start --pool hostpg-process
#
# `{{ $VAR }}` is filled from the environment at deploy time. The worker runs each flow in a
# subprocess that inherits the worker's environment (HOSTPG_HOME, HOSTPG_RAY_ADDRESS,
# HOSTPG_MLFLOW_TRACKING_URI ...), so start the worker in the same environment.
name: hostpg
prefect-version: 3.9.4

# The code is already on the worker's machine (or the shared volume): nothing to build or push.
build: null
push: null
pull:
  - prefect.deployments.steps.set_working_directory:
      directory: "{{ $HOSTPG_REPO }}"

definitions:
  work_pool: &hostpg_pool
    name: hostpg-process
    work_queue_name: default
    job_variables: {}

deployments:
  - name: process-capture
    description: One capture through HOST -> PGO -> ICP -> HOPG (Ray) -> export -> quality.
    entrypoint: flows/process.py:process_capture
    # capture_id has no default: `prefect deployment run process-capture/process-capture -p capture_id=ID`
    parameters:
      model: champion
      profile: cpu
    work_pool: *hostpg_pool

  - name: process-batch
    description: Every pending capture (no successful run yet); HOPG jobs in parallel on Ray.
    entrypoint: flows/process.py:process_batch
    parameters:
      capture_ids: pending
      profile: cpu
    work_pool: *hostpg_pool
    concurrency_limit: 1  # two batches over the same pending set would process it twice

  - name: watch-landing
    description: Scan the landing folder; ingest and process complete new capture folders.
    entrypoint: flows/landing.py:watch_landing
    parameters:
      directory: "{{ $HOSTPG_HOME }}/landing"
    schedules:
      - interval: 60
    # A scan that is still processing a capture when the next one is due: skip the new one.
    concurrency_limit:
      limit: 1
      collision_strategy: CANCEL_NEW
    work_pool: *hostpg_pool

  - name: retrain-host
    description: Fine-tune HOST on HOPG pseudo-labels; promote to champion only if validation improves.
    entrypoint: flows/retrain.py:retrain_host
    schedules:
      - cron: "0 2 * * 0"  # Sundays 02:00, when no batch is expected
        timezone: UTC
    concurrency_limit: 1
    work_pool: *hostpg_pool
