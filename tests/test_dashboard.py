"""The operators' dashboard and the batch report, in a real browser (Debian's chromium).

The data root is written by hand (batch record, manifest rows, asset runs with thumbnails and
quality checks, two tiny synthetic captures for object names): no pipeline runs. It holds two
succeeded sequences, a failed one (its reason contains HTML), a running one whose capture is
missing from the store, and a queued one. Outside the batch, real ingest stored one landing folder
(pending) and refused another (its calibration says -5 fps), and one capture is processed alone
(`hostpg run`), its HOPG job at step 12 of 60.
"""

from __future__ import annotations

import http.client
import json
import os
from datetime import datetime, timedelta, timezone
from pathlib import Path
from typing import Any, Iterator

import cv2
import numpy as np
import pytest

from flows.dashboard import make_app, make_server, write_report
from flows.dashboard import render as dashboard_render
from storage.asset_store import AssetStore
from storage.batches import BatchRecord
from storage.capture_store import CaptureStore
from storage.manifest import Manifest
from storage.settings import get_settings
from tasks.hopg_progress import HopgProgress, ProgressWriter, progress_file_of
from tasks.ingest import IngestError, ingest_capture
from tasks.synth.capture import SynthConfig, write_synthetic_capture

from conftest import make_landing

CHROMIUM = Path("/usr/bin/chromium")
DOCS = Path(__file__).resolve().parents[1] / "docs"
BATCH = "demo-batch"
REASON = "held-out PSNR 9.1 dB < 20.0 dB <script>alert(1)</script>"
PREFECT_API = "http://prefect.example:4200/api"
MLFLOW_URI = "http://mlflow.example:5000"
FLOW_RUN = "0b6c1e2a-flow-run"
SECRET = "TOP-SECRET-OUTSIDE-HOME"


# ---- the fake data root ---------------------------------------------------------------------------
def _png(path: Path, hue: int) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    y, x = np.mgrid[0:48, 0:64]
    hsv = np.stack([np.full_like(x, hue), 80 + 2 * x, 120 + 2 * y], -1).astype(np.uint8)
    image = cv2.cvtColor(hsv, cv2.COLOR_HSV2BGR)
    cv2.circle(image, (32, 24), 12, (255, 255, 255), -1)
    cv2.imwrite(str(path), image)


def _run(assets: AssetStore, cid: str, run_id: str, states: dict[str, str], timings: dict[str, float],
         thumbs: tuple[str, ...] = ("thumb_input", "thumb_render", "thumb_mesh"),
         checks: list[dict[str, Any]] | None = None, metrics: dict[str, float] | None = None,
         success: bool | None = None, reason: str | None = None) -> None:
    run = assets.create_run(cid, run_id, model_version="host-test-1")
    export = run.path.parent / f"{run_id}.files" / "export"
    exports = {}
    for i, name in enumerate(thumbs):
        _png(export / f"{name}.png", 30 * i + 20)
        exports[name] = f"{run_id}.files/export/{name}.png"
    if thumbs:
        (export / "preview.mp4").write_bytes(b"\x00\x00\x00\x18ftypmp42" + bytes(200))
        exports["preview_mp4"] = f"{run_id}.files/export/preview.mp4"
    run.group.attrs.update({"pipeline_states": states, "pipeline_timings": timings, "exports": exports,
                            "metrics": metrics or {}, "success": success, "failure_reason": reason})
    if checks is not None:
        with run.write_stage("quality") as group:
            group.attrs.update({"checks": checks, "success": success, "reason": reason})


def _check(name: str, value: float, threshold: float, passed: bool, comparison: str = ">=") -> dict[str, Any]:
    return {"name": name, "value": value, "threshold": threshold, "passed": passed, "kind": "self",
            "comparison": comparison, "message": f"{name} {value} {comparison if passed else '!'} {threshold}"}


ALL_DONE = {s: "succeeded" for s in ("host_inference", "pose_graph", "icp", "hopg", "export", "quality")}
TIMINGS = {"host_inference": 1.5, "pose_graph": 0.4, "icp": 2.25, "hopg": 61.0, "export": 3.0, "quality": 0.5}
GOOD = {"quality.heldout_psnr_db": 24.31, "quality.mask_iou": 0.912, "quality.object_rotation_err_deg": 1.7,
        "hopg.psnr": 25.0, "track.icp_fitness_median": 0.88}


def build_home(root: Path):
    """The data root described in the module docstring; returns its settings."""
    settings = get_settings(home=root, prefect_api_url=PREFECT_API, mlflow_tracking_uri=MLFLOW_URI)
    captures, assets, manifest = CaptureStore(settings.captures_dir), AssetStore(settings.assets_dir), \
        Manifest(settings.manifest_dir)
    for cid, obj in (("cap-ok-1", "mug"), ("cap-ok-2", "box"), ("cap-bad", "mug")):
        write_synthetic_capture(captures, SynthConfig(views=3, frames=2, size=24, seed=1, hands=0, object=obj), cid)
    ids = ["cap-ok-1", "cap-ok-2", "cap-bad", "cap-run", "cap-wait"]
    record = BatchRecord.create(settings.batches_dir, BATCH, ids, {"predictions": "gt-noise"}, FLOW_RUN,
                                "mlflow-parent", "7")
    good_checks = [_check("heldout_psnr_db", 24.31, 20.0, True), _check("object_jitter_mm", 0.8, 5.0, True, "<=")]
    for cid in ("cap-ok-1", "cap-ok-2"):
        run_id = f"run-{cid}"
        _run(assets, cid, run_id, ALL_DONE, TIMINGS, checks=good_checks, metrics=GOOD, success=True)
        manifest.update(cid, run_id, kind="run", stage_states=ALL_DONE, stage_timings=TIMINGS, metrics=GOOD,
                        success=True, n_views=3, n_frames=2, width=24, height=24, model_version="host-test-1")
        record.capture_started(cid, run_id, f"mlflow-{cid}")
        record.capture_finished(cid, run_id, True, None, f"mlflow-{cid}")
    bad_states = {**ALL_DONE, "quality": "failed"}
    _run(assets, "cap-bad", "run-cap-bad", bad_states, TIMINGS, thumbs=("thumb_input",), success=False, reason=REASON,
         checks=[_check("heldout_psnr_db", 9.1, 20.0, False), _check("object_jitter_mm", 0.8, 5.0, True, "<=")],
         metrics={"quality.heldout_psnr_db": 9.1})
    manifest.update("cap-bad", "run-cap-bad", kind="run", stage_states=bad_states, stage_timings=TIMINGS,
                    metrics={"quality.heldout_psnr_db": 9.1}, success=False, failure_reason=REASON)
    record.capture_started("cap-bad", "run-cap-bad", "mlflow-cap-bad")
    record.capture_finished("cap-bad", "run-cap-bad", False, REASON, "mlflow-cap-bad")
    running = {"host_inference": "succeeded", "pose_graph": "running"}
    _run(assets, "cap-run", "run-cap-run", running, {"host_inference": 1.0}, thumbs=())
    manifest.update("cap-run", "run-cap-run", kind="run", stage_states=running, stage_timings={"host_inference": 1.0})
    record.capture_started("cap-run", "run-cap-run", "mlflow-cap-run")
    build_loose_captures(settings, captures, assets, manifest)
    # spread the timeline over ten minutes, as a real batch would
    start = datetime.now(timezone.utc) - timedelta(minutes=10)
    record.data["created_at"] = start.isoformat()
    for i, point in enumerate(record.data["timeline"]):
        point["at"] = (start + timedelta(minutes=3 + 2 * i)).isoformat()
    record.save()
    return settings


HOPG_RUNNING = {"host_inference": "succeeded", "pose_graph": "succeeded", "icp": "succeeded", "hopg": "running"}


def hopg_at(assets: AssetStore, cid: str, run_id: str, step: int, total: int = 60) -> None:
    """The live record a HOPG job at ``step`` writes (tasks.hopg_progress), written now."""
    ProgressWriter(progress_file_of(assets.path(cid, run_id)), total).write(
        HopgProgress(step=step, total=total, loss=0.0412, seconds_left=65.0, updated_at=datetime.now().timestamp()))


def build_loose_captures(settings, captures: CaptureStore, assets: AssetStore, manifest: Manifest) -> None:
    """Captures in no batch: one ingested (pending), one refused at ingest, one processed alone."""
    landing = settings.home.parent / "landing"
    good, _, _ = make_landing(landing / "cap-new")
    ingest_capture(good, captures, manifest)
    bad, _, _ = make_landing(landing / "cap-refused")
    doc = json.loads((bad / "calibration.json").read_text())
    (bad / "calibration.json").write_text(json.dumps({**doc, "fps": -5}))
    with pytest.raises(IngestError):
        ingest_capture(bad, captures, manifest)
    write_synthetic_capture(captures, SynthConfig(views=3, frames=2, size=24, seed=2, hands=0, object="box"), "cap-solo")
    _run(assets, "cap-solo", "run-solo", HOPG_RUNNING, {"host_inference": 1.0}, thumbs=())
    manifest.update("cap-solo", "run-solo", kind="run", stage_states=HOPG_RUNNING, stage_timings={"host_inference": 1.0})
    hopg_at(assets, "cap-solo", "run-solo", 12)


@pytest.fixture(scope="module")
def home_settings(tmp_path_factory: pytest.TempPathFactory):
    root = tmp_path_factory.mktemp("dash") / "home"
    settings = build_home(root)
    # a secret outside the data root, linked from inside the asset store
    outside = root.parent / "outside"
    outside.mkdir()
    (outside / "secret.txt").write_text(SECRET)
    evil = settings.assets_dir / "evil"
    evil.mkdir(parents=True)
    (evil / "link.txt").symlink_to(outside / "secret.txt")
    (evil / "dir").symlink_to(outside, target_is_directory=True)
    return settings


@pytest.fixture(scope="module")
def server(home_settings) -> Iterator[Any]:
    with make_server(home_settings, "127.0.0.1", 0) as srv:
        yield srv


@pytest.fixture(scope="module")
def browser() -> Iterator[Any]:
    if not CHROMIUM.exists():
        pytest.fail(f"{CHROMIUM} is missing: the dashboard tests drive Debian's chromium. Run `make setup` "
                    "(or deploy/install_system_deps.sh, which runs `apt-get install chromium`).")
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        pytest.fail("playwright is missing: `make setup` (or `.venv/bin/pip install -e .[test]`) installs it")
    with sync_playwright() as p:
        chromium = p.chromium.launch(executable_path=str(CHROMIUM), args=["--no-sandbox"], headless=True)
        yield chromium
        chromium.close()


@pytest.fixture(scope="module")
def shots(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Where screenshots go: docs/ when HOSTPG_UPDATE_DOCS=1, else a temporary folder."""
    return DOCS if os.environ.get("HOSTPG_UPDATE_DOCS") == "1" else tmp_path_factory.mktemp("shots")


def raw(server: Any, target: str, method: str = "GET", headers: dict[str, str] | None = None) -> tuple[int, bytes]:
    """One request with the target sent exactly as written (no client-side normalisation)."""
    host, port = server.server_address[:2]
    conn = http.client.HTTPConnection(host, port, timeout=10)
    try:
        conn.putrequest(method, target, skip_host=False, skip_accept_encoding=True)
        for key, value in (headers or {}).items():
            conn.putheader(key, value)
        conn.endheaders()
        response = conn.getresponse()
        return response.status, response.read()
    finally:
        conn.close()


# ---- in the browser -------------------------------------------------------------------------------
def test_batch_page_tiles_filters_and_detail_view(server, browser, shots: Path) -> None:
    page = browser.new_page(viewport={"width": 1280, "height": 900})
    dialogs: list[str] = []
    page.on("dialog", lambda d: (dialogs.append(d.message), d.dismiss()))
    page.goto(f"{server.url}/batch/{BATCH}")
    tiles = page.locator(".tile")
    assert tiles.count() == 5
    states = {t.get_attribute("id"): t.get_attribute("data-state") for t in tiles.all()}
    assert states == {"tile-cap-ok-1": "succeeded", "tile-cap-ok-2": "succeeded", "tile-cap-bad": "failed",
                      "tile-cap-run": "running", "tile-cap-wait": "queued"}
    assert page.locator("#tile-cap-bad .badge").inner_text() == "failed"
    assert page.locator("#tile-cap-bad .reason").inner_text() == REASON  # shown as text, never run
    assert "stage pose_graph" in page.locator("#tile-cap-run").inner_text()
    assert "not in the capture store" in page.locator("#tile-cap-run").inner_text()
    assert page.locator("#success-rate").inner_text() == "2/3 (66.7 %)"
    assert page.locator("svg.chart polyline").count() == 2
    widths = page.locator("#tile-cap-ok-1 img").evaluate_all("els => els.map(e => e.naturalWidth)")
    assert widths == [64, 64, 64]  # the three thumbnails loaded from /files/
    assert "PSNR" in page.locator("#tile-cap-ok-1 .metrics").inner_text()
    links = page.locator("#tile-cap-ok-1 .links a")
    assert {a.get_attribute("href") for a in links.all()} == {
        f"http://prefect.example:4200/runs/flow-run/{FLOW_RUN}", f"{MLFLOW_URI}/#/experiments/7/runs/mlflow-cap-ok-1"}
    page.screenshot(path=str(shots / "dashboard.png"), full_page=True)

    page.select_option("select[name=state]", "failed")
    visible = page.locator(".tile:visible")
    assert visible.count() == 1 and visible.first.get_attribute("id") == "tile-cap-bad"
    assert page.url.endswith("?state=failed")
    page.select_option("select[name=state]", "")
    page.select_option("select[name=object]", "mug")
    assert {t.get_attribute("id") for t in page.locator(".tile:visible").all()} == {"tile-cap-ok-1", "tile-cap-bad"}
    page.goto(f"{server.url}/batch/{BATCH}?failed=1")  # filtered by the server too (no script needed)
    assert [t.get_attribute("id") for t in page.locator(".tile:visible").all()] == ["tile-cap-bad"]

    page.goto(f"{server.url}/batch/{BATCH}")
    page.locator("#tile-cap-ok-1 .thumbs").click()  # anywhere on the tile opens the detail view
    page.wait_for_url(f"**/batch/{BATCH}/capture/cap-ok-1")
    stages = page.locator("#stages").inner_text()
    assert "host_inference" in stages and "1.5 s" in stages and "1 min 01 s" in stages
    checks = page.locator("#checks").inner_text()
    assert "heldout_psnr_db" in checks and "object_jitter_mm" in checks
    assert page.locator("video").get_attribute("src").endswith("/export/preview.mp4")
    assert "quality.mask_iou" in page.locator("#metrics").inner_text()
    assert "mug" in page.inner_text("body")
    page.screenshot(path=str(shots / "dashboard_detail.png"), full_page=True)

    page.goto(f"{server.url}/batch/{BATCH}/capture/cap-bad")
    assert page.locator("#reason").inner_text() == REASON
    assert page.locator("#checks tr.failed").count() == 1
    assert dialogs == []
    page.close()


def test_the_page_reloads_itself_when_the_batch_moves(home_settings, server, browser,
                                                      monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(dashboard_render, "REFRESH_S", 0.3)
    record = BatchRecord.create(home_settings.batches_dir, "live-batch", ["cap-ok-1", "cap-late"], {}, None, None, None)
    page = browser.new_page()
    page.goto(f"{server.url}/batch/live-batch")
    assert page.locator("#tile-cap-late").get_attribute("data-state") == "queued"
    record.capture_started("cap-late", None, None)
    page.wait_for_selector("#tile-cap-late[data-state=running]", timeout=10_000)
    page.close()


def test_the_front_page_lists_captures_in_no_batch_with_their_reason_and_time(home_settings, server, browser,
                                                                              shots: Path) -> None:
    rows = {(r["capture_id"], r["run_id"]): r for r in Manifest(home_settings.manifest_dir).rows()}
    refused_at = rows[("cap-refused", "")]["updated_at"].astimezone(timezone.utc).strftime("%Y-%m-%d %H:%M:%S UTC")
    ingested_at = rows[("cap-new", "")]["updated_at"].astimezone(timezone.utc).strftime("%Y-%m-%d %H:%M:%S UTC")
    reason = rows[("cap-refused", "")]["failure_reason"]
    assert reason.startswith("ingest: ") and "calibration.json: fps is -5" in reason
    page = browser.new_page(viewport={"width": 1280, "height": 900})
    page.goto(server.url)
    listed = {r.get_attribute("id"): r.get_attribute("data-state") for r in page.locator("#captures tr[id]").all()}
    assert listed == {"capture-cap-new": "pending", "capture-cap-refused": "refused", "capture-cap-solo": "running"}
    refused = page.locator("#capture-cap-refused")
    assert refused.locator(".reason").inner_text() == reason and f"refused {refused_at}" in refused.inner_text()
    pending = page.locator("#capture-cap-new").inner_text()
    assert f"ingested {ingested_at}" in pending and "4 views × 6 frames · 64×48 · 30 fps" in pending
    assert BATCH in page.locator("main").inner_text()  # the batches are still listed above
    page.screenshot(path=str(shots / "dashboard_captures.png"), full_page=True)

    page.locator("#capture-cap-refused a").click()
    page.wait_for_url("**/capture/cap-refused")
    assert page.locator("#reason").inner_text() == reason
    assert refused_at in page.locator("#capture-info").inner_text()
    assert "docs/own-capture.md" in page.locator("#next").inner_text()

    page.goto(server.url)
    page.locator("#capture-cap-new a").click()
    page.wait_for_url("**/capture/cap-new")
    info = page.locator("#capture-info").inner_text()
    assert "pending" in info and ingested_at in info and str(home_settings.home.parent / "landing" / "cap-new") in info
    assert "hostpg run cap-new" in page.locator("#next").inner_text()

    page.goto(f"{server.url}/capture/cap-solo")  # processed alone: its run as a batch detail view shows it
    assert page.locator("#progress-cap-solo").inner_text().startswith("HOPG step 12/60 · loss 0.0412 · 1 min 05 s")
    assert "hopg" in page.locator("#stages").inner_text() and "box" in page.locator("#capture-info").inner_text()
    page.close()


def test_a_running_hopg_job_shows_its_step_count_on_its_tile(home_settings, server, browser,
                                                             monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(dashboard_render, "REFRESH_S", 0.3)
    assets = AssetStore(home_settings.assets_dir)
    _run(assets, "cap-hopg", "run-hopg", HOPG_RUNNING, {"host_inference": 1.0}, thumbs=())
    hopg_at(assets, "cap-hopg", "run-hopg", 12)
    record = BatchRecord.create(home_settings.batches_dir, "hopg-batch", ["cap-hopg"], {}, None, None, None)
    record.capture_started("cap-hopg", "run-hopg", None)
    page = browser.new_page()
    page.goto(f"{server.url}/batch/hopg-batch")
    assert page.locator("#progress-cap-hopg").inner_text().startswith("HOPG step 12/60 · loss 0.0412")
    hopg_at(assets, "cap-hopg", "run-hopg", 30)  # the job moves on: the page reloads itself
    page.wait_for_selector("#progress-cap-hopg >> text=30/60", timeout=10_000)
    page.goto(server.url)
    assert page.locator("#capture-cap-hopg").count() == 0  # in a batch now: not among the loose captures
    page.close()


def test_the_report_is_one_self_contained_file(home_settings, browser, tmp_path: Path) -> None:
    out = write_report(home_settings, BATCH, tmp_path / "out" / "report.html")
    assert [p.name for p in out.parent.iterdir()] == ["report.html"]
    text = out.read_text()
    assert 'src="/' not in text and 'href="/' not in text and "http://127.0.0.1" not in text
    assert text.count("data:image/png;base64,") == 7  # 3 + 3 + 1 thumbnails
    assert "&lt;script&gt;alert(1)&lt;/script&gt;" in text and "<script>alert" not in text
    for cid in ("cap-ok-1", "cap-ok-2", "cap-bad", "cap-run", "cap-wait"):
        assert f'id="tile-{cid}"' in text and f'id="seq-{cid}"' in text
    page = browser.new_page()
    page.goto(out.as_uri())
    assert page.locator(".tile").count() == 5
    page.select_option("select[name=state]", "failed")
    assert [t.get_attribute("id") for t in page.locator(".tile:visible").all()] == ["tile-cap-bad"]
    page.locator("#tile-cap-bad .cid").click()
    assert page.locator("#seq-cap-bad").get_attribute("open") is not None
    assert "heldout_psnr_db" in page.locator("#seq-cap-bad").inner_text()
    page.close()


# ---- over HTTP, without a browser ------------------------------------------------------------------
@pytest.mark.parametrize("target", [
    "/files/../../etc/passwd",
    "/files/%2e%2e/%2e%2e/etc/passwd",
    "/files/assets/%2e%2e/%2e%2e/%2e%2e/%2e%2e/etc/passwd",
    "/files/assets/..%2f..%2f..%2f..%2fetc%2fpasswd",
    "/files/assets/%252e%252e/%252e%252e/etc/passwd",
    "/files//etc/passwd",
    "/files/%2Fetc%2Fpasswd",
    "/files/assets//etc/passwd",
    "/files/assets/cap-ok-1/./run-cap-ok-1.files/export/thumb_input.png",
    "/files/assets/evil/link.txt",
    "/files/assets/evil/dir/secret.txt",
    "/files/assets/evil/%2e%2e/%2e%2e/%2e%2e/outside/secret.txt",
    "/files/batches/demo-batch.json",  # inside the data root, but not in the asset store
    "/files/assets/evil/dir%00.png",
])
def test_no_file_outside_the_asset_store_is_served(server, target: str) -> None:
    status, body = raw(server, target)
    assert status in (403, 404), (target, status)
    assert SECRET.encode() not in body and b"root:" not in body


def test_files_are_served_with_ranges_and_other_methods_are_refused(server) -> None:
    thumb = "/files/assets/cap-ok-1/run-cap-ok-1.files/export/thumb_input.png"
    status, body = raw(server, thumb)
    assert status == 200 and body.startswith(b"\x89PNG")
    status, part = raw(server, thumb, headers={"Range": "bytes=0-7"})
    assert status == 206 and part == body[:8]
    for method in ("POST", "PUT", "DELETE", "PATCH"):
        for target in ("/", f"/batch/{BATCH}", thumb):
            assert raw(server, target, method)[0] == 405


def test_json_endpoint_and_links(home_settings, tmp_path: Path) -> None:
    app = make_app(home_settings)
    answer = json.loads(app.get(f"/api/batch/{BATCH}").body)
    assert answer["counts"] == {"queued": 1, "running": 1, "succeeded": 2, "failed": 1}
    assert answer["success_rate"] == pytest.approx(2 / 3)
    assert answer["prefect_url"] == f"http://prefect.example:4200/runs/flow-run/{FLOW_RUN}"
    assert answer["mlflow_url"] == f"{MLFLOW_URI}/#/experiments/7/runs/mlflow-parent"
    by_id = {s["capture_id"]: s for s in answer["sequences"]}
    assert by_id["cap-run"]["stage"] == "pose_graph" and by_id["cap-bad"]["failure_reason"] == REASON
    assert by_id["cap-ok-1"]["object_name"] == "mug" and by_id["cap-wait"]["prefect_url"] is None
    assert by_id["cap-ok-1"]["thumbnails"]["thumb_mesh"].startswith("/files/assets/cap-ok-1/")
    # without a Prefect server or an HTTP MLflow, the ids are shown as text
    plain = make_app(get_settings(home=home_settings.home))
    html = plain.get(f"/batch/{BATCH}").body.decode()
    assert "mlflow-cap-ok-1" in html and "#/experiments" not in html and "/runs/flow-run/" not in html
    assert FLOW_RUN in html
    for target in ("/batch/nope", "/batch/..%2f..%2fetc", f"/batch/{BATCH}/capture/cap-other", "/nothing",
                   "/api/batch/nope"):
        assert app.get(target).status == 404, target
    assert app.get("/").status == 200 and BATCH in app.get("/").body.decode()


def test_broken_sources_still_render_with_the_reason(home_settings) -> None:
    junk = home_settings.assets_dir / "cap-junk" / "run-junk.zarr"
    junk.mkdir(parents=True)
    (junk / "zarr.json").write_text("{not json")
    record = BatchRecord.create(home_settings.batches_dir, "broken-batch", ["cap-ok-1", "cap-junk", "cap-nope"], {},
                                None, None, None)
    record.capture_started("cap-ok-1", "run-missing", None)
    record.capture_finished("cap-ok-1", "run-missing", False, None, None)
    record.capture_started("cap-junk", "run-junk", None)
    record.capture_finished("cap-nope", None, False, "CaptureError: no such capture <cap-nope>", None)
    response = make_app(home_settings).get("/batch/broken-batch")
    html = response.body.decode()
    assert response.status == 200
    assert "asset run run-missing is not in the asset store" in html and "failed (no reason recorded)" in html
    assert "asset run run-junk unreadable" in html
    assert "no such capture &lt;cap-nope&gt;" in html and "no processing run was recorded" in html
