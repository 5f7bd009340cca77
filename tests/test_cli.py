"""The hostpg command line, as a user runs it."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from typer.testing import CliRunner

from flows.cli import app

from conftest import make_landing

runner = CliRunner()
COMMANDS = ["config", "ingest", "info", "ls", "compact", "synth", "track", "demo", "train", "infer", "host-eval", "hopg",
            "run", "batch", "watch", "dashboard", "report", "view", "score"]


def test_console_script_help_lists_every_command() -> None:
    exe = Path(sys.executable).with_name("hostpg")
    out = subprocess.run([str(exe), "--help"], capture_output=True, text=True, check=True).stdout
    for command in COMMANDS:
        assert command in out


@pytest.mark.parametrize("command", COMMANDS)
def test_every_command_has_help(command: str) -> None:
    result = runner.invoke(app, [command, "--help"])
    assert result.exit_code == 0, result.output
    assert "Usage" in result.output


def test_config_prints_effective_settings(home: Path) -> None:
    result = runner.invoke(app, ["config", "--json"], env={"HOSTPG_DEVICE": "cpu"})
    assert result.exit_code == 0, result.output
    shown = json.loads(result.output)
    assert shown["home"] == str(home.resolve()) and shown["device"] == "cpu"
    assert shown["prefect_api_url"] == "(ephemeral)"


def test_ingest_info_and_ls(home: Path, tmp_path: Path) -> None:
    folder, _, _ = make_landing(tmp_path / "rig-a", n_views=6)
    result = runner.invoke(app, ["ingest", str(folder)])
    assert result.exit_code == 0, result.output
    assert "ingested rig-a: 6 views x 6 frames at 64x48" in result.output
    info = runner.invoke(app, ["info", "rig-a"])
    assert info.exit_code == 0, info.output
    for expected in ("views", "6 (0.20 s at 30 fps)", "64x48", "ring", "radius 0.600 m", "size on disk"):
        assert expected in info.output

    bad, _, _ = make_landing(tmp_path / "rig-b")
    (bad / "calibration.json").unlink()
    refused = runner.invoke(app, ["ingest", str(bad)])
    assert refused.exit_code == 1
    assert "ingest refused" in refused.output and "no calibration found" in refused.output

    no_tracking = runner.invoke(app, ["hopg", "rig-a"])
    assert no_tracking.exit_code == 1
    assert "capture 'rig-a'" in no_tracking.output and "track/" in no_tracking.output
    not_synthetic = runner.invoke(app, ["hopg", "rig-a", "--from-gt-noise"])
    assert not_synthetic.exit_code == 1 and "need gt/" in not_synthetic.output

    listing = runner.invoke(app, ["ls", "--json"])
    rows = {r["capture_id"]: r for r in map(json.loads, listing.output.splitlines())}
    assert rows["rig-a"]["success"] is True and rows["rig-b"]["success"] is False
    assert "no calibration found" in rows["rig-b"]["failure_reason"]
    table = runner.invoke(app, ["ls", "--failed"])
    assert "rig-b" in table.output and "rig-a" not in table.output


def _fps_minus_5(folder: Path) -> None:
    doc = json.loads((folder / "calibration.json").read_text())
    doc["fps"] = -5
    (folder / "calibration.json").write_text(json.dumps(doc))


@pytest.mark.parametrize("damage, args, message", [
    (None, ["--id", "../../x"], "error: ingest refused: --id: invalid capture id '../../x': use letters, digits"),
    (_fps_minus_5, [], "calibration.json: fps is -5; a frame rate must be a positive finite number"),
], ids=["bad-id", "negative-fps"])
def test_ingest_refusals_are_one_line_without_a_traceback(tmp_path: Path, damage, args: list[str],
                                                          message: str) -> None:
    folder, _, _ = make_landing(tmp_path / "rig")
    if damage is not None:
        damage(folder)
    done = subprocess.run([sys.executable, "-m", "flows.cli", "ingest", str(folder), *args], capture_output=True,
                          text=True, cwd=Path(__file__).resolve().parents[1],
                          env={**os.environ, "HOSTPG_HOME": str(tmp_path / "home")})
    assert done.returncode == 1, done.stderr
    assert done.stderr.count("\n") == 1 and message in done.stderr and "Traceback" not in done.stderr, done.stderr
    assert done.stdout == ""


def test_info_on_unknown_capture_lists_the_valid_ones(home: Path) -> None:
    result = runner.invoke(app, ["info", "nope"])
    assert result.exit_code == 1
    assert "no such capture" in result.output and "valid captures: none" in result.output


def test_synth_writes_a_capture_with_ground_truth_and_a_landing_folder(home: Path, tmp_path: Path) -> None:
    result = runner.invoke(app, ["synth", "--views", "3", "--frames", "2", "--size", "32", "--object", "box",
                                 "--hands", "1", "--landing", str(tmp_path / "land")])
    assert result.exit_code == 0, result.output
    assert "synthesized synth-box-s0: box" in result.output
    assert (tmp_path / "land" / "calibration.json").is_file() and (tmp_path / "land" / "READY").is_file()
    info = runner.invoke(app, ["info", "synth-box-s0"])
    assert "ground truth │ yes" in info.output or "yes" in info.output.split("ground truth")[1][:20]
    bad = runner.invoke(app, ["synth", "--object", "teapot", "--views", "2", "--frames", "1", "--size", "16"])
    assert bad.exit_code == 1 and "unknown object 'teapot'" in bad.output


def test_track_from_gt_noise_writes_a_run_and_reports_errors(home: Path) -> None:
    made = runner.invoke(app, ["synth", "--id", "t", "--views", "4", "--frames", "12", "--size", "48",
                               "--object", "box", "--hands", "0", "--texture", "checker"])
    assert made.exit_code == 0, made.output
    no_host = runner.invoke(app, ["track", "t"])
    assert no_host.exit_code == 1 and "no asset run" in no_host.output and "host/" in no_host.output
    result = runner.invoke(app, ["track", "t", "--from-gt-noise", "--outliers", "0"])
    assert result.exit_code == 0, result.output
    assert "rotation" in result.output and "gt_noise" in result.output
    again = runner.invoke(app, ["track", "t"])  # now reads the host/ that run wrote
    assert again.exit_code == 0, again.output
    assert "│ source" in again.output and "host" in again.output
    unknown = runner.invoke(app, ["track", "nope", "--from-gt-noise"])
    assert unknown.exit_code == 1 and "nope" in unknown.output


def test_run_batch_and_watch_refuse_bad_options(home: Path, tmp_path: Path) -> None:
    bad_profile = runner.invoke(app, ["run", "cap", "--profile", "fast"])
    assert bad_profile.exit_code == 1 and "unknown HOPG profile 'fast'" in bad_profile.output
    bad_source = runner.invoke(app, ["batch", "a", "b", "--predictions", "oracle"])
    assert bad_source.exit_code == 1 and "predictions must be 'host' or 'gt-noise'" in bad_source.output
    missing = runner.invoke(app, ["watch", str(tmp_path / "nowhere"), "--once"])
    assert missing.exit_code == 1 and "nowhere does not exist" in missing.output


def test_report_of_an_unknown_batch_names_it(home: Path) -> None:
    result = runner.invoke(app, ["report", "no-such-batch", "-o", str(home / "r.html")])
    assert result.exit_code == 1 and "no-such-batch" in result.output


def test_score_prints_a_runs_errors_against_the_truth_and_names_what_is_missing(settings) -> None:
    """The journey's last step: a run's track scored against the synthetic copy it came from."""
    import numpy as np

    from storage.asset_store import AssetStore
    from storage.capture_store import CaptureStore
    from tasks.gt_predictions import align_to_first_frame
    from tasks.synth.capture import SynthConfig, write_synthetic_capture

    truth = write_synthetic_capture(CaptureStore(settings.captures_dir),
                                    SynthConfig(views=3, frames=4, size=32, seed=2, supersample=1), "copy")
    poses = align_to_first_frame(np.asarray(truth.group["gt"]["object_to_world"][:], np.float64))
    run = AssetStore(settings.assets_dir).create_run("copy")
    with run.write_stage("track") as group:
        group.create_array("object_to_world_pgo", data=poses)
        shifted = poses.copy()
        shifted[:, :3, 3] += [0.0, 0.0, 0.01]
        group.create_array("object_to_world", data=shifted)
    result = runner.invoke(app, ["score", "copy", "--truth", "copy"])
    assert result.exit_code == 0, result.output
    lines = dict(line.split()[-2:] for line in result.output.splitlines() if line.startswith("    object_"))
    assert float(lines["object_rotation_err_deg_pgo"]) == 0.0
    assert 0.0 < float(lines["object_translation_err_mm_icp"]) <= 10.0
    missing = runner.invoke(app, ["score", "copy", "--truth", "nope"])
    assert missing.exit_code == 1 and "no such capture" in missing.output
    none = runner.invoke(app, ["score", "other", "--truth", "copy"])
    assert none.exit_code == 1 and "has no asset runs" in none.output
