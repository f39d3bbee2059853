"""Peak memory of ``torchvol.render``'s forward and forward+backward against the number of rays.

The scene of ``bench_quadrature.py`` (128³ heterogeneous density + 3-channel emission, float32,
one pinhole camera, midpoint rule at step 2/256, early termination off) at image sizes 64² …
2048². Each configuration runs in a fresh subprocess, which reports the increase of its peak
RSS (VmHWM) over its RSS with the scene built, for one forward (``no_grad``) and one
forward+backward (``radiance.sum().backward()`` into density and emission).

Two backward strategies: *recompute* (the default, ``render.RECOMPUTE_CHUNKS_IN_BACKWARD``):
each chunk of at most ``max_samples`` lookups is marched again in the backward, so memory stays
that of one chunk plus per-ray state; *keep*: every chunk's intermediates are kept until the
backward (what torchvol did before), run only up to ``--keep-max`` (its memory grows with the
rays: 2048² would need tens of GB). The time cost of recomputing is measured at 256² in
back-to-back pairs of forward+backward, both strategies in one process (median ratio of the
pairs, with a distribution-free ~95 % interval).

Writes ``benchmarks/results/memory.md``. Usage::

    python benchmarks/bench_memory.py            # 64² … 2048², pairs at 256²
    python benchmarks/bench_memory.py --quick    # 64² … 256², few pairs
"""
import argparse
import gc
import json
import statistics
import subprocess
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
import torchvol as tv  # noqa: E402
from harness import (  # noqa: E402
    RESULTS,
    current_rss_kb,
    machine_info,
    malloc_trim,
    median_ci,
    peak_rss_kb,
    reset_peak_rss,
    torchvol_source,
)
from scenes import BOUNDS, make_fields, make_rays  # noqa: E402

render_module = sys.modules["torchvol.render"]
STEP = 2.0 / 256
GRID = 128


def fwd_bwd(density, emission, rays, max_samples=tv.DEFAULT_MAX_SAMPLES):
    density.grad = emission.grad = None
    grid = tv.DenseGrid(density, BOUNDS, emission=emission, validate=False)
    out = tv.render(grid, rays, STEP, background=1.0, stop_transmittance=0.0, max_samples=max_samples)
    out.radiance.sum().backward()


def worker(cfg: dict) -> dict:
    """In a fresh process: peak RSS over the built scene of a forward and a forward+backward."""
    torch.set_num_threads(cfg["threads"])
    render_module.RECOMPUTE_CHUNKS_IN_BACKWARD = cfg["recompute"]
    density, emission = make_fields(GRID, "cpu")
    rays = make_rays(cfg["width"], "cpu")
    density.requires_grad_(True)
    emission.requires_grad_(True)
    c = cfg["width"] // 2
    # Load the code paths, the recomputing backward's too (several chunks: its first use imports
    # torch's compiler stack, ~3 s and some RSS, once per process), before the baseline.
    fwd_bwd(density, emission, rays[c - 1:c + 1, c - 1:c + 1], max_samples=64)
    density.grad = emission.grad = None
    gc.collect()
    malloc_trim()
    base = current_rss_kb()
    reset_peak_rss()
    start = time.perf_counter()
    with torch.no_grad():
        tv.render(tv.DenseGrid(density.detach(), BOUNDS, emission=emission.detach()), rays, STEP, background=1.0,
                  stop_transmittance=0.0)
    t_fwd = time.perf_counter() - start
    peak_fwd = peak_rss_kb()
    gc.collect()
    malloc_trim()
    reset_peak_rss()
    start = time.perf_counter()
    fwd_bwd(density, emission, rays)
    t_bwd = time.perf_counter() - start
    peak_bwd = peak_rss_kb()
    return {"fwd_mb": max(0, peak_fwd - base) / 1024, "fwd_bwd_mb": max(0, peak_bwd - base) / 1024,
            "fwd_s": t_fwd, "fwd_bwd_s": t_bwd}


def run_worker(cfg: dict) -> dict:
    proc = subprocess.run([sys.executable, str(Path(__file__).resolve()), "--_worker", json.dumps(cfg)],
                          capture_output=True, text=True, check=False)
    if proc.returncode != 0:
        print(f"  worker failed ({proc.returncode}): {proc.stderr.strip()[-400:]}", file=sys.stderr)
        nan = float("nan")
        return {"fwd_mb": nan, "fwd_bwd_mb": nan, "fwd_s": nan, "fwd_bwd_s": nan}
    return json.loads(proc.stdout.strip().splitlines()[-1])


def time_pairs(width: int, n_pairs: int, threads: int) -> list:
    """Ratios recompute / keep of forward+backward times, back to back, alternating which goes first."""
    torch.set_num_threads(threads)
    density, emission = make_fields(GRID, "cpu")
    density.requires_grad_(True)
    emission.requires_grad_(True)
    rays = make_rays(width, "cpu")

    def timed(recompute):
        render_module.RECOMPUTE_CHUNKS_IN_BACKWARD = recompute
        start = time.perf_counter()
        fwd_bwd(density, emission, rays)
        return time.perf_counter() - start

    fwd_bwd(density, emission, rays[:4, :4], max_samples=64)  # (first recompute: imports, once)
    timed(True), timed(False)  # warm-up
    ratios, times = [], {True: [], False: []}
    for i in range(n_pairs):
        first = i % 2 == 0
        a = timed(first)
        b = timed(not first)
        t_rec, t_keep = (a, b) if first else (b, a)
        times[True].append(t_rec)
        times[False].append(t_keep)
        ratios.append(t_rec / t_keep)
    render_module.RECOMPUTE_CHUNKS_IN_BACKWARD = True
    return ratios, times


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="64² … 256², 6 pairs")
    parser.add_argument("--threads", type=int, default=torch.get_num_threads())
    parser.add_argument("--keep-max", type=int, default=512, help="largest width run without recomputing")
    parser.add_argument("--pairs", type=int, default=None, help="timing pairs at 256² (default 15, quick 6)")
    parser.add_argument("--_worker", default=None, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args._worker is not None:
        print(json.dumps(worker(json.loads(args._worker))))
        return
    widths = [64, 128, 256] if args.quick else [64, 128, 256, 512, 1024, 2048]
    rows = []
    for width in widths:
        row = {"width": width}
        for recompute in (True, False):
            if not recompute and width > args.keep_max:
                row[recompute] = None
                continue
            row[recompute] = run_worker({"width": width, "recompute": recompute, "threads": args.threads})
            r = row[recompute]
            print(f"{width}² {'recompute' if recompute else 'keep'}: fwd {r['fwd_mb']:.0f} MB, "
                  f"fwd+bwd {r['fwd_bwd_mb']:.0f} MB, {r['fwd_bwd_s']:.2f} s", flush=True)
        rows.append(row)
    n_pairs = args.pairs or (6 if args.quick else 15)
    ratios, times = time_pairs(256, n_pairs, args.threads)
    ratio, lo, hi = median_ci(ratios)
    lines = ["# Peak memory of render: forward and forward+backward against image size", ""]
    lines += machine_info(torch.device("cpu"), args.threads) + [f"- torchvol: {torchvol_source()}", ""]
    lines += [
        f"Scene: {GRID}³ density + 3-channel emission (bench_quadrature.py), float32, one pinhole camera, "
        f"midpoint rule at step 2/256, early termination off, max_samples {tv.DEFAULT_MAX_SAMPLES}. Peak RSS "
        "increase over the built scene (VmHWM), one fresh process per configuration; times are that single run's.",
        "",
        "| image | fwd MB | fwd+bwd MB, recompute | fwd+bwd MB, keep | fwd+bwd s, recompute | fwd+bwd s, keep |",
        "|---|---:|---:|---:|---:|---:|",
    ]
    for row in rows:
        rec, keep = row[True], row[False]
        keep_mb = f"{keep['fwd_bwd_mb']:.0f}" if keep else "—"
        keep_s = f"{keep['fwd_bwd_s']:.2f}" if keep else "—"
        lines.append(f"| {row['width']}² | {rec['fwd_mb']:.0f} | {rec['fwd_bwd_mb']:.0f} | {keep_mb} | "
                     f"{rec['fwd_bwd_s']:.2f} | {keep_s} |")
    lines += [
        "",
        f"Time of recomputing, 256², {n_pairs} back-to-back pairs of forward+backward: recompute / keep "
        f"= {ratio:.3f}× [{lo:.3f}, {hi:.3f}] (median of the pair ratios, ~95 % interval); medians "
        f"{statistics.median(times[True]) * 1e3:.0f} ms recompute, {statistics.median(times[False]) * 1e3:.0f} ms keep.",
        "",
        f"Goal: fwd+bwd peak memory flat past the chunk size (recompute column), at a time cost of at most 1.3× "
        f"the keeping backward at 256²: {'met' if ratio <= 1.3 else 'NOT met'} ({ratio:.3f}×).",
    ]
    text = "\n".join(lines) + "\n"
    print(text)
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / ("memory_quick.md" if args.quick else "memory.md")).write_text(text)


if __name__ == "__main__":
    main()
