"""deploy/: the service script end to end, and the deployment configs.

`test_services_up_run_flow_down` starts real Prefect, MLflow and Ray servers on free loopback
ports (the expensive part: ~40 s of its ~65 s on 2 busy cores), runs a real flow against them from
a separate process (as a user's shell would after `eval "$(deploy/services.sh up)"`), reads the
results back through each server's own API, and checks that `down` leaves no process behind.
Skip it with `-k "not up_run_flow_down"`; the config checks take a second.
"""

from __future__ import annotations

import importlib
import json
import os
import re
import shutil
import socket
import subprocess
import sys
import textwrap
import time
import urllib.request
from pathlib import Path

import pytest
import yaml
from prefect import Flow

from conftest import make_landing

REPO = Path(__file__).resolve().parents[1]
SCRIPT = REPO / "deploy" / "services.sh"

pytestmark = pytest.mark.skipif(
    not sys.platform.startswith("linux") or not all(shutil.which(t) for t in ("setsid", "curl", "bash")),
    reason="deploy/services.sh needs Linux with setsid and curl")

# Runs in a fresh interpreter with only the exported URLs: configure() must come before Prefect.
CLIENT = textwrap.dedent("""
    import json, os, sys
    from flows.runtime import configure, ray_init
    settings = configure()
    from flows.ingest import ingest_capture
    from storage.tracking import mlflow_run

    state = ingest_capture(sys.argv[1], capture_id="svc", return_state=True)
    summary = state.result()
    with mlflow_run("services-check", run_name="services-check", settings=settings) as tracker:
        tracker.log_metrics({"answer": 42.0})
    ray = ray_init(settings)

    @ray.remote(num_cpus=0)
    def where(x):
        return x + 1, os.environ.get("HOSTPG_HOME")

    answer, worker_home = ray.get(where.remote(41), timeout=120)
    nodes = [n["NodeManagerAddress"] for n in ray.nodes() if n["Alive"]]
    ray.shutdown()
    print("RESULT " + json.dumps({
        "flow_run_id": str(state.state_details.flow_run_id), "capture": summary["capture_id"],
        "mlflow_run_id": tracker.run_id, "ray": answer, "worker_home": worker_home, "nodes": nodes}))
""")


def _free_ports(n: int) -> list[int]:
    socks = [socket.socket() for _ in range(n)]
    try:
        for s in socks:
            s.bind(("127.0.0.1", 0))
        return [s.getsockname()[1] for s in socks]
    finally:
        for s in socks:
            s.close()


def _post_json(url: str, body: dict) -> object:
    request = urllib.request.Request(url, data=json.dumps(body).encode(), method="POST",
                                     headers={"Content-Type": "application/json"})
    with urllib.request.urlopen(request, timeout=30) as response:
        return json.load(response)


def _get_json(url: str) -> object:
    with urllib.request.urlopen(url, timeout=30) as response:
        return json.load(response)


def _leftovers(home: Path, ports: list[int], sessions: set[int]) -> list[str]:
    """Processes that still belong to the services: by session id, command line or environment.

    Ray's agents and workers (``ray::IDLE``) name neither the data root nor a port in their
    command line, but they inherit HOSTPG_HOME and stay in the session `up` created.
    """
    port_re = re.compile(r"(?<!\d)(" + "|".join(map(str, ports)) + r")(?!\d)")
    found = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit() or int(entry.name) == os.getpid():
            continue
        try:
            args = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
            sid = int((entry / "stat").read_text().rsplit(")", 1)[1].split()[3])
            try:
                environ = (entry / "environ").read_bytes().split(b"\0")
            except PermissionError:
                environ = []
        except (FileNotFoundError, ProcessLookupError, IndexError, ValueError):
            continue  # exited while we looked
        if (sid in sessions or str(home) in args or port_re.search(args)
                or f"HOSTPG_HOME={home}".encode() in environ):
            found.append(f"{entry.name} sid={sid}: {args[:200]}")
    return found


def test_services_up_run_flow_down(tmp_path: Path) -> None:
    t0 = time.monotonic()
    home = tmp_path / "home"
    prefect_port, mlflow_port, ray_port = ports = _free_ports(3)
    env = {k: v for k, v in os.environ.items()
           if not k.startswith(("HOSTPG_", "PREFECT_", "MLFLOW_", "RAY_"))}
    env.update(HOSTPG_HOME=str(home), HOSTPG_PREFECT_PORT=str(prefect_port),
               HOSTPG_MLFLOW_PORT=str(mlflow_port), HOSTPG_RAY_PORT=str(ray_port),
               HOSTPG_RAY_CPUS="1", HOSTPG_DEVICE="cpu",
               PREFECT_SERVER_UI_ENABLED="false",  # the UI build is not needed for an API check
               HOME=str(tmp_path / "user-home"))  # nothing may rely on, or write to, the real ~

    def services(command: str, timeout: float = 180) -> subprocess.CompletedProcess:
        # nice: services and clients yield the CPU to whatever else runs on the machine.
        return subprocess.run(["nice", "-n", "10", "bash", str(SCRIPT), command], env=env, cwd=tmp_path,
                              capture_output=True, text=True, timeout=timeout)

    landing, _, _ = make_landing(tmp_path / "landing", n_views=4, n_frames=3)
    sessions: set[int] = set()
    t_up = t_client = None
    try:
        started = services("up")
        assert started.returncode == 0, started.stderr
        exports = dict(re.findall(r"^export (\w+)=(.*)$", started.stdout, re.M))
        assert exports["HOSTPG_PREFECT_API_URL"] == f"http://127.0.0.1:{prefect_port}/api"
        assert exports["HOSTPG_MLFLOW_TRACKING_URI"] == f"http://127.0.0.1:{mlflow_port}"
        assert exports["HOSTPG_RAY_ADDRESS"] == f"127.0.0.1:{ray_port}"
        sessions = {int(p.read_text()) for p in (home / "services").glob("*.pid")}
        assert len(sessions) == 3
        t_up = time.monotonic()

        status = services("status")
        assert status.returncode == 0, status.stdout + status.stderr
        assert [line.split(":")[0] for line in status.stdout.splitlines() if ": up pid=" in line] == [
            "prefect", "mlflow", "ray"]

        client_env = {**env, **exports}
        client = subprocess.run(["nice", "-n", "10", sys.executable, "-c", CLIENT, str(landing)],
                                env=client_env, cwd=tmp_path, capture_output=True, text=True, timeout=240)
        assert client.returncode == 0, client.stdout[-3000:] + client.stderr[-3000:]
        result = json.loads(client.stdout.split("RESULT ", 1)[1])
        t_client = time.monotonic()

        # Prefect: the flow run is recorded by the server, finished.
        runs = _post_json(f"{exports['HOSTPG_PREFECT_API_URL']}/flow_runs/filter",
                          {"flow_runs": {"id": {"any_": [result["flow_run_id"]]}}})
        assert [(r["id"], r["state_type"]) for r in runs] == [(result["flow_run_id"], "COMPLETED")]
        assert result["capture"] == "svc" and (home / "captures" / "svc.zarr").is_dir()
        # MLflow: the metric is stored by the server (read over its REST API, not the client).
        run = _get_json(f"{exports['HOSTPG_MLFLOW_TRACKING_URI']}/api/2.0/mlflow/runs/get"
                        f"?run_id={result['mlflow_run_id']}")
        assert {m["key"]: m["value"] for m in run["run"]["data"]["metrics"]} == {"answer": 42.0}
        # Ray: the task ran on the started head (one node), with the data root passed through.
        assert result["ray"] == 42 and len(result["nodes"]) == 1
        assert result["worker_home"] == str(home)
    finally:
        t_down = time.monotonic()
        stopped = services("down", timeout=120)
        print(f"timings: up {(t_up or t_down) - t0:.1f} s, "
              f"client {(t_client or t_down) - (t_up or t_down):.1f} s, down {time.monotonic() - t_down:.1f} s")
    assert stopped.returncode == 0, stopped.stderr
    assert _leftovers(home, ports, sessions) == []
    assert not list((home / "services").glob("*.pid"))
    assert not Path(f"/tmp/hostpg-ray-{os.getuid()}-{ray_port}").exists()
    again = services("down")  # idempotent
    assert again.returncode == 0, again.stderr
    assert services("status").returncode != 0
    assert not (tmp_path / "user-home" / ".ray").exists()  # the token came from RAY_AUTH_TOKEN_PATH


def test_deploy_configs() -> None:
    """prefect.yaml, the Ray cluster config and the KubeRay manifest say what the README says."""
    prefect = yaml.safe_load((REPO / "deploy" / "prefect.yaml").read_text())
    deployments = {d["name"]: d for d in prefect["deployments"]}
    assert list(deployments) == ["process-capture", "process-batch", "watch-landing", "retrain-host"]
    entrypoints = {name: d["entrypoint"] for name, d in deployments.items()}
    assert entrypoints == {"process-capture": "flows/process.py:process_capture",
                           "process-batch": "flows/process.py:process_batch",
                           "watch-landing": "flows/landing.py:watch_landing",
                           "retrain-host": "flows/retrain.py:retrain_host"}
    for entrypoint in entrypoints.values():
        path, function = entrypoint.split(":")
        assert re.fullmatch(r"[\w/]+\.py", path) and function.isidentifier()
        module = importlib.import_module(path[:-3].replace("/", "."))
        assert isinstance(getattr(module, function), Flow), entrypoint
    assert {d["work_pool"]["name"] for d in deployments.values()} == {"hostpg-process"}
    assert deployments["watch-landing"]["schedules"] == [{"interval": 60}]
    assert deployments["watch-landing"]["parameters"] == {"directory": "{{ $HOSTPG_HOME }}/landing"}
    assert "cron" in deployments["retrain-host"]["schedules"][0]
    pull = prefect["pull"][0]["prefect.deployments.steps.set_working_directory"]
    assert pull == {"directory": "{{ $HOSTPG_REPO }}"}

    from ray.autoscaler._private.util import prepare_config, validate_config

    cluster = prepare_config(yaml.safe_load((REPO / "deploy" / "ray-cluster.yaml").read_text()))
    validate_config(cluster)  # Ray's own schema check of a launcher config
    types = cluster["available_node_types"]
    assert types[cluster["head_node_type"]]["resources"]["GPU"] == 0
    assert [t["resources"].get("GPU") for n, t in types.items() if n != cluster["head_node_type"]] == [1]

    objects = {(d["kind"], d["metadata"]["name"]): d
               for d in yaml.safe_load_all((REPO / "deploy" / "kuberay-raycluster.yaml").read_text())}
    assert objects["PersistentVolumeClaim", "hostpg-data"]["spec"]["accessModes"] == ["ReadWriteMany"]
    spec = objects["RayCluster", "hostpg"]["spec"]
    (gpu_group,) = spec["workerGroupSpecs"]
    worker = gpu_group["template"]["spec"]["containers"][0]
    assert worker["resources"]["limits"]["nvidia.com/gpu"] == 1
    for pod in (spec["headGroupSpec"]["template"]["spec"], gpu_group["template"]["spec"]):
        claims = {v["persistentVolumeClaim"]["claimName"] for v in pod["volumes"] if "persistentVolumeClaim" in v}
        assert "hostpg-data" in claims
        for container in pod["containers"]:
            env = {e["name"]: e.get("value") for e in container["env"]}
            assert env["HOSTPG_HOME"] == "/data/hostpg" and "RAY_AUTH_TOKEN" in env
