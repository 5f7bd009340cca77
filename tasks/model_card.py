"""Model cards for HOST checkpoints: what was trained, on what, how to reproduce it, how well it does.

The card is generated from the checkpoint's own metadata, the run's ``log.jsonl`` and the JSON
files ``hostpg host-eval --out`` writes, so its numbers are the measured ones.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Sequence

from models.host.checkpoint import read_checkpoint
from tasks.host_evaluation import markdown_table


def write_model_card(checkpoint: Path, log_jsonl: Path, evaluations: Sequence[Path], command: str, out: Path,
                     machine: str, notes: str = "") -> Path:
    config, state, meta = read_checkpoint(checkpoint)
    train = meta.get("train_config", {})
    rows = [json.loads(line) for line in log_jsonl.read_text().splitlines() if line.strip()]
    last = rows[-1] if rows else {}
    val = [r for r in rows if "val_total" in r]
    params = sum(v.numel() for v in state.values())
    lines = [
        f"# HOST {train.get('preset', '')} model ({config.image_size} px) — `{checkpoint.name}`", "",
        f"- Parameters: {params / 1e6:.2f} M ({checkpoint.stat().st_size / 1e6:.1f} MB file, fp32).",
        f"- Trained: {meta.get('steps')} steps in {meta.get('wall_s', 0) / 3600:.2f} h on {machine}.",
        f"- Training data: {train.get('sampler', {})}; captures listed in the MLflow run "
        "(experiment `host-training`, param `train_captures`).",
        f"- Final training loss {last.get('total', float('nan')):.4f}"
        + (f"; validation loss {val[-1]['val_total']:.4f} at step {val[-1]['step']}" if val else "") + ".",
        "", "## Reproduce", "", "```bash", command, "```", "",
        "## Config", "", "```json", json.dumps(config.to_dict(), indent=1, sort_keys=True), "```", "",
        "## Training config", "", "```json", json.dumps(train, indent=1, sort_keys=True), "```", "",
        "## Held-out metrics", "",
    ]
    for path in evaluations:
        result = json.loads(Path(path).read_text())
        lines += [f"Captures {', '.join(result['captures'])} (seeds never trained on), {result['views']} views:", "",
                  markdown_table(result["summary"]), ""]
    if notes:
        lines += ["## Notes", "", notes.strip(), ""]
    out.write_text("\n".join(lines))
    return out


__all__ = ["write_model_card"]
