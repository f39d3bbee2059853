"""Empty-space skipping, early termination and transmittance estimators: time against work and error.

Three parts (``--parts``, default all; ``--skip`` leaves some out):

1. ``scenes``: **Skipping at the same step, the same answer.** On a sparse scene (a few
   compact blobs: a few % of the coarse cells occupied) and a dense one (the
   smooth medium of ``bench_quadrature.py``, density > 0 everywhere), both
   128³ with 3-channel emission, seen by one 256×256 pinhole camera at
   distance 3, step 2/256: forward (``torch.no_grad``) and forward+backward
   (density and emission leaves, loss = radiance.sum()) times of

   * the full march (``skip_empty=False, stop_transmittance=0``: every step looked up),
   * skipping only (``skip_empty=True, stop_transmittance=0``),
   * skipping + early termination (the defaults; a MajorantGrid built in each call),
   * the same with a prebuilt MajorantGrid passed as ``majorant`` (a training
     loop that rebuilds it every N steps),

   with the speed-up over the full march, field lookups per ray, and the max
   abs difference of radiance / transmittance / gradients against the full
   march (skipping only must give the same numbers; early termination is
   checked against its bound ``stop * (background + ∫ L_e ds)`` per ray).
   The interval walk (``occupied_intervals``) and the MajorantGrid build are
   also timed alone. The dense configurations are also run in back-to-back
   pairs with the full march (median ratio and a ~95 % interval), with the
   extra placement each does timed alone: the dense goals are judged on those.
2. ``sweep``: **Occupancy sweep.** A textured ball of growing radius (1 % ... 100 % of the
   coarse cells occupied): forward time of skipping and of the full march,
   lookups per ray, interval-walk time.
3. ``estimators``: **Transmittance estimators.** A heterogeneous 64³ medium with empty regions,
   a few thousand random rays through it; reference T by float64 quadrature at
   a very fine step. Quadrature at steps 2/16 ... 2/256, and ratio / residual
   ratio / delta tracking averaged over n = 1, 4, 16, 64 independent estimates
   per ray (the rays repeated n times in one call): time, RMSE, mean error,
   density lookups per ray.

Timing follows ``harness.py`` (as ``bench_quadrature.py`` does): median (and min)
of several repeats, taken in rounds over all configs of a part after a warm-up
round, all ratios taken within one run; the back-to-back pairs are
``harness.paired`` with ``harness.median_ci``. Writes
``benchmarks/results/tracking.md``, ``tracking_estimators.png`` and
``tracking_occupancy.png`` (``--quick`` writes to a temporary directory
unless ``--out-dir`` is given, so a smoke run leaves the results alone).

Usage::

    python benchmarks/bench_tracking.py            # full: 128³ grids, 256×256 rays (about 1.5 minutes on 2 idle cores)
    python benchmarks/bench_tracking.py --quick    # 32³ grids, 64×64 rays (< 1 minute)
    python benchmarks/bench_tracking.py --device cuda
    python benchmarks/bench_tracking.py --quick --parts estimators   # part 3 alone
"""
import argparse
import math
import sys
import time

import torch

import torchvol as tv
from harness import (
    CountingGrid, apply_machine_options, benchmark_parser, command_line, fmt_ms, fmt_ms_min, load_average,
    machine_info, markdown_header, markdown_table, median_ci, output_dir, paired, pyplot, save_figure, step_label,
    sync, time_rounds, write_markdown,
)
from scenes import (
    BACKGROUND, BOUNDS, cell_centres, fwd, fwd_bwd, hit_mask, make_fields, make_rays, peer_jobs, sparse_fields,
)
from torchvol.ops import ray_box_intersect

PARTS = {
    "scenes": "1. skipping and early termination at the same step, sparse and dense scenes (and the dense "
              "back-to-back pairs)",
    "sweep": "2. time against the occupied fraction (a ball of growing radius)",
    "estimators": "3. transmittance estimators: time against error",
}

FULL = dict(skip_empty=False, stop_transmittance=0.0)

#: The frozen peer's row in part 1 (``peer.py``: pure torch, every step marched, chunks of 8192 rays).
PEER = "peer (frozen, pure torch)"
SKIP = dict(skip_empty=True, stop_transmittance=0.0)
SKIP_ET = dict(skip_empty=True, stop_transmittance=tv.DEFAULT_STOP_TRANSMITTANCE)


# --------------------------------------------------------------------------- scenes
# The dense and sparse scenes and the camera are scenes.py's (shared with the other benchmarks).


def ball_fields(n: int, radius: float, device) -> tuple:
    """A textured ball of the given radius (density ~1, exactly 0 outside), emission on the same support."""
    x, y, z = cell_centres(n, device)
    r = torch.sqrt(x**2 + y**2 + z**2)
    ramp = ((radius - r) / 0.05).clamp(0.0, 1.0)
    texture = 1.0 + 0.3 * torch.sin(3 * x + 0.2) * torch.cos(2 * y - 0.4) * torch.sin(2.5 * z + 0.9)
    density = ramp * texture
    emission = torch.stack([ramp * (0.5 + 0.5 * torch.sin(2 * x + k)) for k in range(3)])
    return density.float().contiguous(), emission.float().contiguous()


def estimator_density(n: int, device) -> torch.Tensor:
    """The smooth medium of ``make_fields`` at peak 3, zeroed smoothly in a ball and in a slab (float32)."""
    density, _ = make_fields(n, device)
    x, y, z = cell_centres(n, device)

    def smoothstep(t):
        t = t.clamp(0.0, 1.0)
        return t * t * (3 - 2 * t)

    hole = smoothstep((torch.sqrt((x - 0.35) ** 2 + (y - 0.3) ** 2 + (z + 0.25) ** 2) - 0.35) / 0.15)
    slab = smoothstep((x + 0.55) / 0.2)
    return (density.double() * 0.3 * hole * slab).float().contiguous()


def random_rays(n: int, device, dtype=torch.float32, seed: int = 11) -> tv.Rays:
    """Rays from random points at distance 3 towards random points of [-0.8, 0.8]³ (all hit the box)."""
    gen = torch.Generator().manual_seed(seed)
    origins = torch.randn(n, 3, generator=gen, dtype=torch.float64)
    origins = 3.0 * origins / origins.norm(dim=1, keepdim=True)
    targets = (torch.rand(n, 3, generator=gen, dtype=torch.float64) * 2 - 1) * 0.8
    return tv.Rays(origins.to(device, dtype), (targets - origins).to(device, dtype))


# --------------------------------------------------------------------------- helpers


def lookups_per_hit_ray(grid, rays, step, hit_count, **kw):
    """(forward output, field lookups per ray that hits the box), counted at the sampler."""
    counting = CountingGrid(grid.density, BOUNDS, emission=grid.emission)
    out = fwd(counting, rays, step, **kw)
    return out, counting.lookups / max(hit_count, 1)


def interval_walk(grid, rays, step, settings, majorant):
    """A function running only the placement of the kept intervals (clip + occupied_intervals), or None.

    Uses torchvol.march.placement.place_intervals (the walk render uses); with a prebuilt
    majorant, so the MajorantGrid build is not included.
    """
    try:
        from torchvol.march.placement import place_intervals
    except ImportError:
        return None
    origins, directions = rays.origins.reshape(-1, 3), rays.directions.reshape(-1, 3)

    def run():
        t_near, t_far = ray_box_intersect(origins, directions, grid.bounds)
        path = (t_far - t_near).clamp_min(0.0)
        return place_intervals(
            grid, origins, directions, t_near, path, step, settings["skip_empty"], settings["stop_transmittance"],
            majorant,
        )

    try:
        run()
    except Exception as error:  # private API changed: leave the column empty
        print(f"  (interval walk not timed: {type(error).__name__}: {error})", file=sys.stderr)
        return None
    return run


def fmt_e(x):
    return "—" if x is None or not math.isfinite(x) else f"{x:.1e}"


# --------------------------------------------------------------------------- part 1


CONFIGS = [
    ("full march", FULL, False),
    ("skipping", SKIP, False),
    ("skipping + early termination", SKIP_ET, False),
    ("skipping + early termination, majorant reused", SKIP_ET, True),
]


def bench_scenes(scenes, rays, step, device, repeats):
    """Part 1 for each (name, density, emission): checks first (one counted forward and one backward per
    config), then all timings of all scenes in rounds. Returns [(info, rows)] per scene."""
    jobs, results = {}, []
    for name, density, emission in scenes:
        grid = tv.DenseGrid(density, BOUNDS, emission=emission)
        hit, path = hit_mask(rays, grid.bounds)
        n_hit = int(hit.sum())
        majorant = tv.MajorantGrid(grid)
        info = dict(name=name, occupied=majorant.occupied_fraction, n_hit=n_hit, n_rays=hit.numel(),
                    path=float(path[hit].double().mean()))
        # Radiance that could arrive from behind any point, unattenuated: background + ∫ L_e ds (a render
        # with zero density, full march, same step): the early-termination bound is stop times it.
        unattenuated = fwd(tv.DenseGrid(torch.zeros_like(density), BOUNDS, emission=emission), rays, step,
                           **FULL).radiance.double()
        # Cells whose value is non-zero: their gradients must not change with skipping (empty cells' may).
        nonzero = (density > 0) | (emission.abs().amax(dim=0) > 0)
        d_leaf = density.clone().requires_grad_(True)
        e_leaf = emission.clone().requires_grad_(True)
        rows, ref = [], None
        for label, settings, reuse in CONFIGS:
            kw = dict(settings, majorant=majorant if reuse else None)
            out, lookups = lookups_per_hit_ray(grid, rays, step, n_hit, **kw)
            fwd_bwd(d_leaf, e_leaf, rays, step, **kw)
            grads = (d_leaf.grad.detach().clone(), e_leaf.grad.detach().clone())
            row = dict(label=label, lookups=lookups, stop=settings["stop_transmittance"])
            if ref is None:
                ref = dict(radiance=out.radiance.double(), T=out.transmittance.double(), grads=grads)
                info["T_min"] = float(out.transmittance.min())
                info["n_opaque"] = int((out.transmittance < tv.DEFAULT_STOP_TRANSMITTANCE).sum())
            d_rad = (out.radiance.double() - ref["radiance"]).abs()
            row["d_rad"] = float(d_rad.max())
            row["d_T"] = float((out.transmittance.double() - ref["T"]).abs().max())
            row["d_grad"] = max(float((grads[0] - ref["grads"][0]).abs()[nonzero].max()),
                                float((grads[1] - ref["grads"][1]).abs()[:, nonzero].max()))
            row["grad_scale"] = max(float(ref["grads"][0].abs().max()), float(ref["grads"][1].abs().max()))
            row["bound_ratio"] = float((d_rad / (row["stop"] * unattenuated)).max()) if row["stop"] > 0 else float("nan")
            rows.append(row)
            i = len(rows) - 1
            jobs[(name, i, "fwd")] = lambda grid=grid, kw=kw: fwd(grid, rays, step, **kw)
            jobs[(name, i, "bwd")] = lambda d=d_leaf, e=e_leaf, kw=kw: fwd_bwd(d, e, rays, step, **kw)
            walk = interval_walk(grid, rays, step, settings, None if settings is FULL else majorant)
            if walk is not None:
                jobs[(name, i, "walk")] = walk
            # For the paired A/B: the placement as this configuration's render does it (its own
            # MajorantGrid build and checks included where it builds one).
            row["run"] = dict(fwd=jobs[(name, i, "fwd")], bwd=jobs[(name, i, "bwd")],
                              placement=interval_walk(grid, rays, step, settings, majorant if reuse else None))
        # The frozen peer (benchmarks/peer.py: pure torch, every step marched) on the same work.
        peer_fwd, peer_fwd_bwd, peer_lookups = peer_jobs(density, emission, rays, step)
        radiance, transmittance = peer_fwd()
        grads = peer_fwd_bwd()
        rows.append(dict(
            label=PEER, lookups=peer_lookups, stop=0.0, bound_ratio=float("nan"), grad_scale=rows[0]["grad_scale"],
            d_rad=float((radiance.double() - ref["radiance"].reshape(radiance.shape)).abs().max()),
            d_T=float((transmittance.double() - ref["T"].reshape(transmittance.shape)).abs().max()),
            d_grad=max(float((grads[0] - ref["grads"][0]).abs()[nonzero].max()),
                       float((grads[1] - ref["grads"][1]).abs()[:, nonzero].max())),
        ))
        jobs[(name, len(rows) - 1, "fwd")], jobs[(name, len(rows) - 1, "bwd")] = peer_fwd, peer_fwd_bwd
        jobs[(name, "build")] = lambda grid=grid: tv.MajorantGrid(grid)
        d_leaf.grad = e_leaf.grad = None
        del ref, out, grads, radiance, transmittance
        print(f"[{name}] occupied fraction {info['occupied']:.4f} (coarse grid {tuple(majorant.occupancy.shape)}), "
              f"{n_hit} of {hit.numel()} rays hit the box, mean path {info['path']:.3f}; full-march T min "
              f"{info['T_min']:.1e}, {info['n_opaque']} rays with T < {tv.DEFAULT_STOP_TRANSMITTANCE:g}", flush=True)
        for r in rows:
            print(f"  {r['label']:47s} lookups/ray {r['lookups']:6.1f}  max|Δrad| {r['d_rad']:.1e}  max|ΔT| "
                  f"{r['d_T']:.1e}  max|Δgrad| (non-zero cells) {r['d_grad']:.1e}  Δrad/bound {fmt_e(r['bound_ratio'])}",
                  flush=True)
        results.append((info, rows))
    times = time_rounds(jobs, device, repeats, "part 1")
    nan = (float("nan"), float("nan"))
    for info, rows in results:
        info["t_build"] = times[(info["name"], "build")]
        for i, r in enumerate(rows):
            r["t_fwd"], r["t_bwd"] = times[(info["name"], i, "fwd")], times[(info["name"], i, "bwd")]
            r["t_walk"] = times.get((info["name"], i, "walk"), nan)
        print(f"[{info['name']}] MajorantGrid build {fmt_ms_min(*info['t_build'])} ms")
        for r in rows:
            print(f"  {r['label']:47s} fwd {fmt_ms_min(*r['t_fwd'])} ms  fwd+bwd {fmt_ms_min(*r['t_bwd'])} ms  "
                  f"walk {fmt_ms_min(*r['t_walk'])} ms", flush=True)
    return results


def bench_dense_pairs(rows, device, n_fwd, n_bwd, n_placement):
    """Each dense configuration against the full march in back-to-back pairs: fwd and fwd+bwd time
    ratios (median, 95 % CI), and the extra placement time (the only work that differs)."""
    full = rows[0]["run"]
    out = []
    for r in rows[1:]:
        if "run" not in r:
            continue  # (the peer: its own table row only)
        run = r["run"]
        res = dict(label=r["label"])
        res["fwd"] = median_ci(paired(full["fwd"], run["fwd"], n_fwd, device).ratios)
        res["bwd"] = median_ci(paired(full["bwd"], run["bwd"], n_bwd, device).ratios)
        if full["placement"] is not None and run["placement"] is not None:
            res["placement"] = median_ci(paired(full["placement"], run["placement"], n_placement, device).differences)
        out.append(res)
        print(f"  paired, {r['label']:45s} fwd {res['fwd'][0]:.3f}x [{res['fwd'][1]:.3f}, {res['fwd'][2]:.3f}]  "
              f"fwd+bwd {res['bwd'][0]:.3f}x [{res['bwd'][1]:.3f}, {res['bwd'][2]:.3f}]", flush=True)
    return out


# --------------------------------------------------------------------------- part 2


def bench_sweep(n_grid, radii, rays, step, device, repeats):
    rows, jobs = [], {}
    for radius in radii:
        density, emission = ball_fields(n_grid, radius, device)
        grid = tv.DenseGrid(density, BOUNDS, emission=emission)
        hit, _ = hit_mask(rays, grid.bounds)
        n_hit = int(hit.sum())
        majorant = tv.MajorantGrid(grid)
        row = dict(radius=radius, occupied=majorant.occupied_fraction)
        outs = {}
        for key, settings in (("full", FULL), ("skip", SKIP)):
            outs[key], row[f"lookups_{key}"] = lookups_per_hit_ray(grid, rays, step, n_hit, **settings)
            jobs[(radius, key, "fwd")] = lambda grid=grid, settings=settings: fwd(grid, rays, step, **settings)
            walk = interval_walk(grid, rays, step, settings, majorant if key == "skip" else None)
            if walk is not None:
                jobs[(radius, key, "walk")] = walk
        row["d_rad"] = float((outs["skip"].radiance - outs["full"].radiance).abs().max())
        rows.append(row)
        print(f"[ball r={radius:.2f}] occupied {row['occupied']:.4f}  lookups/ray full {row['lookups_full']:6.1f} "
              f"skip {row['lookups_skip']:6.1f}  max|Δrad| {row['d_rad']:.1e}", flush=True)
    times = time_rounds(jobs, device, repeats, "part 2")
    nan = (float("nan"), float("nan"))
    for row in rows:
        for key in ("full", "skip"):
            row[f"t_{key}"] = times[(row["radius"], key, "fwd")]
            row[f"walk_{key}"] = times.get((row["radius"], key, "walk"), nan)
        print(f"[ball r={row['radius']:.2f}] fwd full {fmt_ms_min(*row['t_full'])} ms, skip "
              f"{fmt_ms_min(*row['t_skip'])} ms  (walk {fmt_ms(row['walk_full'][0])} / {fmt_ms(row['walk_skip'][0])} ms)",
              flush=True)
    return rows


# --------------------------------------------------------------------------- part 3


def bench_estimators(n_grid, n_rays, ref_div, quad_divs, counts, device, repeats):
    density = estimator_density(n_grid, device)
    grid = tv.DenseGrid(density, BOUNDS)
    rays = random_rays(n_rays, device)
    majorant = tv.MajorantGrid(grid)

    # Reference: float64 midpoint at a very fine step, its error estimated from the step twice as large.
    grid64 = tv.DenseGrid(density.double(), torch.tensor(BOUNDS, dtype=torch.float64, device=device))
    rays64 = random_rays(n_rays, device, torch.float64)
    t0 = time.perf_counter()
    with torch.no_grad():
        refs = {s: tv.transmittance(grid64, rays64, "quadrature", s, max_samples=1 << 21).double()
                for s in (4.0 / ref_div, 2.0 / ref_div)}
    sync(device)
    t_ref = time.perf_counter() - t0
    T_ref = refs[2.0 / ref_div]
    ref_err = float((refs[4.0 / ref_div] - T_ref).pow(2).mean().sqrt()) / 3  # second order: (R(2h) - R(h)) / 3
    tau = -torch.log(T_ref)
    info = dict(n_grid=n_grid, n_rays=n_rays, occupied=majorant.occupied_fraction, ref_step=2.0 / ref_div,
                ref_err=ref_err, t_ref=t_ref, T_min=float(T_ref.min()), T_mean=float(T_ref.mean()),
                tau_mean=float(tau.mean()), tau_max=float(tau.max()))
    print(f"[estimators] {n_grid}³ grid, occupied fraction {info['occupied']:.3f}, {n_rays} rays; T_ref mean "
          f"{info['T_mean']:.3f}, min {info['T_min']:.2e} (τ mean {info['tau_mean']:.2f}, max {info['tau_max']:.2f}); "
          f"reference step {step_label(info['ref_step'])} float64 in {t_ref:.1f} s, est. RMS error {ref_err:.1e}",
          flush=True)
    del refs, grid64, rays64

    rows = []
    jobs = {"build": lambda: tv.MajorantGrid(grid), "check": lambda: majorant.violations(grid)}
    for div in quad_divs:
        step = 2.0 / div
        counting = CountingGrid(density, BOUNDS)
        with torch.no_grad():
            T = tv.transmittance(counting, rays, "quadrature", step, majorant=majorant)

        def run(step=step):
            with torch.no_grad():
                return tv.transmittance(grid, rays, "quadrature", step, majorant=majorant)

        rows.append(_estimator_row("quadrature", f"step {step_label(step)}", T.double(), T_ref, counting.lookups / n_rays))
        jobs[len(rows) - 1] = run
    for e_index, estimator in enumerate(("ratio_tracking", "residual_ratio_tracking", "delta_tracking")):
        for n in counts:
            repeated = tv.Rays(rays.origins.repeat(n, 1), rays.directions.repeat(n, 1), validate=False)
            seed = 1000 * e_index + n  # a different seed per estimator and n

            def run(repeated=repeated, seed=seed, estimator=estimator):
                with torch.no_grad():
                    return tv.transmittance(grid, repeated, estimator, majorant=majorant, seed=seed,
                                            return_lookups=True, check_majorant=False)

            estimate, lookups = run()
            T = estimate.double().reshape(n, n_rays).mean(dim=0)
            lookups = float(lookups.reshape(n, n_rays).sum(dim=0).double().mean())
            rows.append(_estimator_row(estimator, f"n = {n}", T, T_ref, lookups, n=n))
            jobs[len(rows) - 1] = run
    times = time_rounds(jobs, device, repeats, "part 3")
    info["t_build"], info["t_check"] = times["build"], times["check"]
    print(f"[estimators] MajorantGrid build {fmt_ms_min(*info['t_build'])} ms, violations check "
          f"{fmt_ms_min(*info['t_check'])} ms")
    for i, r in enumerate(rows):
        r["t"] = times[i]
        print(f"  {r['estimator']:24s} {r['setting']:12s} time {fmt_ms_min(*r['t'])} ms", flush=True)
    return info, rows


def _estimator_row(estimator, setting, T, T_ref, lookups, n=None):
    err = T - T_ref
    row = dict(estimator=estimator, setting=setting, n=n, lookups=lookups,
               rmse=float(err.pow(2).mean().sqrt()), bias=float(err.mean()),
               se=float(err.std() / math.sqrt(err.numel())), max_err=float(err.abs().max()))
    print(f"  {estimator:24s} {setting:12s} lookups/ray {lookups:7.1f}  RMSE {row['rmse']:.2e}  "
          f"mean err {row['bias']:+.1e} ± {2 * row['se']:.1e}", flush=True)
    return row


# --------------------------------------------------------------------------- output


def plot_occupancy(path, sweep, title):
    plt = pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.5))
    frac = [r["occupied"] for r in sweep]
    for key, label, marker in (("full", "full march", "o-"), ("skip", "skipping (stop_transmittance=0)", "s-")):
        axes[0].plot(frac, [r[f"t_{key}"][0] * 1e3 for r in sweep], marker, label=label)
        # The full march does the same lookups at every radius: markers only on the right.
        axes[1].plot([r[f"lookups_{key}"] for r in sweep], [r[f"t_{key}"][0] * 1e3 for r in sweep],
                     marker if key == "skip" else marker[0], label=label)
    axes[0].plot(frac, [r["walk_skip"][0] * 1e3 for r in sweep], "^:", color="gray", label="of which interval walk (skipping)")
    axes[0].set_xscale("log")
    axes[0].set_xlabel("occupied fraction of coarse cells")
    axes[0].set_ylabel("forward time [ms] (median)")
    axes[0].set_title("time against occupancy")
    axes[1].set_xlabel("field lookups per ray (rays that hit the box)")
    axes[1].set_ylabel("forward time [ms] (median)")
    axes[1].set_title("time against work")
    for r in sweep:
        axes[1].annotate(f"{100 * r['occupied']:.0f}%", (r["lookups_skip"], r["t_skip"][0] * 1e3),
                         textcoords="offset points", xytext=(4, -10), fontsize=7)
    for ax in axes:
        ax.set_ylim(bottom=0)
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
    save_figure(fig, path, title)


def plot_estimators(path, rows, ref_err, title):
    plt = pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.5), sharey=True)
    for estimator in ("quadrature", "ratio_tracking", "residual_ratio_tracking", "delta_tracking"):
        rr = [r for r in rows if r["estimator"] == estimator]
        for ax, xs in ((axes[0], [r["t"][0] * 1e3 for r in rr]), (axes[1], [r["lookups"] for r in rr])):
            ax.loglog(xs, [r["rmse"] for r in rr], "o-", label=estimator.replace("_", " "))
            for x, r in zip(xs, rr):
                text = r["setting"].replace("step ", "") if r["n"] is None else f"n={r['n']}"
                ax.annotate(text, (x, r["rmse"]), textcoords="offset points", xytext=(4, 4), fontsize=7)
    for ax in axes:
        ax.axhline(ref_err, color="gray", ls=":", lw=1, label="reference error (est.)")
        ax.grid(True, which="both", alpha=0.3)
    axes[0].set_xlabel("time per call [ms] (median)")
    axes[1].set_xlabel("density lookups per ray")
    axes[0].set_ylabel("RMSE of T against the reference")
    axes[0].legend(fontsize=8)
    save_figure(fig, path, title)


# --------------------------------------------------------------------------- main


def part_scenes(cfg) -> list:
    """Part 1, measured and written: markdown lines."""
    n_grid, n_rays, step, device = cfg.n_grid, cfg.n_rays, cfg.step, cfg.device
    rays = make_rays(n_rays, device)
    scenes = [("sparse", *sparse_fields(n_grid, device)), ("dense", *make_fields(n_grid, device))]
    scene_results = bench_scenes(scenes, rays, step, device, cfg.scene_repeats)
    del scenes
    n_pairs = cfg.pairs
    dense_rows = {i["name"]: rows for i, rows in scene_results}.get("dense")
    pairs = bench_dense_pairs(dense_rows, device, n_pairs, max(6, n_pairs // 2), 2 * n_pairs + 1) if dense_rows else []
    for _, rows in scene_results:
        for r in rows:
            r.pop("run", None)
    md = [
        "## 1. Skipping and early termination at the same step",
        "",
        f"{n_grid}³ float32 grids in [-1, 1]³ with 3-channel emission ('source' mode), {n_rays}×{n_rays} pinhole "
        f"rays from distance 3 (the camera of bench_quadrature.py), background {BACKGROUND}, midpoint rule, step "
        f"{step_label(step)}, default max_samples. **sparse**: 10 compact blobs (radius 0.08–0.2, density exactly "
        "0 outside, peak 50–400: the densest are opaque), emission on the same support; **dense**: the smooth medium of "
        "bench_quadrature.py (density 0.8–10, > 0 everywhere, emission everywhere).",
        "",
        "Configurations: *full march* `skip_empty=False, stop_transmittance=0` (every step looked up); "
        "*skipping* `skip_empty=True, stop_transmittance=0`; *skipping + early termination* the defaults "
        f"(`stop_transmittance={tv.DEFAULT_STOP_TRANSMITTANCE:g}`, a MajorantGrid built inside each call); "
        "*…, majorant reused* the same with a prebuilt `tv.MajorantGrid(grid)` passed as `majorant`; "
        f"*{PEER}*: `benchmarks/peer.py` on the same rays and fields (chunks of 8192 rays, every step marched; "
        "its lookups/ray are its padded (N, S) samples; its speed-ups are the full march's over it, inverted).",
        "",
        "Differences are against the full march of the same run: radiance and transmittance over all rays; "
        "gradients (density and emission) over the grid cells whose density or emission is non-zero (cells "
        "holding 0 inside empty coarse cells lose their gradient by design, see `render(skip_empty=...)`), "
        "relative to the largest gradient of the full march in brackets; Δrad/bound is the largest ratio of the "
        "radiance difference to the early-termination bound stop × (background + ∫ L_e ds along the whole ray, "
        "unattenuated) per ray and channel (must be ≤ 1). *walk* is the interval placement alone (ray-box clip "
        "+ `occupied_intervals` with the pooled grids of a prebuilt MajorantGrid), part of every fwd time.",
        "",
    ]
    for info_s, rows in scene_results:
        full = rows[0]
        md += [
            f"### {info_s['name']}: occupied fraction {info_s['occupied']:.4f} "
            f"({100 * info_s['occupied']:.1f} % of coarse cells)",
            "",
            f"{info_s['n_hit']} of {info_s['n_rays']} rays hit the box, mean path in the box {info_s['path']:.2f}; "
            f"full-march T: min {info_s['T_min']:.1e}, {info_s['n_opaque']} rays below the default "
            f"stop_transmittance {tv.DEFAULT_STOP_TRANSMITTANCE:g} (only those can terminate early); "
            f"`tv.MajorantGrid(grid)` build: {fmt_ms_min(*info_s['t_build'])} ms.",
            "",
        ]
        cells = []
        for r in rows:
            rel = r["d_grad"] / r["grad_scale"] if r["grad_scale"] > 0 else float("nan")
            cells.append([r["label"], f"{r['lookups']:.1f}", fmt_ms_min(*r["t_fwd"]),
                          f"{full['t_fwd'][0] / r['t_fwd'][0]:.2f}×", fmt_ms_min(*r["t_bwd"]),
                          f"{full['t_bwd'][0] / r['t_bwd'][0]:.2f}×", fmt_ms(r["t_walk"][0]), f"{r['d_rad']:.1e}",
                          f"{r['d_T']:.1e}", f"{r['d_grad']:.1e} ({fmt_e(rel)})", fmt_e(r["bound_ratio"])])
        md += markdown_table(["configuration", "lookups/ray", "fwd ms", "fwd speed-up", "fwd+bwd ms",
                              "fwd+bwd speed-up", "walk ms", "max abs Δ radiance", "max abs Δ T",
                              "max abs Δ grad (rel.)", "Δrad/bound"], cells, "l" + "r" * 10)
        md.append("")
    if pairs:
        full_fwd = dense_rows[0]["t_fwd"][0]
        md += [
            "### dense: each configuration against the full march, in back-to-back pairs",
            "",
            "The table above takes each configuration's median over rounds minutes apart, and on this shared "
            "machine medians of identical work differ by a few %, more than the configurations here do. So each "
            f"dense configuration is also run in {n_pairs} back-to-back pairs with the full march "
            f"({max(6, n_pairs // 2)} with the backward), which one goes first alternating: the ratio is full march "
            "/ configuration per pair, given as the median of the pairs with a distribution-free ~95 % confidence "
            "interval (order statistics). *extra placement* is the only work that differs: the placement of the "
            f"configuration (with its checks and, where it builds one, its MajorantGrid) minus the full march's, "
            f"median of {2 * n_pairs + 1} pairs, and its share of the full-march forward ({fmt_ms(full_fwd)} ms).",
            "",
        ]
        cells = []
        for res in pairs:
            extra = res.get("placement")
            cells.append([res["label"], f"{res['fwd'][0]:.3f}× [{res['fwd'][1]:.3f}, {res['fwd'][2]:.3f}]",
                          f"{res['bwd'][0]:.3f}× [{res['bwd'][1]:.3f}, {res['bwd'][2]:.3f}]"]
                         + ([f"{extra[0] * 1e3:.2f} [{extra[1] * 1e3:.2f}, {extra[2] * 1e3:.2f}]",
                             f"{100 * extra[0] / full_fwd:.1f} %"] if extra else ["—", "—"]))
        md += markdown_table(["configuration", "fwd: full / config", "fwd+bwd: full / config", "extra placement ms",
                              "share of the fwd"], cells, "lrrrr")
        md.append("")
    by_name = {i["name"]: rows for i, rows in scene_results}
    goal = ["**Goals** (default settings, i.e. skipping + early termination with the MajorantGrid built per call, "
            "against the full march; dense: from the back-to-back pairs, with their ~95 % interval):", ""]

    def ratios(full, r, key):
        return full[key][0] / r[key][0], full[key][1] / r[key][1]  # of medians, of mins

    if "sparse" in by_name:
        r, full = by_name["sparse"][2], by_name["sparse"][0]
        for key, what in (("t_fwd", "fwd"), ("t_bwd", "fwd+bwd")):
            med, best = ratios(full, r, key)
            goal.append(f"- sparse, {what}: {med:.2f}× faster (of min times {best:.2f}×; goal ≥ 4×): "
                        f"{'met' if med >= 4 else 'NOT met'}")
    for res in pairs:
        # Strictly "never slower" needs no extra work at all (the placement's interval reaching 0);
        # whole-render pairs alone cannot show a difference below their own spread.
        extra = res.get("placement")
        free = extra is not None and extra[1] <= 0
        for key, what in (("fwd", "fwd"), ("bwd", "fwd+bwd")):
            med, lo, hi = res[key]
            if hi < 1:
                verdict = "NOT met (slower in the pairs)"
            elif free:
                verdict = "met"
            elif extra is None:
                verdict = "not measurably slower in the pairs (extra work not timed)"
            else:
                verdict = (f"NOT met strictly: not measurably slower in the pairs, but {extra[0] * 1e3:.2f} ms of "
                           f"extra placement ({100 * extra[0] / full_fwd:.1f} % of the full-march forward)")
            goal.append(f"- dense, {res['label']}, {what}: {med:.3f}× [{lo:.3f}, {hi:.3f}] (goal ≥ 1×, never "
                        f"slower): {verdict}")
    return md + goal + [""]


def part_sweep(cfg) -> list:
    """Part 2, measured, plotted and written: markdown lines."""
    n_grid, n_rays, step, device = cfg.n_grid, cfg.n_rays, cfg.step, cfg.device
    rays = make_rays(n_rays, device)
    sweep = bench_sweep(n_grid, cfg.radii, rays, step, device, cfg.repeats)
    md = [
        "## 2. Time against the occupied fraction",
        "",
        f"A textured ball (density 0.7–1.3, exactly 0 outside radius r, emission on the same support) in the "
        f"{n_grid}³ grid, same camera and step {step_label(step)}; forward times of the full march and of "
        "skipping only (`stop_transmittance=0`: the medium is thin, nothing would terminate); *walk* as in "
        "part 1. Plot: `tracking_occupancy.png`.",
        "",
    ]
    n_hit = int(hit_mask(rays, torch.tensor(BOUNDS, device=device))[0].sum())
    cells = []
    for r in sweep:
        per = {k: r[f"t_{k}"][0] / max(r[f"lookups_{k}"] * n_hit, 1e-9) * 1e9 for k in ("full", "skip")}
        cells.append([f"{r['radius']:.2f}", f"{r['occupied']:.4f}", f"{r['lookups_full']:.1f}",
                      f"{r['lookups_skip']:.1f}", fmt_ms_min(*r["t_full"]), fmt_ms_min(*r["t_skip"]),
                      f"{r['t_full'][0] / r['t_skip'][0]:.2f}×", fmt_ms(r["walk_full"][0]), fmt_ms(r["walk_skip"][0]),
                      f"{per['full']:.0f}", f"{per['skip']:.0f}", f"{r['d_rad']:.1e}"])
    md += markdown_table(["ball radius", "occupied fraction", "lookups/ray full", "lookups/ray skipping",
                          "fwd ms full", "fwd ms skipping", "speed-up", "walk ms full", "walk ms skipping",
                          "ns/lookup full", "ns/lookup skipping", "max abs Δ radiance"], cells, "r" * 12)
    md.append("")
    plot_occupancy(cfg.out_dir / "tracking_occupancy.png", sweep,
                   f"torchvol skipping: {n_grid}³ ball of growing radius, {n_rays}×{n_rays} rays, step "
                   f"{step_label(step)}, float32, {device}, torch threads {cfg.threads}")
    return md


def part_estimators(cfg) -> list:
    """Part 3, measured, plotted and written: markdown lines."""
    est_info, est_rows = bench_estimators(cfg.n_est, cfg.n_est_rays, cfg.ref_div, cfg.quad_divs, cfg.counts,
                                          cfg.device, cfg.repeats)
    md = [
        "## 3. Transmittance estimators: time against error",
        "",
        f"{est_info['n_grid']}³ float32 grid: the smooth medium of bench_quadrature.py at peak density 3, "
        "smoothly zeroed inside a ball and a slab (occupied fraction "
        f"{est_info['occupied']:.3f}); {est_info['n_rays']} random rays from distance 3 towards points of "
        f"[-0.8, 0.8]³ (all hit the box; T mean {est_info['T_mean']:.3f}, min {est_info['T_min']:.1e}; "
        f"τ mean {est_info['tau_mean']:.2f}, max {est_info['tau_max']:.2f}). Reference: "
        f"`transmittance(..., 'quadrature')` in float64 at step {step_label(est_info['ref_step'])} "
        f"({est_info['t_ref']:.1f} s with the check at twice the step), estimated RMS error "
        f"{est_info['ref_err']:.1e}.",
        "",
        "All calls get a prebuilt `tv.MajorantGrid(grid)` (build "
        f"{fmt_ms_min(*est_info['t_build'])} ms, not in the times below); tracking estimators run with "
        f"`check_majorant=False` (the check, `majorant.violations(grid)`, costs {fmt_ms_min(*est_info['t_check'])} "
        "ms per call otherwise). Quadrature: midpoint, skip_empty, no early termination (the defaults of "
        "`transmittance`). Tracking, n samples: the rays repeated n times in one call (independent random "
        "streams per ray index) and the n estimates averaged; time is that one call; lookups/ray are the "
        "density lookups of all n estimates of a ray. Mean err is the mean of (estimate − reference) over the "
        "rays ± 2 standard errors (≈ 0 for the unbiased tracking estimators; the quadrature's own bias). "
        "Plot: `tracking_estimators.png`.",
        "",
    ]
    md += markdown_table(
        ["estimator", "setting", "lookups/ray", "time ms", "RMSE", "max abs err", "mean err ± 2 s.e."],
        [[r["estimator"], r["setting"], f"{r['lookups']:.1f}", fmt_ms_min(*r["t"]), f"{r['rmse']:.2e}",
          f"{r['max_err']:.1e}", f"{r['bias']:+.1e}" + ("" if r["n"] is None else f" ± {2 * r['se']:.1e}")]
         for r in est_rows],
        "ll" + "r" * 5)
    md.append("")
    plot_estimators(cfg.out_dir / "tracking_estimators.png", est_rows, est_info["ref_err"],
                    f"torchvol transmittance estimators: {cfg.n_est}³ grid, {cfg.n_est_rays} rays, float32, "
                    f"{cfg.device}, torch threads {cfg.threads}")
    return md


PART_FUNCTIONS = {"scenes": part_scenes, "sweep": part_sweep, "estimators": part_estimators}
PLOTS = {"sweep": "tracking_occupancy.png", "estimators": "tracking_estimators.png"}


def main():
    parser = benchmark_parser(__doc__, "32³ grids, 64×64 rays: a smoke run in under a minute", PARTS)
    parser.add_argument("--grid", type=int, help="grid resolution of parts 1 and 2 (default 128, quick 32)")
    parser.add_argument("--rays", type=int, help="image width = height of parts 1 and 2 (default 256, quick 64)")
    parser.add_argument("--step", type=int, default=256, help="step = 2/n for parts 1 and 2 (default 256)")
    parser.add_argument("--est-grid", type=int, help="grid resolution of part 3 (default 64, quick 32)")
    parser.add_argument("--est-rays", type=int, help="random rays of part 3 (default 4096, quick 512)")
    parser.add_argument("--ref-steps", type=int, help="part 3 reference step = 2/n (default 8192, quick 2048)")
    parser.add_argument("--repeats", type=int,
                        help="timed rounds over all configs of a part, after one warm-up round (default 3, quick 5)")
    parser.add_argument("--scene-repeats", type=int,
                        help="timed rounds of part 1, where the sparse goals are judged (default 9, quick 5; the "
                             "dense ones on the pairs, see --pairs): its dense "
                             "configurations differ by about 1 %%, within a few runs' noise")
    parser.add_argument("--pairs", type=int,
                        help="back-to-back pairs (full march, configuration) per dense configuration, forward; "
                             "half as many (at least 6) with the backward (default 21, quick 7)")
    parser.add_argument("--skip", nargs="+", choices=list(PARTS), default=[],
                        help="parts to leave out (of --parts)")
    parser.add_argument("--out-dir", default=None,
                        help="where to write tracking.md and the plots (default benchmarks/results; quick: a temp dir)")
    args = parser.parse_args()

    t_start = time.perf_counter()
    device, threads = apply_machine_options(args)
    quick = args.quick
    out_dir = output_dir(args.out_dir, quick, "torchvol_bench_tracking_quick")
    cfg = argparse.Namespace(
        device=device, threads=threads, out_dir=out_dir,
        n_grid=args.grid or (32 if quick else 128),
        n_rays=args.rays or (64 if quick else 256),
        step=2.0 / args.step,
        n_est=args.est_grid or (32 if quick else 64),
        n_est_rays=args.est_rays or (512 if quick else 4096),
        ref_div=args.ref_steps or (2048 if quick else 8192),
        repeats=args.repeats or (5 if quick else 3),
        scene_repeats=args.scene_repeats or (5 if quick else 9),
        pairs=args.pairs or (7 if quick else 21),
        radii=[0.25, 0.6, 1.0, 1.8] if quick else [0.2, 0.3, 0.45, 0.6, 0.8, 1.0, 1.25, 1.5, 1.8],
        quad_divs=[16, 32, 64, 128, 256],
        counts=[1, 4, 16, 64],
    )
    parts = [p for p in PARTS if p in args.parts and p not in args.skip]

    info = machine_info(device, threads)
    print("\n".join(info), flush=True)

    md = markdown_header("Empty-space skipping, early termination, transmittance estimators", info)
    md += [
        f"- reproduce: `{command_line()}` (from the repository root)",
        f"- times: median (min) in ms of {cfg.scene_repeats} repeats in part 1, {cfg.repeats} in parts 2 and 3, "
        "taken in rounds over all configs of a part after a "
        "warm-up round (the order alternating, so a slow spell of a shared machine spreads over all); speed-ups are "
        "ratios of medians of the same run; fwd under torch.no_grad, fwd+bwd = "
        "DenseGrid(density, emission leaves) + render + radiance.sum().backward()",
        "- lookups/ray: points passed to the grid sampler, per ray that hits the box",
        "",
    ]
    for part in parts:
        md += PART_FUNCTIONS[part](cfg)

    total = time.perf_counter() - t_start
    md += [f"Total benchmark wall time {total:.0f} s; load average at end {load_average()}.", ""]
    write_markdown(out_dir / "tracking.md", md)
    print(f"wrote {out_dir / 'tracking.md'}" + "".join(f", {out_dir / PLOTS[p]}" for p in parts if p in PLOTS))
    print(f"total wall time {total:.0f} s")


if __name__ == "__main__":
    main()
