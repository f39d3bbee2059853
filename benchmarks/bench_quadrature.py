"""Run time against error of the quadrature rules of ``torchvol.render``.

For each rule in ``tv.QUADRATURES`` and each step size, on a 128³ heterogeneous
emitting medium seen by one 256×256 pinhole camera, measures

* forward time (``torch.no_grad``) and forward+backward time (density and
  emission as leaf tensors requiring grad, loss = radiance.sum()), each the
  median (and min) of several repeats after a warm-up, taken in rounds over
  all configs so that a slow spell of a shared machine spreads over all;
* peak memory of the forward and of the forward+backward: on CPU the increase
  of peak RSS (VmHWM; ``ru_maxrss`` off Linux) over the RSS after building the
  scene, each config in a fresh subprocess; on CUDA ``torch.cuda.max_memory_allocated``;
* field lookups per ray (counted at the sampler, padding included) and the
  lookups the rays actually need (``ceil(path / step)``, +1 for the trapezoid);
* error against a converged float64 reference (the trapezoid rule at a much
  finer step, whose own error is estimated from a second reference at twice
  the step): relative RMS error of radiance over the pixels that hit the box,
  and the max abs error of transmittance;
* the observed convergence order between consecutive (halved) steps.

Three parts (``--parts``, default all): ``rules``, the above; ``order``, the
midpoint rule at the finest step on the same rays in image order and shuffled
(a random training batch), forward and forward+backward times; and ``fused``, the
forward without gradient at the finest step marched fused (``torchvol.ops.march_rays``,
render's default there) against unfused (``PlacementPolicy(fuse_without_grad=False)``),
in pairs at 1 and 2 threads (medians and ~95 % CIs), and whether their outputs are the
same bits. Run alone, the ``fused`` part writes ``benchmarks/results/fused_march.md``
(``--quick``: ``fused_march_quick.md``). The timing
protocol, the machine header and the memory measurement are ``harness.py``'s,
the scene ``scenes.py``'s.

Writes the tables to ``benchmarks/results/quadrature.md`` and a plot of error
against time to ``benchmarks/results/quadrature.png`` (``--quick``:
``quadrature_quick.md`` / ``.png``, so a smoke run does not overwrite the full
results). Where ``render`` has early termination it is off (``--stop-transmittance
0``), so the error is the quadrature's alone.

Usage::

    python benchmarks/bench_quadrature.py            # full: 128³ grid, 256×256 rays
    python benchmarks/bench_quadrature.py --quick    # 32³ grid, 64×64 rays
    python benchmarks/bench_quadrature.py --device cuda
    python benchmarks/bench_quadrature.py --quick --parts order   # the ray-order table alone
    python benchmarks/bench_quadrature.py --parts fused           # fused against unfused forward

On this project's 2 idle CPU cores the full run takes about 2 minutes (114 s at
b604db9, the float64 reference about 30 s of it); on cores shared with other jobs
it took 7.5-12 min before the extension ran in parallel.
"""
import argparse
import gc
import inspect
import json
import math
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import torch

import torchvol as tv
from harness import (
    RESULTS, CountingGrid, apply_machine_options, benchmark_parser, machine_info, markdown_header, markdown_table,
    measured, median_ci, paired, pyplot, run_worker, save_figure, settled_rss_kb, step_label, sync, time_rounds,
    write_markdown,
)
from scenes import BACKGROUND, BOUNDS, fwd, fwd_bwd, hit_mask, make_fields, make_rays, peer_jobs

PARTS = {
    "rules": "each rule of tv.QUADRATURES at each step: lookups, fwd and fwd+bwd times, peak memory, errors against "
             "a float64 reference, convergence orders (and the plot)",
    "order": "the same rays in image order and shuffled: midpoint at the finest step, fwd and fwd+bwd times",
    "fused": "the no-grad forward fused (torchvol.ops.march_rays) against unfused, in pairs at 1 and 2 threads",
}

#: The rows of the frozen peer (``peer.py``: pure torch, midpoint, every step marched) beside the rules.
PEER = "peer (frozen)"

#: The march without the fused no-grad path (the twin it is timed against).
UNFUSED = tv.PlacementPolicy(fuse_without_grad=False)

#: Extra keywords for tv.render, only those the installed torchvol has (see render_keywords).
RENDER_KW = {}


def render_keywords(stop_transmittance: float) -> dict:
    """``stop_transmittance`` for torchvol versions whose render has early termination, else nothing."""
    if "stop_transmittance" in inspect.signature(tv.render).parameters:
        return {"stop_transmittance": stop_transmittance}
    return {}


def fwd_rule(grid, rays, step, rule, max_samples, **extra):
    return fwd(grid, rays, step, quadrature=rule, max_samples=max_samples, **{**RENDER_KW, **extra})


def fwd_bwd_rule(density, emission, rays, step, rule, max_samples, **extra):
    return fwd_bwd(density, emission, rays, step, quadrature=rule, max_samples=max_samples, **{**RENDER_KW, **extra})


def rel_rms(x, ref, mask):
    d = (x.double() - ref)[mask]
    return float(d.pow(2).mean().sqrt() / ref[mask].pow(2).mean().sqrt())


# --------------------------------------------------------------------------- peak memory


def memory_worker(cfg: dict) -> dict:
    """In a fresh process: build the scene, then measure peak memory of one forward and one forward+backward."""
    device = torch.device(cfg["device"])
    torch.set_num_threads(cfg["threads"])
    RENDER_KW.update(cfg["render_kw"])
    density, emission = make_fields(cfg["grid"], device)
    rays = make_rays(cfg["rays"], device)
    density.requires_grad_(True)
    emission.requires_grad_(True)
    step, rule, max_samples = cfg["step"], cfg["rule"], cfg["max_samples"]
    if rule == PEER:
        peer_fwd, peer_fwd_bwd, _ = peer_jobs(density.detach(), emission.detach(), rays, step)
        peer_fwd_bwd()  # (code paths loaded, as below)
        base = settled_rss_kb()
        return {"fwd_mb": measured(peer_fwd, base_kb=base)[2], "fwd_bwd_mb": measured(peer_fwd_bwd, base_kb=base)[2]}
    # Load the code paths (lazy library init) on a few central rays (they hit the box: a batch
    # that misses it entirely has a radiance without grad_fn) before taking the baseline.
    c = cfg["rays"] // 2
    fwd_bwd_rule(density, emission, rays[c - 1:c + 1, c - 1:c + 1], step, rule, max_samples)
    density.grad = emission.grad = None
    base = settled_rss_kb()  # the RSS with the scene built; peaks are reset before each call
    _, _, fwd_mb = measured(lambda: fwd_rule(tv.DenseGrid(density.detach(), BOUNDS, emission=emission.detach()), rays,
                                             step, rule, max_samples), base_kb=base)
    _, _, fwd_bwd_mb = measured(lambda: fwd_bwd_rule(density, emission, rays, step, rule, max_samples), base_kb=base)
    return {"fwd_mb": fwd_mb, "fwd_bwd_mb": fwd_bwd_mb}


def measure_memory(cfg: dict, density, emission, rays) -> dict:
    device = torch.device(cfg["device"])
    if device.type == "cuda":
        res = {}
        d = density.detach().clone().requires_grad_(True)
        e = emission.detach().clone().requires_grad_(True)
        for key, run in (
            ("fwd_mb", lambda: fwd_rule(tv.DenseGrid(d.detach(), BOUNDS, emission=e.detach()), rays, cfg["step"],
                                        cfg["rule"], cfg["max_samples"])),
            ("fwd_bwd_mb", lambda: fwd_bwd_rule(d, e, rays, cfg["step"], cfg["rule"], cfg["max_samples"])),
        ):
            d.grad = e.grad = None
            gc.collect()
            torch.cuda.synchronize(device)
            torch.cuda.reset_peak_memory_stats(device)
            base = torch.cuda.memory_allocated(device)
            run()  # (its output freed at once: the peak is recorded)
            torch.cuda.synchronize(device)
            res[key] = (torch.cuda.max_memory_allocated(device) - base) / 2**20
        return res
    return run_worker(__file__, "--_memory-worker", cfg, {"fwd_mb": float("nan"), "fwd_bwd_mb": float("nan")},
                      "memory worker")


# --------------------------------------------------------------------------- parts


def bench_rules(density, emission, rays, grid, hit, path, steps, args, device) -> dict:
    """Part ``rules``: the float64 reference, then per rule and step the errors and lookups (one counted
    forward each) and the fwd / fwd+bwd times. Peak memory: :func:`add_memory`, after all timings."""
    n_rays, n_hit = rays.shape[0], int(hit.sum())
    # ---- reference: float64 trapezoid at a fine step, and at twice that step to estimate its error
    grid64 = tv.DenseGrid(density.double(), torch.tensor(BOUNDS, dtype=torch.float64), emission=emission.double())
    rays64 = make_rays(n_rays, device, torch.float64)
    ref_step = 2.0 / args.ref_steps
    refs = {}
    t0 = time.perf_counter()
    for s in (2 * ref_step, ref_step):
        t1 = time.perf_counter()
        refs[s] = fwd_rule(grid64, rays64, s, "trapezoid", args.ref_max_samples, **render_keywords(0.0))
        sync(device)
        print(f"reference trapezoid float64 step {step_label(s)}: {time.perf_counter() - t1:.1f} s", flush=True)
    t_ref = time.perf_counter() - t0
    ref = refs[ref_step]
    ref_rad, ref_T = ref.radiance, ref.transmittance
    # Second-order rule: err(h) ≈ (R(2h) - R(h)) / 3.
    diff_rad = rel_rms(refs[2 * ref_step].radiance, ref_rad, hit)
    diff_T = float((refs[2 * ref_step].transmittance - ref_T).abs().max())
    ref_err_rad, ref_err_T = diff_rad / 3, diff_T / 3
    print(f"reference error estimate (|R(2h) - R(h)| / 3): radiance rel RMS {ref_err_rad:.2e}, "
          f"transmittance max abs {ref_err_T:.2e}", flush=True)
    del refs, grid64

    # ---- benchmarked configs: errors and lookups first (one counted forward each) ...
    rows = []
    for rule in tv.QUADRATURES:
        for step in steps:
            counting = CountingGrid(density, BOUNDS, emission=emission)
            out = fwd_rule(counting, rays, step, rule, args.max_samples)
            rows.append(dict(
                rule=rule, step=step, lookups=counting.lookups / n_hit,
                needed=float(torch.ceil(path / step).clamp(min=1).mean()) + (1 if rule == "trapezoid" else 0),
                err_rad=rel_rms(out.radiance, ref_rad, hit),
                err_T=float((out.transmittance.double() - ref_T).abs().max()),
                fwd_mb=float("nan"), fwd_bwd_mb=float("nan"),
            ))
            del out, counting
    # The frozen peer at the same steps: the midpoint discretisation, so the midpoint's errors to rounding.
    peers = {}
    for step in steps:
        peer_fwd, peer_fwd_bwd, peer_lookups = peer_jobs(density, emission, rays, step)
        radiance, transmittance = peer_fwd()
        rows.append(dict(
            rule=PEER, step=step, lookups=peer_lookups, needed=float(torch.ceil(path / step).clamp(min=1).mean()),
            err_rad=rel_rms(radiance.reshape(ref_rad.shape), ref_rad, hit),
            err_T=float((transmittance.reshape(ref_T.shape).double() - ref_T).abs().max()),
            fwd_mb=float("nan"), fwd_bwd_mb=float("nan"),
        ))
        peers[len(rows) - 1] = (peer_fwd, peer_fwd_bwd)
        del radiance, transmittance

    # ... then the timings, in rounds over all configs (round 0 is the warm-up, the order alternates), so
    # that a slow spell of a shared machine spreads over every config instead of skewing a few.
    density_leaf = density.clone().requires_grad_(True)
    emission_leaf = emission.clone().requires_grad_(True)
    jobs = {}
    for i, r in enumerate(rows):
        if i in peers:
            jobs[i, "fwd"], jobs[i, "bwd"] = peers[i]
            continue
        jobs[i, "fwd"] = lambda r=r: fwd_rule(grid, rays, r["step"], r["rule"], args.max_samples)
        jobs[i, "bwd"] = lambda r=r: fwd_bwd_rule(density_leaf, emission_leaf, rays, r["step"], r["rule"],
                                                  args.max_samples)
    times = time_rounds(jobs, device, args.repeats, "rules")
    for i, r in enumerate(rows):
        (r["t_fwd"], r["t_fwd_min"]), (r["t_bwd"], r["t_bwd_min"]) = times[i, "fwd"], times[i, "bwd"]
        print(f"{r['rule']:9s} {step_label(r['step']):>6s}  lookups/ray {r['lookups']:7.1f} (needed {r['needed']:6.1f})  "
              f"fwd {r['t_fwd'] * 1e3:7.0f} ({r['t_fwd_min'] * 1e3:5.0f}) ms  "
              f"fwd+bwd {r['t_bwd'] * 1e3:7.0f} ({r['t_bwd_min'] * 1e3:5.0f}) ms  "
              f"rad err {r['err_rad']:.2e}  T err {r['err_T']:.2e}", flush=True)

    # ---- convergence orders
    orders = {}
    for rule in tv.QUADRATURES:
        rr = [r for r in rows if r["rule"] == rule]
        orders[rule] = [
            (a["step"], b["step"],
             math.log(a["err_rad"] / b["err_rad"]) / math.log(a["step"] / b["step"]),
             math.log(a["err_T"] / b["err_T"]) / math.log(a["step"] / b["step"]))
            for a, b in zip(rr, rr[1:])
        ]
    return dict(rows=rows, orders=orders, ref_step=ref_step, t_ref=t_ref, ref_err_rad=ref_err_rad,
                ref_err_T=ref_err_T)


def add_memory(rows, density, emission, rays, n_grid, n_rays, args, device, threads):
    """Peak memory of each config of part ``rules``, after all timings: fresh subprocesses on CPU (run
    ``--memory-jobs`` at a time)."""
    t0 = time.perf_counter()
    cfgs = [{"device": str(device), "threads": threads, "grid": n_grid, "rays": n_rays, "step": r["step"],
             "rule": r["rule"], "max_samples": args.max_samples, "render_kw": RENDER_KW} for r in rows]
    jobs = 1 if device.type == "cuda" else max(1, args.memory_jobs)
    with ThreadPoolExecutor(max_workers=jobs) as pool:
        mems = list(pool.map(lambda cfg: measure_memory(cfg, density, emission, rays), cfgs))
    for r, mem in zip(rows, mems):
        r.update(mem)
        print(f"{r['rule']:9s} {step_label(r['step']):>6s}  peak memory fwd {mem['fwd_mb']:7.1f} MB, "
              f"fwd+bwd {mem['fwd_bwd_mb']:7.1f} MB")
    print(f"peak memory measurements: {time.perf_counter() - t0:.0f} s", flush=True)


def bench_ray_order(density, emission, rays, grid, order_step, args, device) -> dict:
    """Part ``order``: the same rays in image order and shuffled (a random training batch is), midpoint at
    ``order_step``; render puts the shuffled rays in a coherent order (and back)."""
    perm = torch.randperm(rays.origins.reshape(-1, 3).shape[0], generator=torch.Generator().manual_seed(0))
    shuffled = tv.Rays(rays.origins.reshape(-1, 3)[perm.to(device)], rays.directions.reshape(-1, 3)[perm.to(device)])
    flat = tv.Rays(rays.origins.reshape(-1, 3), rays.directions.reshape(-1, 3))
    density_leaf = density.clone().requires_grad_(True)
    emission_leaf = emission.clone().requires_grad_(True)
    # "shuffled, not reordered": render's reordering switched off (its gap threshold set to infinity).
    reordering = tv.PlacementPolicy()
    never = tv.PlacementPolicy(sort_rays_mean_gap=math.inf)
    order_rows = {"image order": {"rays": flat, "policy": reordering}, "shuffled": {"rays": shuffled, "policy": reordering},
                  "shuffled, not reordered": {"rays": shuffled, "policy": never}}
    jobs = {}
    for name, row in order_rows.items():
        row["radiance"] = fwd_rule(grid, row["rays"], order_step, "midpoint", args.max_samples,
                                   policy=row["policy"]).radiance
        jobs[name, "fwd"] = lambda row=row: fwd_rule(grid, row["rays"], order_step, "midpoint", args.max_samples,
                                                     policy=row["policy"])
        jobs[name, "bwd"] = lambda row=row: fwd_bwd_rule(density_leaf, emission_leaf, row["rays"], order_step,
                                                         "midpoint", args.max_samples, policy=row["policy"])
    times = time_rounds(jobs, device, args.repeats, "ray order")
    for name, row in order_rows.items():
        (row["t_fwd"], row["t_fwd_min"]), (row["t_bwd"], row["t_bwd_min"]) = times[name, "fwd"], times[name, "bwd"]
    order_diff = float((order_rows["shuffled"]["radiance"] - order_rows["image order"]["radiance"][perm.to(device)]).abs().max())
    for name, row in order_rows.items():
        print(f"ray order {name:12s} fwd {row['t_fwd'] * 1e3:7.0f} ms  fwd+bwd {row['t_bwd'] * 1e3:7.0f} ms", flush=True)
    return dict(rows=order_rows, diff=order_diff, step=order_step)


def bench_fused(grid, rays, step, args, device) -> dict:
    """Part ``fused``: the no-grad forward (midpoint at ``step``) fused and unfused, ``args.pairs`` pairs
    (:func:`harness.paired`, the order alternating) at 1 and 2 threads, and whether the outputs are equal."""
    def run(policy=None):
        return fwd_rule(grid, rays, step, "midpoint", args.max_samples, **({} if policy is None else {"policy": policy}))

    fused, unfused = run(), run(UNFUSED)
    fields = ("radiance", "transmittance", "optical_depth", "depth")
    bitwise = all(torch.equal(getattr(fused, k), getattr(unfused, k)) for k in fields)
    max_rel = max(float(((getattr(fused, k) - getattr(unfused, k)).abs()
                         / getattr(unfused, k).abs().clamp_min(1e-30)).max()) for k in fields)
    rows = []
    threads_before = torch.get_num_threads()
    for threads in (1, 2):
        torch.set_num_threads(threads)
        pairs = paired(lambda: run(UNFUSED), run, args.pairs, device)
        rows.append(dict(threads=threads, unfused=median_ci(pairs.base_times), fused=median_ci(pairs.other_times),
                         speedup=median_ci(pairs.ratios)))
        print(f"fused march, {threads} thread(s): unfused {rows[-1]['unfused'][0] * 1e3:.0f} ms, fused "
              f"{rows[-1]['fused'][0] * 1e3:.0f} ms, speed-up (median of pair ratios) {rows[-1]['speedup'][0]:.2f}x",
              flush=True)
    torch.set_num_threads(threads_before)
    return dict(rows=rows, step=step, bitwise=bitwise, max_rel=max_rel)


# --------------------------------------------------------------------------- output


def ms_min(t, t_min) -> str:
    return f"{t * 1e3:.0f} ({t_min * 1e3:.0f})"


def report(info, rules, order, n_hit, hit, path, args, device, total, fused=None) -> list:
    """Markdown lines of the parts that ran."""
    md = markdown_header("Quadrature rules: run time against error", info)
    if rules:
        finest = min(r["err_rad"] for r in rules["rows"])
        ref_step = rules["ref_step"]
        md += [
            f"- reference: float64 trapezoid at step {step_label(ref_step)} ({rules['t_ref']:.0f} s for it and the "
            f"check at {step_label(2 * ref_step)}); estimated own error (|R(2h) − R(h)| / 3): radiance rel RMS "
            f"{rules['ref_err_rad']:.1e}, transmittance max abs {rules['ref_err_T']:.1e} "
            f"({finest / rules['ref_err_rad']:.0f}× below the smallest benchmarked radiance error)",
            f"- {n_hit} of {hit.numel()} rays hit the box (path in box: mean {float(path.mean()):.2f}, max "
            f"{float(path.max()):.2f}); errors and lookups/ray are over those rays",
        ]
    md.append(f"- times: median (and min) of {args.repeats} repeats, taken in rounds over all configs after a "
              "warm-up round; fwd under torch.no_grad, fwd+bwd = "
              "DenseGrid(density, emission leaves) + render + radiance.sum().backward()")
    if rules:
        mem_kind = ("torch.cuda.max_memory_allocated above the allocation before the call" if device.type == "cuda"
                    else "increase of peak RSS (VmHWM, reset before each measurement; ru_maxrss is polluted in a child "
                         "process, see harness.peak_rss_kb) over the RSS after building the scene, in a fresh "
                         "subprocess per config, run after the timings")
        md += [
            f"- peak memory: {mem_kind}",
            "- lookups/ray: points passed to the grid sampler (padding included); needed: ceil(path/step) "
            "(+1 for trapezoid), the lookups without padding to the longest ray",
        ]
    md += [f"- total benchmark wall time {total:.0f} s", ""]
    if rules:
        md += markdown_table(
            ["rule", "step", "lookups/ray", "needed", "fwd ms median (min)", "fwd+bwd ms median (min)",
             "peak fwd MB", "peak fwd+bwd MB", "radiance rel RMS err", "T max abs err"],
            [[r["rule"], step_label(r["step"]), f"{r['lookups']:.0f}", f"{r['needed']:.0f}",
              ms_min(r["t_fwd"], r["t_fwd_min"]), ms_min(r["t_bwd"], r["t_bwd_min"]), f"{r['fwd_mb']:.0f}",
              f"{r['fwd_bwd_mb']:.0f}", f"{r['err_rad']:.2e}", f"{r['err_T']:.2e}"] for r in rules["rows"]],
            "ll" + "r" * 8)
        by_step = {(r["rule"], r["step"]): r for r in rules["rows"]}
        ratios = [(step_label(r["step"]), by_step[PEER, r["step"]]["t_fwd"] / r["t_fwd"],
                   by_step[PEER, r["step"]]["t_bwd"] / r["t_bwd"])
                  for r in rules["rows"] if r["rule"] == "midpoint" and (PEER, r["step"]) in by_step]
        if ratios:
            md += ["", f"{PEER}: `benchmarks/peer.py` (pure torch, (N, S) batches of 8192 rays, `grid_sample`; the "
                   "midpoint discretisation, every step marched) on the same rays; lookups/ray = its padded (N, S) "
                   "samples. Midpoint against it at the same step (peer median / midpoint median): "
                   + ", ".join(f"{label} fwd {a:.1f}×, fwd+bwd {b:.1f}×" for label, a, b in ratios) + "."]
    if order:
        order_rows = order["rows"]
        image_row = order_rows["image order"]
        md += [
            *([""] if md[-1] else []),
            f"Ray order (midpoint, step {step_label(order['step'])}): the same rays in image order and shuffled (a "
            f"fixed random permutation, as a random training batch is); render marches incoherent batches in a "
            f"coherent order and puts the results back. Max abs radiance difference (shuffled, unshuffled, against "
            f"image order): {order['diff']:.1e}.",
            "",
        ]
        md += markdown_table(
            ["rays", "fwd ms median (min)", "fwd+bwd ms median (min)"],
            [[name, ms_min(row["t_fwd"], row["t_fwd_min"]), ms_min(row["t_bwd"], row["t_bwd_min"])]
             for name, row in order_rows.items()]
            + [[f"{name} / image order", f"{row['t_fwd'] / image_row['t_fwd']:.2f}×",
                f"{row['t_bwd'] / image_row['t_bwd']:.2f}×"] for name, row in order_rows.items()
               if name != "image order"],
            "lrr")
    if fused:
        ms = lambda t: f"{t[0] * 1e3:.0f} [{t[1] * 1e3:.0f}, {t[2] * 1e3:.0f}]"  # noqa: E731
        md += [
            *([""] if md[-1] else []),
            f"Fused march (midpoint, step {step_label(fused['step'])}, no grad): torchvol.ops.march_rays against the "
            f"unfused march (PlacementPolicy(fuse_without_grad=False)), {args.pairs} pairs each, run back to back in "
            f"alternating order; median [~95 % CI] ms, speed-up = median of the pairs' unfused / fused ratios. "
            f"Outputs (radiance, transmittance, optical depth, depth) "
            + ("bitwise equal." if fused["bitwise"] else f"differ: max relative difference {fused['max_rel']:.1e}."),
            "",
        ]
        md += markdown_table(
            ["threads", "unfused ms", "fused ms", "speed-up"],
            [[str(r["threads"]), ms(r["unfused"]), ms(r["fused"]),
              f"{r['speedup'][0]:.2f}× [{r['speedup'][1]:.2f}, {r['speedup'][2]:.2f}]"] for r in fused["rows"]],
            "rrrr")
    if rules:
        orders = rules["orders"]
        md += ["", "Observed convergence order, log(err(h) / err(h/2)) / log 2: radiance rel RMS (transmittance max "
               "abs)", ""]
        pairs = [f"{step_label(a)} → {step_label(b)}" for a, b, _, _ in orders[tv.QUADRATURES[0]]]
        md += markdown_table(["rule"] + pairs,
                             [[rule] + [f"{p:.2f} ({q:.2f})" for _, _, p, q in orders[rule]]
                              for rule in tv.QUADRATURES],
                             "l" + "r" * len(pairs))
    return md


def plot(path, rows, ref_err_rad, title):
    plt = pyplot()
    import matplotlib.ticker

    fig, axes = plt.subplots(1, 2, figsize=(11, 4.5), sharey=True)
    for ax, key, what in ((axes[0], "t_fwd", "forward (no grad)"), (axes[1], "t_bwd", "forward + backward")):
        for i, rule in enumerate(tv.QUADRATURES):
            rr = [r for r in rows if r["rule"] == rule]
            ax.loglog([r[key] * 1e3 for r in rr], [r["err_rad"] for r in rr], "o-", color=f"C{i}",
                      label=f"{rule} (median)")
            ax.loglog([r[key + "_min"] * 1e3 for r in rr], [r["err_rad"] for r in rr], "x--", color=f"C{i}",
                      lw=0.8, alpha=0.6, label=f"{rule} (min)")
            for r in rr:
                ax.annotate(step_label(r["step"]), (r[key] * 1e3, r["err_rad"]), textcoords="offset points",
                            xytext=(4, 4), fontsize=7)
        ax.axhline(ref_err_rad, color="gray", ls=":", lw=1, label="reference error (est.)")
        ax.set_xlabel(f"{what} time [ms]")
        ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
        ax.set_title(what)
        ax.grid(True, which="both", alpha=0.3)
    axes[0].set_ylabel("radiance relative RMS error")
    axes[0].legend(fontsize=8)
    save_figure(fig, path, title)


# --------------------------------------------------------------------------- main


def main():
    parser = benchmark_parser(__doc__, "32³ grid, 64×64 rays: a smoke run (about a minute on an idle 2-core machine)",
                              PARTS)
    parser.add_argument("--grid", type=int, help="grid resolution (default 128, quick 32)")
    parser.add_argument("--rays", type=int, help="image width = height (default 256, quick 64)")
    parser.add_argument("--steps", type=int, nargs="+", default=[32, 64, 128, 256],
                        help="step sizes as divisions of the box width 2: step = 2/n (default 32 64 128 256)")
    parser.add_argument("--ref-steps", type=int, default=4096, help="reference step = 2/n (default 4096)")
    parser.add_argument("--repeats", type=int, default=None,
                        help="timed rounds over all configs, after one warm-up round (default 3, quick 5)")
    parser.add_argument("--max-samples", type=int, default=tv.DEFAULT_MAX_SAMPLES, help="max_samples for the benchmarked renders")
    parser.add_argument("--ref-max-samples", type=int, default=1 << 21, help="max_samples for the float64 reference")
    parser.add_argument("--stop-transmittance", type=float, default=0.0,
                        help="render's early termination, where torchvol has it (default 0: march every step, so "
                             "the error is the quadrature's alone; the reference always uses 0)")
    parser.add_argument("--pairs", type=int, default=None,
                        help="part fused: timed pairs per thread count (default 12, quick 6)")
    parser.add_argument("--no-memory", action="store_true", help="skip the peak-memory measurements")
    parser.add_argument("--memory-jobs", type=int, default=2,
                        help="CPU: memory-measuring subprocesses run at once, after the timings (default 2)")
    parser.add_argument("--out", default=None, help="output stem (default benchmarks/results/quadrature, quick: quadrature_quick)")
    parser.add_argument("--_memory-worker", dest="memory_worker", default=None, help=argparse.SUPPRESS)
    args = parser.parse_args()

    if args.memory_worker is not None:
        print(json.dumps(memory_worker(json.loads(args.memory_worker))))
        return

    t_start = time.perf_counter()
    device, threads = apply_machine_options(args)
    n_grid = args.grid or (32 if args.quick else 128)
    n_rays = args.rays or (64 if args.quick else 256)
    steps = [2.0 / n for n in args.steps]
    args.repeats = args.repeats or (5 if args.quick else 3)
    RENDER_KW.update(render_keywords(args.stop_transmittance))
    args.pairs = args.pairs or (6 if args.quick else 12)
    name = "fused_march" if set(args.parts) == {"fused"} else "quadrature"  # (the fused part alone: its own file)
    out_stem = Path(args.out) if args.out else RESULTS / (f"{name}_quick" if args.quick else name)

    info = machine_info(device, threads) + [
        f"scene: {n_grid}³ density (max 10/unit) + 3-channel emission ('source') in [-1, 1]³, "
        f"{n_rays}×{n_rays} pinhole rays from distance 3, background {BACKGROUND}; benchmarked in float32, "
        f"max_samples {args.max_samples}, other render keywords {RENDER_KW or 'none'} (else torchvol's defaults)",
    ]
    print("\n".join(info), flush=True)

    density, emission = make_fields(n_grid, device)
    rays = make_rays(n_rays, device)
    grid = tv.DenseGrid(density, BOUNDS, emission=emission)
    hit, path = hit_mask(rays, grid.bounds)
    hit = hit.reshape(rays.shape)
    path = path.double()[hit.reshape(-1)]
    n_hit = int(hit.sum())
    print(f"{n_hit} of {hit.numel()} rays hit the box; path length in box: mean {float(path.mean()):.3f}, "
          f"max {float(path.max()):.3f}", flush=True)

    rules = order = fused = None
    if "fused" in args.parts:
        fused = bench_fused(grid, rays, min(steps), args, device)
    if "rules" in args.parts:
        rules = bench_rules(density, emission, rays, grid, hit, path, steps, args, device)
    if "order" in args.parts:
        order = bench_ray_order(density, emission, rays, grid, min(steps), args, device)
    if rules and not args.no_memory:
        add_memory(rules["rows"], density, emission, rays, n_grid, n_rays, args, device, threads)

    md = report(info, rules, order, n_hit, hit, path, args, device, time.perf_counter() - t_start, fused)
    write_markdown(out_stem.with_suffix(".md"), md)
    written = f"{out_stem.with_suffix('.md')}"
    if rules:
        try:
            plot(out_stem.with_suffix(".png"), rules["rows"], rules["ref_err_rad"],
                 f"torchvol quadrature: {n_grid}³ grid, {n_rays}×{n_rays} rays, float32, {device}, {threads} threads")
            written += f" and {out_stem.with_suffix('.png')}"
        except ImportError:
            written += " (matplotlib not installed: no plot)"
    print(f"wrote {written}")
    print(f"total wall time {time.perf_counter() - t_start:.0f} s")


if __name__ == "__main__":
    main()
