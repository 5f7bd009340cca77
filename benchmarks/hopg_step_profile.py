"""Where one ``cpu``-profile HOPG step spends its time, by part (forward and backward apart).

Why: the step is ~3.5 s on 2 cores and the renderer is only part of it (issue 35). A cProfile
lumps the whole backward into ``torch.autograd.backward``; here every op's own time goes to the
part of the step that made it. The parts are named scopes (``torch.profiler.record_function``)
put around the fit's functions for the duration of the profile only (the library is not
touched). A backward op belongs to the forward op that made its autograd node (the profiler's
sequence number), so "render bwd" is the time spent back-propagating through the renderer.
Ops outside every scope are "other"; the step's wall time not spent in any op is "Python".

Used by ``benchmarks/hopg.py --parts profile``.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import subprocess
import sys
import tempfile
import time
from collections import defaultdict
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Callable, Iterator

import numpy as np
import torch
from torch.profiler import ProfilerActivity, profile, record_function

#: (module path, attribute owner, attribute, part): the functions the profile wraps in a scope.
#: The innermost scope wins, so "appearance" inside "object pose + splats" counts as appearance.
PART_SCOPES: tuple[tuple[str, str | None, str, str], ...] = (
    ("models.hopg.hands", "HandField", "posed", "hand deformation + skinning"),
    ("models.hopg.hands", "HandField", "_geometry", "hand anchor frames"),
    ("models.hopg.hands", "HandField", "regularisers", "losses: hand ARAP + Laplacian"),
    ("models.hopg.hands", "HandField", "temporal_smoothness", "losses: smoothness"),
    ("models.hopg.fields", "ObjectField", "splats", "object pose + splats"),
    ("models.hopg.fields", "BackgroundField", "backdrop", "background backdrop"),
    ("models.hopg.fields", "BackgroundField", "smoothness", "losses: smoothness"),
    ("models.hopg.appearance", "DecomposedAppearance", "forward", "appearance"),
    ("models.hopg.appearance", "SHColourAppearance", "forward", "appearance"),
    ("models.hopg.sun", "SunLight", "shade", "shadows (key light)"),
    ("models.hopg.scene", None, "render", "render: rasterise + composite"),
    ("models.hopg.render", None, "lowpass_compensation", "render: project + bin"),
    ("models.hopg.render.tile", None, "project_splats", "render: project + bin"),
    ("models.hopg.render.tile", None, "bin_splats", "render: project + bin"),
    ("models.hopg.render.tile", None, "finalize", "render: rasterise + composite"),
    ("models.hopg.render", None, "prepare_inputs", "render: project + bin"),
    ("models.hopg.scene", None, "linear_to_display", "losses: photometric"),
    ("models.hopg.fit", None, "photometric_loss", "losses: photometric"),
    ("models.hopg.fit", None, "normal_depth_consistency", "losses: normal-depth"),
    ("models.hopg.fit", None, "pose_smoothness", "losses: smoothness"),
    ("models.hopg.fit", "SceneFit", "_online_collision", "losses: collision (online)"),
    ("torch.optim.adam", "Adam", "step", "optimizer (Adam)"),
    ("torch.optim.optimizer", "Optimizer", "zero_grad", "optimizer (Adam)"),
)


def _scoped(fn: Callable, part: str) -> Callable:
    def wrapper(*args, **kwargs):
        with record_function(f"part::{part}"):
            return fn(*args, **kwargs)

    wrapper.__wrapped__ = fn
    return wrapper


@contextlib.contextmanager
def part_scopes() -> Iterator[None]:
    """Wrap every function of :data:`PART_SCOPES` in its scope; undone on exit."""
    import importlib

    undo = []
    for module_name, owner_name, attr, part in PART_SCOPES:
        module = importlib.import_module(module_name)
        owner = getattr(module, owner_name, None) if owner_name else module
        original = (owner.__dict__.get(attr) if owner_name else getattr(owner, attr, None)) if owner else None
        if original is None:  # a revision without this function (a baseline run): nothing to scope
            continue
        setattr(owner, attr, _scoped(original, part))
        undo.append((owner, attr, original))
    try:
        yield
    finally:
        for owner, attr, original in reversed(undo):
            setattr(owner, attr, original)


@dataclass
class StepProfile:
    """Per part: forward and backward ms and op counts, of ``steps`` profiled steps (means)."""

    forward_ms: dict[str, float]
    backward_ms: dict[str, float]
    ops: dict[str, int]
    python_ms: float
    profiled_step_ms: float
    steps: int


def _scope_of(event) -> str | None:
    e = event
    while e is not None:
        if e.name.startswith("part::"):
            return e.name[len("part::"):]
        e = e.cpu_parent
    return None


def _backward_root(event):
    e = event
    while e is not None:
        if e.name.startswith("autograd::engine::evaluate_function"):
            return e
        e = e.cpu_parent
    return None


def profile_steps(step: Callable[[], object], steps: int = 2) -> StepProfile:
    """Profile ``steps`` calls of ``step`` (one fit step each) and attribute every op's own time."""
    with part_scopes():
        with profile(activities=[ProfilerActivity.CPU]) as prof:
            t0 = time.perf_counter()
            for _ in range(steps):
                step()
            wall = time.perf_counter() - t0
    events = [e for e in prof.events() if not e.name.startswith("part::")]
    seq_scope: dict[int, str] = {}
    for e in events:  # forward ops that made autograd nodes: their sequence number -> part
        if e.sequence_nr >= 0 and _backward_root(e) is None:
            seq_scope.setdefault(e.sequence_nr, _scope_of(e) or "other")
    fwd, bwd, ops = defaultdict(float), defaultdict(float), defaultdict(int)
    busy = 0.0
    for e in events:
        ms = e.self_cpu_time_total / 1000.0
        busy += ms
        root = _backward_root(e)
        if root is None:
            part = _scope_of(e) or "other"
            fwd[part] += ms
            ops[part] += int(e.cpu_parent is None or e.cpu_parent.name.startswith("part::"))
        else:
            part = seq_scope.get(root.sequence_nr, "other")
            bwd[part] += ms
    n = float(steps)
    return StepProfile({k: v / n for k, v in fwd.items()}, {k: v / n for k, v in bwd.items()},
                       {k: round(v / n) for k, v in ops.items()}, max(0.0, 1000 * wall - busy) / n, 1000 * wall / n,
                       steps)


def profile_rows(prof: StepProfile, wall_ms: float) -> list[list[str]]:
    """Table rows (part, fwd ms, bwd ms, total ms, share, top-level ops), biggest first, then the totals."""
    parts = sorted(set(prof.forward_ms) | set(prof.backward_ms),
                   key=lambda p: -(prof.forward_ms.get(p, 0.0) + prof.backward_ms.get(p, 0.0)))
    total = prof.profiled_step_ms
    rows = []
    for p in parts:
        f, b = prof.forward_ms.get(p, 0.0), prof.backward_ms.get(p, 0.0)
        rows.append([p, f"{f:.0f}", f"{b:.0f}", f"{f + b:.0f}", f"{100 * (f + b) / total:.0f} %", str(prof.ops.get(p, 0))])
    rows.append(["Python (outside any op)", "", "", f"{prof.python_ms:.0f}", f"{100 * prof.python_ms / total:.0f} %", ""])
    rows.append(["**step, profiled**", "", "", f"**{total:.0f}**", "100 %", str(sum(prof.ops.values()))])
    rows.append(["step, not profiled (median wall)", "", "", f"{wall_ms:.0f}", "", ""])
    return rows


def job_step(root: Path, frames: int = 10, size: int = 128, seed: int = 5, start_step: int = 100):
    """A ``cpu``-profile SceneFit of the benchmark job's capture kind (21 views, two hands, seed 5)
    over ``frames`` frames, with its step counter at ``start_step`` (past the pose warm-up, so the
    poses move as in most of a job; the fields are the fresh ones). Returns (fit, build seconds)."""
    from models.host.data import evenly_spaced_views
    from storage.capture_store import CaptureStore
    from tasks.hopg import PROFILES, build_fit
    from tasks.hopg_inputs import GtNoise, inputs_from_gt_noise
    from tasks.synth.capture import SynthConfig, write_synthetic_capture

    captures = CaptureStore(root / "captures")
    capture = write_synthetic_capture(captures, SynthConfig(views=21, frames=frames, size=size, hands=2, seed=seed), "step")
    prof = PROFILES["cpu"]
    held = evenly_spaced_views(capture.n_views, prof.held_out_views)
    train = [v for v in range(capture.n_views) if v not in held]
    t0 = time.perf_counter()
    fit = build_fit(inputs_from_gt_noise(capture, GtNoise(), prof.max_size, train), prof, 0, None, "decomposed", True,
                    train, cache_dir=root / "cache")
    build = time.perf_counter() - t0
    fit.step_index = start_step
    return fit, build


def measure(root: Path, reps: int = 4, profiled: int = 2, frames: int = 10) -> dict:
    """Median unprofiled step wall and process CPU time (ms; CPU time is the steadier figure on a
    shared machine, the step using one thread) over ``reps`` steps and the profile of ``profiled``
    further steps (an even count: the cpu profile has the normal-depth term every second step)."""
    fit, build = job_step(root, frames)
    fit.step()  # warm-up (first-call allocations, the backdrop's cache)
    walls, cpus = [], []
    for _ in range(reps):
        t0, c0 = time.perf_counter(), time.process_time()
        fit.step()
        walls.append(1000 * (time.perf_counter() - t0))
        cpus.append(1000 * (time.process_time() - c0))
    prof = profile_steps(fit.step, profiled)
    return {"wall_ms": float(np.median(walls)), "walls_ms": walls, "cpu_ms": float(np.median(cpus)), "cpus_ms": cpus,
            "build_s": build, "profile": asdict(prof)}


def measure_revision(rev: str | None, tmp: Path, reps: int) -> dict:
    """:func:`measure` of this tree (``rev`` None, in a child process too, so both start equally
    cold) or of git revision ``rev`` (its library from a temporary worktree, this harness)."""
    here = Path(__file__).resolve().parent
    repo = here.parent
    env = dict(os.environ)
    tree = repo
    out = tmp / f"profile-{rev or 'now'}.json"
    try:
        if rev:
            tree = tmp / f"tree-{rev}"
            subprocess.run(["git", "-C", str(repo), "worktree", "add", "--detach", str(tree), rev], check=True,
                           capture_output=True)
        env["PYTHONPATH"] = os.pathsep.join([str(tree), str(here)] + ([env["PYTHONPATH"]] if env.get("PYTHONPATH") else []))
        subprocess.run([sys.executable, str(here / "hopg_step_profile.py"), "--json", str(out), "--reps", str(reps)],
                       check=True, env=env, cwd=tree)
    finally:
        if rev:
            subprocess.run(["git", "-C", str(repo), "worktree", "remove", "--force", str(tree)], capture_output=True)
    return json.loads(out.read_text())


def comparison_rows(now: dict, base: dict | None) -> list[list[str]]:
    """Rows of :func:`profile_rows` for one tree, or baseline and now side by side with ratios."""
    p_now = StepProfile(**now["profile"])
    if base is None:
        return profile_rows(p_now, now["wall_ms"])
    p_base = StepProfile(**base["profile"])
    parts = sorted(set(p_base.forward_ms) | set(p_base.backward_ms) | set(p_now.forward_ms) | set(p_now.backward_ms),
                   key=lambda p: -(p_base.forward_ms.get(p, 0.0) + p_base.backward_ms.get(p, 0.0)))

    def cell(p: StepProfile, part: str) -> tuple[str, float]:
        f, b = p.forward_ms.get(part, 0.0), p.backward_ms.get(part, 0.0)
        return f"{f + b:.0f} ({f:.0f} / {b:.0f})", f + b

    rows = []
    for part in parts:
        (cb, tb), (cn, tn) = cell(p_base, part), cell(p_now, part)
        rows.append([part, cb, cn, f"{tn / tb:.2f}" if tb > 0.5 else "", f"{100 * tn / p_now.profiled_step_ms:.0f} %",
                     f"{p_base.ops.get(part, 0)} -> {p_now.ops.get(part, 0)}"])
    rows.append(["Python (outside any op)", f"{p_base.python_ms:.0f}", f"{p_now.python_ms:.0f}",
                 f"{p_now.python_ms / max(p_base.python_ms, 1e-9):.2f}", f"{100 * p_now.python_ms / p_now.profiled_step_ms:.0f} %", ""])
    rows.append(["**step, profiled**", f"**{p_base.profiled_step_ms:.0f}**", f"**{p_now.profiled_step_ms:.0f}**",
                 f"**{p_now.profiled_step_ms / p_base.profiled_step_ms:.2f}**", "100 %",
                 f"{sum(p_base.ops.values())} -> {sum(p_now.ops.values())}"])
    rows.append(["step, not profiled (median wall)", f"{base['wall_ms']:.0f}", f"{now['wall_ms']:.0f}",
                 f"{now['wall_ms'] / base['wall_ms']:.2f}", "", ""])
    if "cpu_ms" in base and "cpu_ms" in now:
        rows.append(["**step, not profiled (median process CPU time)**", f"**{base['cpu_ms']:.0f}**",
                     f"**{now['cpu_ms']:.0f}**", f"**{now['cpu_ms'] / base['cpu_ms']:.2f}**", "", ""])
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--json", required=True, help="write the measurement here")
    ap.add_argument("--reps", type=int, default=4)
    ap.add_argument("--frames", type=int, default=10)
    args = ap.parse_args()
    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory() as tmp:
        out = measure(Path(tmp), args.reps, frames=args.frames)
    Path(args.json).write_text(json.dumps(out))


__all__ = ["PART_SCOPES", "StepProfile", "comparison_rows", "job_step", "measure", "measure_revision", "part_scopes", "profile_rows", "profile_steps"]


if __name__ == "__main__":
    main()
