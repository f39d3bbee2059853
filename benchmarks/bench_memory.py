"""Peak memory of ``torchvol.render``'s forward and forward+backward against the number of rays.

The scene of ``bench_quadrature.py`` (128³ heterogeneous density + 3-channel emission, float32,
one pinhole camera, midpoint rule at step 2/256, early termination off) at image sizes 64² …
2048². Each configuration runs in a fresh subprocess, which reports the increase of its peak
RSS (VmHWM) over its RSS with the scene built, for one forward (``no_grad``) and one
forward+backward (``radiance.sum().backward()`` into density and emission).

Two backward strategies: *recompute* (the default, ``PlacementPolicy.recompute_chunks_in_backward``):
each chunk of at most ``max_samples`` lookups is marched again in the backward, so memory stays
that of one chunk plus per-ray state; *keep*: every chunk's intermediates are kept until the
backward (what torchvol did before), run only up to ``--keep-max`` (its memory grows with the
rays: 2048² would need tens of GB). The time cost of recomputing is measured at 256² in
back-to-back pairs of forward+backward, both strategies in one process (median ratio of the
pairs, with a distribution-free ~95 % interval).

Two parts (``--parts``, default both): ``sizes``, the peak memory against image size, and
``pairs``, the time cost of recomputing. Writes ``benchmarks/results/memory.md`` (``--quick``:
``memory_quick.md``). Usage::

    python benchmarks/bench_memory.py            # 64² … 2048², pairs at 256²
    python benchmarks/bench_memory.py --quick    # 64² … 256², few pairs
"""
import argparse
import json
import statistics
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
import torchvol as tv  # noqa: E402
from harness import (  # noqa: E402
    RESULTS, apply_machine_options, benchmark_parser, machine_info, markdown_table, measured, median_ci, paired,
    run_worker, settled_rss_kb, torchvol_source, write_markdown,
)
from scenes import BOUNDS, fwd, fwd_bwd, make_fields, make_rays  # noqa: E402

STEP = 2.0 / 256
GRID = 128
PARTS = {
    "sizes": "peak memory of fwd and fwd+bwd against image size, recomputing and keeping (a fresh process each)",
    "pairs": "the time cost of recomputing: back-to-back pairs of fwd+bwd at 256²",
}


def worker(cfg: dict) -> dict:
    """In a fresh process: peak RSS over the built scene of a forward and a forward+backward."""
    torch.set_num_threads(cfg["threads"])
    policy = tv.PlacementPolicy(recompute_chunks_in_backward=cfg["recompute"])
    density, emission = make_fields(GRID, "cpu")
    rays = make_rays(cfg["width"], "cpu")
    density.requires_grad_(True)
    emission.requires_grad_(True)
    c = cfg["width"] // 2
    # Load the code paths, the recomputing backward's too (several chunks: its first use imports
    # torch's compiler stack, ~3 s and some RSS, once per process), before the baseline.
    fwd_bwd(density, emission, rays[c - 1:c + 1, c - 1:c + 1], STEP, stop_transmittance=0.0, max_samples=64,
            policy=policy)
    density.grad = emission.grad = None
    base = settled_rss_kb()
    _, t_fwd, fwd_mb = measured(lambda: fwd(tv.DenseGrid(density.detach(), BOUNDS, emission=emission.detach()), rays,
                                            STEP, stop_transmittance=0.0, policy=policy), base_kb=base)
    _, t_bwd, fwd_bwd_mb = measured(lambda: fwd_bwd(density, emission, rays, STEP, stop_transmittance=0.0,
                                                    policy=policy), base_kb=base)
    return {"fwd_mb": fwd_mb, "fwd_bwd_mb": fwd_bwd_mb, "fwd_s": t_fwd, "fwd_bwd_s": t_bwd}


def bench_sizes(widths, keep_max, threads) -> list:
    """Part ``sizes``: one fresh worker per width and strategy (keeping only up to ``keep_max``)."""
    nan = float("nan")
    rows = []
    for width in widths:
        row = {"width": width}
        for recompute in (True, False):
            if not recompute and width > keep_max:
                row[recompute] = None
                continue
            row[recompute] = run_worker(__file__, "--_worker", {"width": width, "recompute": recompute,
                                                                "threads": threads},
                                        {"fwd_mb": nan, "fwd_bwd_mb": nan, "fwd_s": nan, "fwd_bwd_s": nan})
            r = row[recompute]
            print(f"{width}² {'recompute' if recompute else 'keep'}: fwd {r['fwd_mb']:.0f} MB, "
                  f"fwd+bwd {r['fwd_bwd_mb']:.0f} MB, {r['fwd_bwd_s']:.2f} s", flush=True)
        rows.append(row)
    return rows


def time_pairs(width: int, n_pairs: int, threads: int):
    """Part ``pairs``: forward+backward recomputing against keeping, back to back, alternating which goes
    first (``harness.paired``: ratios recompute / keep)."""
    torch.set_num_threads(threads)
    density, emission = make_fields(GRID, "cpu")
    density.requires_grad_(True)
    emission.requires_grad_(True)
    rays = make_rays(width, "cpu")

    def strategy(recompute):
        policy = tv.PlacementPolicy(recompute_chunks_in_backward=recompute)

        def run():
            fwd_bwd(density, emission, rays, STEP, stop_transmittance=0.0, policy=policy)
        return run

    fwd_bwd(density, emission, rays[:4, :4], STEP, stop_transmittance=0.0, max_samples=64)  # (first recompute: imports, once)
    return paired(strategy(True), strategy(False), n_pairs, torch.device("cpu"))  # (one warm-up run of each first)


def main():
    parser = benchmark_parser(__doc__, "64² … 256², 6 pairs", PARTS, device=False)
    parser.add_argument("--keep-max", type=int, default=512, help="largest width run without recomputing")
    parser.add_argument("--pairs", type=int, default=None, help="timing pairs at 256² (default 15, quick 6)")
    parser.add_argument("--_worker", default=None, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args._worker is not None:
        print(json.dumps(worker(json.loads(args._worker))))
        return
    _, threads = apply_machine_options(args)
    rows = pairs = None
    if "sizes" in args.parts:
        rows = bench_sizes([64, 128, 256] if args.quick else [64, 128, 256, 512, 1024, 2048], args.keep_max, threads)
    n_pairs = args.pairs or (6 if args.quick else 15)
    if "pairs" in args.parts:
        pairs = time_pairs(256, n_pairs, threads)

    lines = ["# Peak memory of render: forward and forward+backward against image size", ""]
    lines += machine_info(torch.device("cpu"), threads) + [f"- torchvol: {torchvol_source()}", ""]
    if rows:
        lines += [
            f"Scene: {GRID}³ density + 3-channel emission (bench_quadrature.py), float32, one pinhole camera, "
            f"midpoint rule at step 2/256, early termination off, max_samples {tv.DEFAULT_MAX_SAMPLES}. Peak RSS "
            "increase over the built scene (VmHWM), one fresh process per configuration; times are that single run's.",
            "",
        ]
        cells = []
        for row in rows:
            rec, keep = row[True], row[False]
            cells.append([f"{row['width']}²", f"{rec['fwd_mb']:.0f}", f"{rec['fwd_bwd_mb']:.0f}",
                          f"{keep['fwd_bwd_mb']:.0f}" if keep else "—", f"{rec['fwd_bwd_s']:.2f}",
                          f"{keep['fwd_bwd_s']:.2f}" if keep else "—"])
        lines += markdown_table(["image", "fwd MB", "fwd+bwd MB, recompute", "fwd+bwd MB, keep",
                                 "fwd+bwd s, recompute", "fwd+bwd s, keep"], cells, "lrrrrr")
    if pairs:
        ratio, lo, hi = median_ci(pairs.ratios)
        lines += [
            "",
            f"Time of recomputing, 256², {n_pairs} back-to-back pairs of forward+backward: recompute / keep "
            f"= {ratio:.3f}× [{lo:.3f}, {hi:.3f}] (median of the pair ratios, ~95 % interval); medians "
            f"{statistics.median(pairs.base_times) * 1e3:.0f} ms recompute, "
            f"{statistics.median(pairs.other_times) * 1e3:.0f} ms keep.",
            "",
            f"Goal: fwd+bwd peak memory flat past the chunk size (recompute column), at a time cost of at most 1.3× "
            f"the keeping backward at 256²: {'met' if ratio <= 1.3 else 'NOT met'} ({ratio:.3f}×).",
        ]
    write_markdown(RESULTS / ("memory_quick.md" if args.quick else "memory.md"), lines)


if __name__ == "__main__":
    main()
