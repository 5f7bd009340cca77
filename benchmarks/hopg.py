"""Benchmark: HOPG — rigid fields on an object-only capture, and the whole per-sequence job.

1. Time of one full HOPG optimisation step: a temporal batch of 5 frames x 17 training
   views at 128x128 (forward + backward + Adam), decomposed appearance.
2. A fit at the benchmark's default size (``--size``, ``--steps``, ``--views-per-frame``):
   starting from the GT canonical surface sampled to points (mid-grey colours) and GT poses
   perturbed by 3 deg / 5 mm, for the decomposed model and the 3DGS SH-colour baseline (both with the
   coarse-to-fine L1 levels for the first two thirds of the steps):
   median pose errors, held-out PSNR (4 of 21 views) and albedo PSNR on object pixels.

3. ``--parts job``: the ``cpu`` profile job (``tasks.hopg.run_hopg``) on a synthetic capture with
   two hands (21 views x 30 frames at 128 px) from GT-perturbed inputs (object 3 deg / 5 mm, hand
   joints 10 deg, hand 5 mm): wall time, time per step next to the paper's ~0.6 s on an A100, and
   the issue's figures against their targets; ``--ablations`` adds the job without the offline
   collision phase (penetration), with the baseline colour model (albedo) and with surface ARAP
   in place of Tet-ARAP (canonical hand volume kept, % of the GT shape's rest volume), and the
   job started from exact inputs (the profile's ceiling: how far poses drift from ground truth).
   The object's rotation error is also split into the turn about its near-symmetry axis (where it
   has one: ``models.hopg.evaluate.near_symmetry_axis``) and the rest.

4. ``--parts collision``: the offline collision phase alone on the job's start state of the seed-7
   capture (perturbed hands 12 mm deep in the object): penetration, displacement and time for the
   cpu profile's iterations before (60) and now (200), with and without the pull-back, and the
   paper's 1000.

5. ``--parts profile``: one ``cpu``-profile job step (5 frames x 3 views, two hands, key light;
   ``hopg_step_profile.py``) broken down by part, forward and backward apart, in ms. With
   ``--baseline REV`` the same measurement of the code at git revision REV runs beside it (a
   temporary worktree, this harness) and the table shows both and their ratio.

``--from-gt`` starts the fit at the GT poses (how far the model's own optimum lies from them) and
``--set KEY=VALUE`` overrides a FitConfig setting of the fit (a schedule variant, one command).

Usage: python benchmarks/hopg.py [--parts step,fit,job,collision,profile] [--baseline REV] [--ablations] [--quick] [--steps 300] [--size 128]
       [--views-per-frame 4] [--points 3000] [--seed 17] [--from-gt] [--set KEY=VALUE ...] [--threads 1]
       [--job-seed 5] [--job-object random|box|mug|blob|tool|torus|...]
Without ``--quick`` the tables are appended to benchmarks/RESULTS.md.
"""

from __future__ import annotations

import argparse
import ast
import shutil
import tempfile
import time
from dataclasses import fields, replace
from pathlib import Path

import numpy as np
import torch

from models.hopg.evaluate import albedo_psnr, error_by_region, pose_errors
from models.hopg.fields import BackgroundField, ObjectField
from models.hopg.figures import save_panels, scene_panels
from models.hopg.fit import FitConfig, SceneFit, photometric_loss
from models.hopg.losses import LossWeights, normal_depth_consistency, pose_smoothness, psnr
from models.hopg.optim import build_optimizer
from models.hopg.scene import camera_centres, render_frame
from models.hopg.sun import SunLight, rig_up
from results import append_results, markdown_table
from tasks.hopg_problem import HELD_OUT, Problem, build_problem

DEFAULT_APPEARANCES = "decomposed,baseline"
"""The fit part's appearance models; the docs picture shows both, so only that run redraws it."""


def time_full_step(problem: Problem, train: list[int], reps: int, learn_scales: bool = False,
                   sun: bool = False) -> tuple[float, float]:
    """(one-off backdrop build s, seconds of one step): 5 frames x the ``train`` views, forward +
    backward + Adam. learn_scales=True renders the background with the object every time (before);
    sun=True adds the key light with its ray-cast shadows (``models.hopg.sun``)."""
    t = lambda a: torch.as_tensor(np.asarray(a), dtype=torch.float32)  # noqa: E731
    obj = ObjectField(t(problem.points), t(problem.normals), t(problem.colours).clamp(0.02, 0.98),
                      torch.as_tensor(problem.init_poses))
    w2c, K = t(problem.world_to_cam), t(problem.K)
    bg = BackgroundField(camera_centres(w2c).mean(0), 10.0, 2000, learn_scales=learn_scales)
    light = SunLight(rig_up(w2c)) if sun else None
    modules = {"object": obj, "background": bg} | ({"sun": light} if sun else {})
    opt = build_optimizer(modules)
    target = t(problem.images) / 255.0
    H, W = target.shape[2:4]
    t0 = time.perf_counter()
    if bg.static:
        bg.backdrop(w2c[train], K[train], W, H)
    build = time.perf_counter() - t0
    w = LossWeights()
    best = float("inf")
    for _ in range(reps):
        t0 = time.perf_counter()
        opt.zero_grad()
        for f in range(5):
            r = render_frame(obj, bg, f, w2c[train], K[train], W, H, sun=light)
            loss = photometric_loss(r.image, target[f, train], w) + w.normal * normal_depth_consistency(
                r.output.normals, r.output.pgsr_depth, r.output.alpha, K[train])
            (loss / 5).backward()
        (w.smooth * pose_smoothness(obj.poses(torch.arange(5)), obj.means.detach())).backward()
        opt.step()
        best = min(best, time.perf_counter() - t0)
    return build, best


def fit_figures(problem: Problem, train: list[int], appearance: str, steps: int, views_per_frame: int,
                **overrides) -> dict:
    """The rigid fit's figures; ``overrides`` replace the benchmark's FitConfig settings (experiments)."""
    # Appearance settles for a fifth of the run before poses move; every rate decays to 1 %: Adam's
    # steps are ~lr whatever the gradient, so only a small final rate lets poses settle (at 0.1 the
    # pose noise floor from random view subsets was ~1 deg / 1.3 mm even when started at GT).
    # The coarse-to-fine levels for the first two thirds: without them the texture learnt in the
    # warm-up pins the offset all frames share (0.45 deg / 1.33 mm; RESULTS.md 2026-12-18 15:50).
    # Fading them out over the whole fit with twice the rotation rate helps this capture (seed 17)
    # and seed 18 but not seed 19 (RESULTS.md 2026-12-18 19:25), so the schedule stays.
    cfg = FitConfig(steps=steps, views_per_frame=views_per_frame, appearance=appearance, lr_final_factor=0.01,
                    background_splats=1000, pose_warmup_steps=steps // 5, coarse_to_fine_steps=2 * steps // 3,
                    backend="tile")
    cfg = replace(cfg, **overrides)
    t0 = time.perf_counter()
    fit = SceneFit(problem.images, problem.K, problem.world_to_cam, problem.init_poses, problem.points,
                   problem.normals, problem.colours, train, cfg)
    fit.run()
    res = fit.result()
    seconds = time.perf_counter() - t0
    t = lambda a: torch.as_tensor(np.asarray(a), dtype=torch.float32)  # noqa: E731
    w2c, K = t(problem.world_to_cam), t(problem.K)
    rot, trans = pose_errors(res.poses, problem.gt_poses)
    with torch.no_grad():
        pred = torch.stack([render_frame(res.object_field, res.background, f, w2c[HELD_OUT], K[HELD_OUT],
                                         problem.images.shape[3], problem.images.shape[2],
                                         antialias=cfg.antialias).image.clamp(0, 1)
                            for f in range(len(problem.images))])
    labels = 3 * torch.as_tensor(problem.object_mask[:, HELD_OUT]).long()
    target = t(problem.images[:, HELD_OUT]) / 255.0
    regions = error_by_region(pred, target, labels)
    return {"rot": float(np.median(rot)), "trans": float(np.median(trans)), "regions": format_regions(regions),
            "psnr": psnr(pred, target),
            "albedo": albedo_psnr(res.object_field, t(problem.albedo), torch.as_tensor(problem.object_mask),
                                  w2c, K, HELD_OUT, antialias=cfg.antialias),
            "seconds": seconds, "lpips": res.lpips, "pruned": res.pruned,
            "panels": scene_panels(fit, 2, HELD_OUT[1], problem.albedo[2, HELD_OUT[1]])}


def format_regions(regions: dict[str, dict[str, float]]) -> str:
    """``region PSNR (share of the error)`` for each region of ``error_by_region``."""
    return ", ".join(f"{name} {r['psnr_db']:.1f} ({100 * r['error_share']:.0f} %)" for name, r in regions.items())


def fit_overrides(pairs: list[str]) -> dict:
    """``KEY=VALUE`` strings -> FitConfig overrides (values as Python literals), refusing unknown keys."""
    known = {f.name for f in fields(FitConfig)} - {"appearance"}  # that one is --appearances
    out = {}
    for pair in pairs:
        key, sep, value = pair.partition("=")
        if not sep or key not in known:
            raise SystemExit(f"--set {pair!r}: expected KEY=VALUE with KEY a FitConfig setting ({', '.join(sorted(known))})")
        try:
            out[key] = ast.literal_eval(value)
        except (ValueError, SyntaxError):
            out[key] = value  # a plain string, e.g. backend=dense
    return out


JOB_TARGETS = {"heldout_psnr_db": ">= 30", "hand_mpvpe_mm_after": "<= 4 and < before / 2",
               "object_rotation_err_deg_after": "<= 0.5", "object_translation_err_mm_after": "<= 1",
               "max_penetration_mm": "<= 1", "surface_accuracy_mm_median": "<= 2.35 (paper)"}


def job_rows(root: Path, ablations: bool, quick: bool, skip_main: bool = False,
             only: str | None = None, seed: int = 5, obj: str = "random",
             steps: int | None = None) -> tuple[list[list[str]], str]:
    """Run the cpu-profile job (and its ablations) on a synthetic capture with two hands
    (seed 5's object is a torus; ``obj`` picks another)."""
    from storage.asset_store import AssetStore
    from storage.capture_store import CaptureStore
    from tasks.hopg import PROFILES, run_hopg
    from tasks.hopg_inputs import GtNoise
    from tasks.synth.capture import SynthConfig, write_synthetic_capture

    captures, assets = CaptureStore(root / "captures"), AssetStore(root / "assets")
    views, frames, size = (9, 6, 48) if quick else (21, 30, 128)
    write_synthetic_capture(captures, SynthConfig(views=views, frames=frames, size=size, hands=2, seed=seed, object=obj), "job")
    profile = replace(PROFILES["cpu"], steps=4) if quick else PROFILES["cpu"]
    if steps is not None and not quick:  # a shorter (or longer) schedule of the same shape
        profile = profile.with_steps(steps)
    cases = [] if skip_main else [("HOPG job, cpu profile", {})]
    if ablations:
        cases += [("ablation: no offline collision phase", {"collisions": False}),
                  ("ablation: baseline colour model", {"appearance": "baseline"}),
                  ("ablation: surface ARAP (not tet)", {"arap": "surface"}),
                  # The profile's ceiling: started at ground truth, how far the fit drifts and what PSNR it reaches.
                  ("reference: exact inputs (no noise)", {"from_gt_noise": GtNoise(0.0, 0.0, 0.0, 0.0, 0.0)})]
    if only:  # run the cases whose label contains this text (two processes can then share the cores)
        cases = [c for c in cases if only in c[0]]
    rows = []
    for label, kw in cases:
        t0 = time.perf_counter()
        m = run_hopg("job", assets, captures, **{"profile": profile, "from_gt_noise": GtNoise(), **kw})
        wall = time.perf_counter() - t0
        if not kw and not quick and m.get("preview_png"):  # the main case's before/after picture
            shutil.copyfile(m["preview_png"], Path(__file__).resolve().parents[1] / "docs" / "hopg_job.png")
        rows.append([label, f"{wall:.0f} s", f"{m['seconds_per_step']:.2f} s ({m['seconds_per_step'] / 0.6:.1f}x the paper's 0.6 s)",
                     f"{m['heldout_psnr_db']:.2f}", f"{m['object_rotation_err_deg_after']:.2f} / {m['object_translation_err_mm_after']:.2f}, "
                     f"{m.get('object_surface_displacement_mm_after', float('nan')):.2f}", symmetry_split(m),
                     f"{m['hand_mpvpe_mm_before']:.2f} -> {m['hand_mpvpe_mm_after']:.2f}", f"{m.get('max_penetration_mm', float('nan')):.2f}",
                     f"{m.get('surface_accuracy_mm_median', float('nan')):.2f}", f"{m.get('object_albedo_psnr_db', float('nan')):.2f}",
                     f"{m.get('hand_volume_kept_pct_mean', float('nan')):.2f} / {m.get('hand_volume_kept_pct_min', float('nan')):.2f}",
                     format_regions({r: {"psnr_db": m[f"heldout_psnr_db_{r}"], "error_share": m[f"heldout_error_share_{r}"]}
                                     for r in ("background", "hands", "object", "edges") if f"heldout_psnr_db_{r}" in m}),
                     f"{m.get('object_frames_kept_from_input', float('nan')):.0f}", phase_seconds(m)])
    rows.append(["target (issue 7)", "minutes", "", ">= 30", "<= 0.5 / <= 1 (no target)", "", "<= 4, < half", "<= 1", "<= 2.35", "decomposed > baseline",
                 "tet closer to 100 than surface", "", "", "<= 300 s in all (issue 35)"])
    note = (f"Capture: {views} views x {frames} frames at {size} px, two hands, seed {seed}, object {obj}; 4 held-out views; "
            f"profile {profile.name}: {profile.steps} steps x 5 frames x {profile.views_per_frame} views.")
    return rows, note


def phase_seconds(m: dict) -> str:
    """The job's wall seconds by phase (``seconds_<phase>`` metrics), largest first."""
    phases = {k[len("seconds_"):]: v for k, v in m.items() if k.startswith("seconds_") and k != "seconds_per_step"}
    return ", ".join(f"{k} {v:.0f}" for k, v in sorted(phases.items(), key=lambda kv: -kv[1]))


def symmetry_split(m: dict) -> str:
    """``about / off`` the object's near-symmetry axis (median degrees), or "none" without one."""
    about = m.get("object_rotation_err_deg_after_about_symmetry_axis")
    return "none" if about is None else f"{about:.2f} / {m['object_rotation_err_deg_after_off_symmetry_axis']:.2f}"


COLLISION_CASES = ((60, 0), (60, 6), (200, 6), (1000, 6))
"""(iterations, pull-back bisections) of the collision part: the cpu profile before and now, and the paper's 1000."""


def collision_rows(root: Path, quick: bool) -> tuple[list[list[str]], str]:
    """The offline collision phase on the job's start state of a capture whose perturbed hands
    penetrate deeply (seed 7: 12 mm), per (iterations, pull-back) case."""
    from models.hand.collision import resolve_collisions
    from storage.capture_store import CaptureStore
    from tasks.hopg import PROFILES, build_fit, evenly_spaced_views
    from tasks.hopg_inputs import GtNoise, inputs_from_gt_noise
    from tasks.synth.capture import SynthConfig, write_synthetic_capture

    views, frames = (9, 6) if quick else (21, 30)
    capture = write_synthetic_capture(CaptureStore(root / "captures"),  # images play no part: 32 px
                                      SynthConfig(views=views, frames=frames, size=32, hands=2, seed=7), "collide")
    prof = PROFILES["cpu"]
    held = evenly_spaced_views(capture.n_views, prof.held_out_views)
    train = [v for v in range(capture.n_views) if v not in held]
    fit = build_fit(inputs_from_gt_noise(capture, GtNoise(), prof.max_size, train), prof, 0, None, "decomposed",
                    True, train)
    poses = fit.obj.poses().detach().double()
    rows, first = [], None
    for iterations, pullback in COLLISION_CASES[:2] if quick else COLLISION_CASES:
        t0 = time.perf_counter()
        reports = []
        for side in fit.hands.sides:
            h = fit.hands.hands[side]
            shown = torch.as_tensor(np.nonzero(fit.hand_present[side])[0])
            with torch.no_grad():
                pose, transl = h.pose(shown).detach(), h.transl(shown).detach()
            reports.append(resolve_collisions(h.volumetric, h.volumetric.betas, pose, transl, fit.reference,
                                              iterations=iterations, object_to_world=poses[shown].to(pose.dtype),
                                              pullback_steps=pullback)[2])
        seconds = time.perf_counter() - t0
        first = first or seconds
        rows.append([f"{iterations} iterations, {'pull-back' if pullback else 'no pull-back'}",
                     f"{seconds:.1f} s ({seconds / first:.2f}x)", str(max(r.iterations for r in reports)),
                     f"{max(r.max_penetration_before_mm for r in reports):.2f} -> "
                     f"{max(r.max_penetration_after_mm for r in reports):.2f}",
                     f"{np.mean([r.mean_displacement_mm for r in reports]):.2f}"])
    rows.append(["target (issue 7)", "", "paper: 1000", "<= 1", "<= 3"])
    note = (f"Seed-7 capture ({views} views x {frames} frames, two hands), `GtNoise()` inputs: the hands and object "
            "poses the cpu-profile job starts from, against the GT object mesh; both hands, every frame that shows them.")
    return rows, note


def profile_section(baseline: str | None, reps: int) -> tuple[str, str]:
    """The step profile of this tree (and of ``baseline`` beside it): (table, note)."""
    import hopg_step_profile as hsp

    runs = {}
    order = ([("baseline", baseline)] if baseline else []) + [("this tree", None)]
    with tempfile.TemporaryDirectory() as tmp:
        for label, rev in order:
            runs[label] = hsp.measure_revision(rev, Path(tmp), reps)
    now = runs["this tree"]
    base = runs.get("baseline")
    rows = hsp.comparison_rows(now, base)
    header = ["part", "fwd ms", "bwd ms", "total ms", "share", "top-level ops"]
    if base:
        header = ["part", "baseline ms (fwd / bwd)", "now ms (fwd / bwd)", "now / baseline", "share now", "ops baseline -> now"]
    steps = now["profile"]["steps"]
    note = (f"One cpu-profile step = 5 frames x 3 views at 128 px, two hands, key light, backdrop, normal-depth term on "
            f"one of the {steps} profiled steps (the profile's every second step); capture 21 views x 10 frames, seed 5; "
            f"step counter at 100 (poses move). 1 torch thread. Times are each op's own CPU time in a profiled run "
            f"(means over {steps} steps); backward ops are counted to the part whose forward op made them. "
            f"Unprofiled steps, wall / process CPU ms: this tree {[round(w) for w in now['walls_ms']]} / "
            f"{[round(w) for w in now.get('cpus_ms', [])]}"
            + (f"; baseline ({baseline}) {[round(w) for w in base['walls_ms']]} / {[round(w) for w in base.get('cpus_ms', [])]}"
               if base else "") + ". The two trees run one after the other in child processes of one run.")
    return markdown_table(header, rows), note


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="tiny sizes, nothing appended")
    ap.add_argument("--parts", default="step,fit,job", help="comma-separated: step, fit, job, collision")
    ap.add_argument("--ablations", action="store_true",
                    help="job without collisions, with the baseline colours and with surface ARAP")
    ap.add_argument("--only-ablations", action="store_true", help="with --ablations: skip the main job run")
    ap.add_argument("--only", help="with --parts job: only the cases whose label contains this text, "
                    "e.g. 'surface ARAP' or 'cpu profile'")
    ap.add_argument("--job-seed", type=int, default=5, help="seed of the job's synthetic capture (5: a torus)")
    ap.add_argument("--job-steps", type=int, help="the job's cpu profile over this many steps (HopgProfile.with_steps: "
                    "warm-up and levels keep their share)")
    ap.add_argument("--job-object", default="random", help="the job capture's object (random: the seed's choice)")
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--size", type=int, default=128)
    ap.add_argument("--views-per-frame", type=int, default=4)
    ap.add_argument("--points", type=int, default=3000)
    ap.add_argument("--seed", type=int, default=17, help="seed of the fit's synthetic capture (17: strong specular)")
    ap.add_argument("--from-gt", action="store_true", help="start the fit at the GT poses (the model's ceiling)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="override a FitConfig setting of the fit part (repeatable)")
    ap.add_argument("--appearances", default=DEFAULT_APPEARANCES, help="appearance models of the fit part")
    ap.add_argument("--step-reps", type=int, default=1)
    ap.add_argument("--threads", type=int, default=1, help="torch threads (1 is fastest on a shared CPU)")
    ap.add_argument("--baseline", help="with --parts profile: a git revision profiled beside this tree")
    ap.add_argument("--profile-reps", type=int, default=4, help="unprofiled steps timed per tree (--parts profile)")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    if args.quick:
        args.steps, args.size, args.points = 4, 32, 500
    parts = set(args.parts.split(","))
    train = [v for v in range(21) if v not in HELD_OUT]
    rows = []
    lpips_note, fit_capture = "", ""
    with tempfile.TemporaryDirectory() as tmp:
        if "step" in parts:
            step_size = 32 if args.quick else 128
            step_problem = build_problem(Path(tmp) / "step", step_size, 5, args.points)
            build_s, step_s = time_full_step(step_problem, train, args.step_reps)
            _, joint_s = time_full_step(step_problem, train, 1, learn_scales=True)
            label = f"one HOPG step, 5 frames x 17 views, {step_size}px, {args.points} obj + 2000 bg splats"
            rows.append([f"{label}, background jointly rendered (before)", f"{joint_s:.1f} s", "", "", "", "", ""])
            rows.append([f"{label}, static backdrop (built once: {build_s:.1f} s)",
                         f"{step_s:.1f} s ({joint_s / step_s:.1f}x faster)", "", "", "", "", ""])
            few = train[::6]  # the cpu profile's 3 views per frame: the key light's cost is per frame
            _, plain_s = time_full_step(step_problem, few, args.step_reps)
            _, sun_s = time_full_step(step_problem, few, args.step_reps, sun=True)
            label = f"one HOPG step, 5 frames x {len(few)} views, {step_size}px, {args.points} obj + 2000 bg splats"
            rows.append([f"{label}, static backdrop", f"{plain_s:.2f} s", "", "", "", "", ""])
            rows.append([f"{label}, with the key light's shadows", f"{sun_s:.2f} s ({sun_s / plain_s:.2f}x)",
                         "", "", "", "", ""])
        if "fit" in parts:
            problem = build_problem(Path(tmp) / "fit", args.size, 5, args.points, seed=args.seed)
            overrides = fit_overrides(args.set)
            if args.from_gt:
                problem.init_poses = problem.gt_poses.copy()
            fit_capture = (f"Synthetic box, checker texture, seed {args.seed} (roughness {problem.roughness:.2f}, "
                           f"specular {problem.specular:.2f}), ")
            r0, t0 = pose_errors(problem.init_poses, problem.gt_poses)
            rows.append(["initial poses", "", f"{np.median(r0):.2f}", f"{np.median(t0):.2f}", "", "", ""])
            panels = []
            for appearance in args.appearances.split(","):
                fig = fit_figures(problem, train, appearance, args.steps, args.views_per_frame, **overrides)
                panels.append(fig["panels"])
                variant = "".join([", from GT poses" if args.from_gt else ""] + [f", {k}={v}" for k, v in overrides.items()])
                rows.append([f"fit {appearance}, {args.size}px, {args.steps} steps x 5 frames x {args.views_per_frame} views{variant}",
                             f"{fig['seconds']:.0f} s", f"{fig['rot']:.2f}", f"{fig['trans']:.2f}", f"{fig['psnr']:.2f}",
                             f"{fig['albedo']['aligned']:.2f} ({fig['albedo']['raw']:.2f} raw)", fig["regions"]])
                lpips_note = fig["lpips"]
            rows.append(["target (issue 6)", "", "<= 0.5", "<= 1", ">= 30", "decomposed > baseline", ""])
            default_fit = args.appearances == DEFAULT_APPEARANCES and args.seed == 17 and not (args.from_gt or overrides)
            if not args.quick and default_fit:
                # the benchmark's own fit only; held-out view 5, frame 2: decomposed (top) and baseline (bottom)
                print(save_panels(panels, Path(__file__).resolve().parents[1] / "docs" / "hopg_rigid_fit.png"))
        if rows:
            header = ["case", "time", "median rot err (deg)", "median trans err (mm)", "held-out PSNR (dB)",
                      "albedo PSNR, scale-aligned (dB)", "held-out PSNR by region, dB (share of the error)"]
            table = markdown_table(header, rows)
            print(table)
            print(lpips_note)
            if not args.quick:
                scene = f"{fit_capture}21 views (4 held out), 5 frames at 30 fps, 600 deg/s peak rotation, tile backend on CPU."
                append_results("HOPG rigid fields: step time and synthetic fit (benchmarks/hopg.py)",
                               table + "\n\n" + (f"{lpips_note}. " if lpips_note else "") + scene)
        if "collision" in parts:
            coll, note = collision_rows(Path(tmp) / "collision", args.quick)
            table = markdown_table(["case", "time", "iterations run", "max penetration before -> after (mm)",
                                    "mean displacement (mm)"], coll)
            print(table)
            print(note)
            if not args.quick:
                append_results("HOPG offline collision phase (benchmarks/hopg.py --parts collision)", table + "\n\n" + note)
        if "profile" in parts:
            table, note = profile_section(args.baseline, 2 if args.quick else args.profile_reps)
            print(table)
            print(note)
            if not args.quick:
                append_results("HOPG step profile by part, cpu profile (benchmarks/hopg.py --parts profile)",
                               table + "\n\n" + note)
        if "job" in parts:
            job, note = job_rows(Path(tmp) / "job", args.ablations, args.quick, args.only_ablations, args.only,
                                 args.job_seed, args.job_object, args.job_steps)
            header = ["case", "wall", "time per step", "held-out PSNR (dB)", "object rot / trans err (deg / mm), surface displacement (mm)",
                      "object rot about / off its symmetry axis (deg)",
                      "hand MPVPE before -> after (mm)", "max penetration (mm)", "surface accuracy median (mm)",
                      "object albedo PSNR (dB)", "hand volume kept mean / min (% of GT)",
                      "held-out PSNR by region, dB (share of the error)",
                      "object frames kept from input (held-out error)", "job seconds by phase"]
            table = markdown_table(header, job)
            print(table)
            print(note)
            if not args.quick:
                append_results("HOPG per-sequence job, cpu profile (benchmarks/hopg.py --parts job)", table + "\n\n" + note)


if __name__ == "__main__":
    main()
