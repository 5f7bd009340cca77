"""Benchmark: HOST factorized spatiotemporal attention vs VGGT-style global attention.

One forward pass per chunk (torch.no_grad, eval) at V = 4, 6, 10, 19 views and F = 5 frames,
both attention modes with the same weights, side by side with ratios: seconds per chunk (whole
forward, and the aggregator alone, where the modes differ: the heads are the same) and peak
memory of the whole forward, with the analytic ratio of cross-attention work. The tiny preset always runs; the paper preset (1.0 B parameters) runs with
``--paper`` (default on CUDA) at the views given by ``--paper-views``.

Memory: on CUDA the allocator's peak (torch.cuda.max_memory_allocated) above what the model and
inputs hold; on CPU the process's peak resident set above the level before the forward pass,
sampled every 2 ms (freed heap is trimmed first so earlier runs do not hide it).

Usage: python benchmarks/host.py [--device cpu|cuda] [--quick] [--reps 1] [--paper]
``--quick`` runs V = 4, 6 only and does not append to RESULTS.md. On CUDA the forward pass runs
under bf16 autocast. CPU figures vary a lot on shared machines (the minimum over --reps is kept).
"""

from __future__ import annotations

import argparse
import ctypes
import os
import threading
import time
from typing import Callable

import torch

from models.host import HOST, host_config
from models.host.testing import random_chunk
from results import append_results, markdown_table

PAGE = os.sysconf("SC_PAGE_SIZE")


def _rss() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * PAGE


class PeakRSS:
    """Samples the resident set in a thread; .peak - .base is the growth during the block."""

    def __enter__(self) -> "PeakRSS":
        try:  # hand freed heap back to the OS so this run's growth is visible
            ctypes.CDLL("libc.so.6").malloc_trim(0)
        except OSError:
            pass
        self.base = self.peak = _rss()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()
        return self

    def _run(self) -> None:
        while not self._stop.is_set():
            self.peak = max(self.peak, _rss())
            time.sleep(0.002)

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join()
        self.peak = max(self.peak, _rss())


def measure(model: HOST, views: int, frames: int, device: torch.device, reps: int,
            part: str = "forward") -> tuple[float, float]:
    """(best seconds, peak extra memory in GiB) of one pass: the whole forward or the aggregator only."""
    S = model.config.image_size
    chunk = {k: v.to(device) for k, v in random_chunk(1, frames, views, S).items()}
    autocast = torch.autocast("cuda", dtype=torch.bfloat16) if device.type == "cuda" else torch.autocast(
        "cpu", enabled=False)
    if part == "aggregator":
        images, K = model.prepare_inputs(chunk["images"], chunk["K"])

    def run() -> None:
        with torch.no_grad(), autocast:
            if part == "aggregator":
                model.aggregator(images, K, chunk["world_to_cam"], chunk["frame_ids"])
            else:
                model(**chunk)

    best, peak = float("inf"), 0.0
    for _ in range(reps):
        if device.type == "cuda":
            torch.cuda.synchronize()
            torch.cuda.reset_peak_memory_stats()
            held = torch.cuda.memory_allocated()
            t0 = time.perf_counter()
            run()
            torch.cuda.synchronize()
            best = min(best, time.perf_counter() - t0)
            peak = max(peak, (torch.cuda.max_memory_allocated() - held) / 2**30)
        else:
            with PeakRSS() as mem:
                t0 = time.perf_counter()
                run()
                best = min(best, time.perf_counter() - t0)
            peak = max(peak, (mem.peak - mem.base) / 2**30)
    return best, peak


def cross_attention_flop_ratio(views: int, frames: int) -> float:
    """Global over factorized attention-score work per block's two cross layers: 2FV / (F + V).

    Global: 2 (FVP)^2; factorized: spatial F (VP)^2 + temporal V (FP)^2 (frame layers are equal).
    """
    return 2 * frames * views / (frames + views)


def pair(preset: str, device: torch.device, **overrides) -> tuple[HOST, HOST]:
    """Factorized and global HOST with identical weights (the modes share all parameters)."""
    factorized = host_config(preset, attention="factorized", **overrides).setup().to(device).eval()
    glob = host_config(preset, attention="global", **overrides).setup().to(device).eval()
    glob.load_state_dict(factorized.state_dict())
    return factorized, glob


def table(preset: str, device: torch.device, views: list[int], frames: int, reps: int,
          log: Callable[[str], None]) -> list[list[str]]:
    factorized, glob = pair(preset, device)
    measure(factorized, views[0], 1, device, 1)  # warm-up (kernels, allocator)
    rows = []
    for V in views:
        tf, mf = measure(factorized, V, frames, device, reps)
        tg, mg = measure(glob, V, frames, device, reps)
        af, _ = measure(factorized, V, frames, device, reps, part="aggregator")
        ag, _ = measure(glob, V, frames, device, reps, part="aggregator")
        tokens = V * frames * factorized.config.tokens_per_image
        row = [preset, str(V), str(frames), f"{tokens:,}", f"{cross_attention_flop_ratio(V, frames):.1f}",
               f"{tf:.2f}", f"{tg:.2f}", f"{tg / tf:.2f}", f"{af:.2f}", f"{ag:.2f}", f"{ag / af:.2f}",
               f"{mf:.2f}", f"{mg:.2f}", f"{mg / max(mf, 1e-9):.2f}"]
        log(" | ".join(row))
        rows.append(row)
    return rows


#: The tiny preset as first written (112 px, patch 14, C = 192, 6 blocks, one DPT decoder per
#: output), kept as the baseline of the training-step benchmark.
TINY_112 = dict(image_size=112, patch_size=14, width=192, heads=3, depth=6, dpt_taps=(1, 2, 4, 5), dpt_features=64,
                dpt_out_channels=(32, 64, 128, 128), dpt_shared=False, translation_anchor="none")


def training_step_seconds(overrides: dict, views: int, frames: int, reps: int) -> tuple[float, int]:
    """(best seconds of forward + HOSTLoss + backward + AdamW on one random chunk, parameters)."""
    from models.host.losses import HOSTLoss, HOSTTargets

    model = host_config("tiny", **overrides).setup().train()
    S = model.config.image_size
    chunk = random_chunk(1, frames, views, S)
    targets = HOSTTargets(depth=torch.rand(1, frames, views, S, S) + 0.3, world_to_cam=chunk["world_to_cam"],
                          masks=torch.randint(0, 4, (1, frames, views, S, S)), object_to_world=torch.eye(4).repeat(1, frames, 1, 1),
                          hand_betas=torch.zeros(1, 2, 10), hand_pose=torch.zeros(1, frames, 2, 16, 3),
                          hand_trans=torch.zeros(1, frames, 2, 3))
    criterion, opt = HOSTLoss(), torch.optim.AdamW(model.parameters(), lr=1e-4)
    best = float("inf")
    for _ in range(reps + 1):  # the first is a warm-up
        t0 = time.perf_counter()
        loss = criterion(model(**chunk), targets).total
        opt.zero_grad()
        loss.backward()
        opt.step()
        best = min(best, time.perf_counter() - t0)
    return best, sum(p.numel() for p in model.parameters())


def training_table(reps: int) -> str:
    header = ["preset", "V", "F", "parameters (M)", "step s", "vs 112 px preset"]
    rows = []
    for V in (4, 6):
        before, n_before = training_step_seconds(TINY_112, V, 5, reps)
        now, n_now = training_step_seconds({}, V, 5, reps)
        rows.append(["tiny (112 px, C 192, 6 blocks, 3 DPT decoders; before)", str(V), "5", f"{n_before / 1e6:.2f}",
                     f"{before:.2f}", "1.00x"])
        rows.append(["tiny (64 px, C 128, 4 blocks, shared DPT; shipped)", str(V), "5", f"{n_now / 1e6:.2f}",
                     f"{now:.2f}", f"{before / now:.2f}x faster"])
        print(rows[-2], rows[-1])
    return ("One training step (forward + HOSTLoss + backward + AdamW) on a random chunk, CPU, best of "
            f"{reps} after a warm-up.\n\n" + markdown_table(header, rows))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    parser.add_argument("--quick", action="store_true", help="V = 4, 6 only; nothing appended to RESULTS.md")
    parser.add_argument("--reps", type=int, default=1)
    parser.add_argument("--frames", type=int, default=5)
    parser.add_argument("--paper", action="store_true", default=None, help="also run the paper preset")
    parser.add_argument("--paper-views", type=int, nargs="+", default=None)
    parser.add_argument("--train-step", action="store_true", help="only the training-step table (CPU)")
    args = parser.parse_args()
    if args.train_step:
        body = training_table(max(args.reps, 2))
        print(body)
        if not args.quick:
            append_results("HOST tiny preset: training step (benchmarks/host.py --train-step)", body)
        return
    if args.device == "cuda" and not torch.cuda.is_available():
        parser.error("--device cuda asked for, but torch sees no CUDA device")
    device = torch.device(args.device)
    views = [4, 6] if args.quick else [4, 6, 10, 19]
    run_paper = args.paper if args.paper is not None else device.type == "cuda"
    paper_views = args.paper_views or (views if device.type == "cuda" else [4])
    torch.manual_seed(0)
    header = ["preset", "V", "F", "tokens", "cross-attn FLOPs global/fact.", "forward fact. s", "forward global s",
              "ratio", "aggregator fact. s", "aggregator global s", "ratio", "peak fact. GiB", "peak global GiB",
              "ratio"]
    print(" | ".join(header))
    rows = table("tiny", device, views, args.frames, args.reps, print)
    if run_paper:
        rows += table("paper", device, paper_views, args.frames, args.reps, print)
    mem_note = ("peak CUDA memory above model + inputs" if device.type == "cuda"
                else "peak resident-set growth during the forward pass")
    body = (f"One forward pass per chunk (no_grad{', bf16 autocast' if device.type == 'cuda' else ''}), "
            f"device {device.type}, best of {args.reps}; memory = {mem_note}. Same weights in both modes; "
            f"'aggregator' times the embeddings and blocks without the heads.\n\n"
            + markdown_table(header, rows))
    print()
    print(body)
    if not args.quick:
        append_results("HOST factorized vs global attention", body)


if __name__ == "__main__":
    main()
