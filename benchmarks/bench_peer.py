"""torchvol against a frozen pure-torch peer renderer (``benchmarks/peer.py``), timed in the same run.

The peer is what a PyTorch3D / NeRF-style user writes in plain torch: an ``(N, S)``
batch of uniform steps per chunk of rays, ``grid_sample`` lookups, log-space
transmittance, one marched shadow ray per camera sample. It is frozen, so that
speed goals can be ratios against a baseline that stands still rather than
against torchvol's own earlier kernels. Three parts, all float32 on the same rays:

(a) **dense**: absorption-emission on the 128³ scene of ``bench_quadrature.py``
    (``make_fields``, ``make_rays``: 256×256 pinhole rays, background 1), step 2/256;
(b) **sparse**: the same on the sparse scene of ``bench_tracking.py``
    (``sparse_fields``: a few compact blobs, ~2 % of the coarse cells occupied);

    each forward (``torch.no_grad``) and forward+backward (density and emission leaves,
    loss = radiance.sum()), torchvol with its defaults (``tv.render(grid, rays, step,
    background=1)``: midpoint, skipping, early termination at 1e-5) against the peer
    (``peer_render``, chunks of ``--chunk`` rays; with the backward, each chunk's
    ``loss.backward()`` runs before the next, the gradients accumulating in the leaves:
    one (N, S) batch of all 65536 rays peaks at 2.1 GB RSS in the forward alone, 0.6 GB in chunks
    of 8192, and was 1.5-2× slower);
(c) **single scattering** on the scene of ``bench_scattering.py`` (64³ lumpy medium,
    albedo 0.8, HG g = 0.5, 256×256 × 1 rays from the numpy twin of Mitsuba's sensor),
    a directional and a point light, forward only: each method at the coarsest step of
    2/24, 2/32, 2/48, 2/64 (the peer: of ``--peer-steps``, default 2/32 alone, to save its
    slow runs: at 2/24 its error is above 1 %) whose relative RMSE against a converged reference (torchvol,
    float64, exact shadows at step 2/256, no early termination, as bench_scattering's) is
    at most 1 %; torchvol with its defaults (``shadow="auto"``), and also at the peer's
    step. The peer at a step is torchvol's *plain march* at that step to rounding (the
    max abs difference to ``shadow="exact", skip_empty=False, stop_transmittance=0`` is
    reported).

Timing as in ``bench_quadrature.py`` (``harness.time_rounds``): the first, untimed run of each
configuration gives its differences (and error) and is the warm-up; then ``--repeats``
timed rounds over all configurations of a part, the order alternating; median (min).
Speed-up = peer time / torchvol time, within one run. Peak memory: the increase of peak
RSS (VmHWM, reset before the call) over the RSS before it, in the first run.

Mitsuba 3 (where installed; ``--skip-mitsuba`` not given) renders part (c) afterwards at
``--mitsuba-spp`` samples per pixel, two seeds each; its time to 1 % comes from its noise law
(``scenes.bench_mitsuba``, as in ``bench_scattering.py``).

Writes ``benchmarks/results/peer.md`` (``--quick``: 32³ / 64×64 / 16³ scenes, to
``benchmarks/results/peer_quick.md``).

Usage::

    python benchmarks/bench_peer.py            # full, a few minutes on 2 cores
    python benchmarks/bench_peer.py --quick    # smoke run
"""
import sys
import time
from pathlib import Path

import torch

import torchvol as tv

sys.path.insert(0, str(Path(__file__).resolve().parent))
from harness import (  # noqa: E402
    RESULTS, apply_machine_options, benchmark_parser, command_line, fmt_ms_min, machine_info, markdown_header,
    markdown_table, measured, step_label, time_rounds, torchvol_source, write_markdown,
)
from scenes import (  # noqa: E402
    ALBEDO, BACKGROUND, BOUNDS, LIGHTS, PLAIN, SCATTERING_BOUNDS, TARGET, G, bench_mitsuba, fwd, fwd_bwd, make_fields,
    make_rays, mitsuba_reference, peer_jobs, pinhole_rays, rel_rmse, render_image, scattering_camera, scattering_density, scattering_reference,
    sparse_fields, to_numpy, tv_light,
)
from peer import in_chunks, peer_single_scattering  # noqa: E402

PARTS = {
    "dense": "(a) absorption-emission, the dense scene of bench_quadrature.py: fwd and fwd+bwd",
    "sparse": "(b) absorption-emission, the sparse scene of bench_tracking.py: fwd and fwd+bwd",
    "scattering": "(c) single scattering on the scene of bench_scattering.py, two lights: fwd at 1 % error",
}


# --------------------------------------------------------------------------- (a), (b)


def emission_part(name, density, emission, rays, step, chunk, device, repeats):
    """Forward and forward+backward, torchvol defaults against the peer: rows and timings."""
    grid = tv.DenseGrid(density, BOUNDS, emission=emission)
    d_tv, e_tv = density.clone().requires_grad_(True), emission.clone().requires_grad_(True)
    peer_fwd, peer_bwd, _ = peer_jobs(density, emission, rays, step, chunk)

    def tv_fwd():
        out = fwd(grid, rays, step)
        return out.radiance.reshape(-1, emission.shape[0]), out.transmittance.reshape(-1)

    def tv_bwd():
        fwd_bwd(d_tv, e_tv, rays, step)
        return d_tv.grad, e_tv.grad

    jobs = {(name, "torchvol", "fwd"): tv_fwd, (name, "peer", "fwd"): peer_fwd,
            (name, "torchvol", "bwd"): tv_bwd, (name, "peer", "bwd"): peer_bwd}
    first = {}
    for key, run in jobs.items():
        out, seconds, mb = measured(run, device)
        first[key] = dict(out=[x.detach().clone() for x in out], t_first=seconds, mb=mb)
        print(f"  [{name}] {key[1]:8s} {key[2]}: first run {seconds:.2f} s, peak +{mb:.0f} MB", flush=True)
    checks = {}
    for kind in ("fwd", "bwd"):
        a, b = first[(name, "torchvol", kind)]["out"], first[(name, "peer", kind)]["out"]
        if kind == "fwd":
            checks[kind] = dict(d_first=float((a[0] - b[0]).abs().max()), d_second=float((a[1] - b[1]).abs().max()))
        else:  # gradients: max abs difference, and relative to the largest gradient
            checks[kind] = dict(d_first=float((a[0] - b[0]).abs().max()), d_second=float((a[1] - b[1]).abs().max()),
                                s_first=float(a[0].abs().max()), s_second=float(a[1].abs().max()))
    for record in first.values():
        del record["out"]  # (memory)
    times = time_rounds(jobs, device, repeats, name, warmup=False)
    rows = []
    for kind in ("fwd", "bwd"):
        t_tv, t_peer = times[(name, "torchvol", kind)], times[(name, "peer", kind)]
        rows.append(dict(scene=name, kind=kind, t_tv=t_tv, t_peer=t_peer, speedup=t_peer[0] / t_tv[0],
                         mb_tv=first[(name, "torchvol", kind)]["mb"], mb_peer=first[(name, "peer", kind)]["mb"],
                         **checks[kind]))
    return rows


# --------------------------------------------------------------------------- (c)


def scattering_part(n_grid, width, steps, peer_steps, ref_steps, chunk, device, repeats, mitsuba_spps):
    density64 = torch.from_numpy(scattering_density(n_grid)).to(device)
    density = density64.float()
    bounds64 = torch.tensor(SCATTERING_BOUNDS, dtype=torch.float64, device=device)
    bounds = bounds64.float()
    o_np, d_np = pinhole_rays(scattering_camera(width), 1)  # (H, W, 1, 3) float64
    rays64 = tv.Rays(torch.from_numpy(o_np).to(device), torch.from_numpy(d_np).to(device))
    rays = tv.Rays(rays64.origins.float(), rays64.directions.float())
    origins, directions = rays.origins.reshape(-1, 3), rays.directions.reshape(-1, 3)
    phase = tv.HenyeyGreenstein(G)
    grid = tv.DenseGrid(density, bounds, albedo=torch.tensor(ALBEDO, device=device))
    grid64 = tv.DenseGrid(density64, bounds64, albedo=torch.tensor(ALBEDO, dtype=torch.float64,
                                                                     device=device))
    results, jobs, expected = [], {}, {}
    for light_name, spec in LIGHTS.items():
        light, light64 = tv_light(spec, torch.float32, device), tv_light(spec, torch.float64,
                                                                                                device)
        ref, t_ref = scattering_reference(grid64, rays64, 2.0 / ref_steps, light64, phase, 1 << 20, device,
                                          light_name)

        # (This light's own, bound now, here and in the jobs below: the timed rounds run after the loop.)
        def tv_run(h, light=light, **kw):
            return render_image(grid, rays, h, light, phase, **kw)

        def peer_run(h, spec=spec):
            with torch.no_grad():
                radiance, _ = in_chunks(peer_single_scattering, origins, directions, chunk, density,
                                        ALBEDO, bounds, h, spec, G)
            return radiance[:, 0].reshape(width, width)

        sweeps = {}
        for method, run, method_steps in (("peer", peer_run, peer_steps), ("torchvol", tv_run, steps)):
            sweep = []
            for n in method_steps:
                h = 2.0 / n
                image, seconds, mb = measured(lambda: run(h), device)
                err = rel_rmse(to_numpy(image), ref)
                sweep.append(dict(step=h, err=err, t_first=seconds, mb=mb, image=image))
                print(f"  [{light_name}] {method:8s} step {step_label(h):>5s}: first run {seconds:.2f} s, peak "
                      f"+{mb:.0f} MB, rel RMSE {err:.2e}", flush=True)
                if err <= TARGET:
                    break
            sweeps[method] = sweep
        peer_row, tv_row = sweeps["peer"][-1], sweeps["torchvol"][-1]
        tv_same = next((r for r in sweeps["torchvol"] if r["step"] == peer_row["step"]), None)
        h_peer = peer_row["step"]
        if tv_same is None:  # torchvol reached 1 % at a coarser step: run it at the peer's too
            image, seconds, mb = measured(lambda: tv_run(h_peer), device)
            tv_same = dict(step=h_peer, err=rel_rmse(to_numpy(image), ref), t_first=seconds,
                           mb=mb, image=image)
        plain = tv_run(h_peer, **PLAIN)
        check = dict(d_plain=float((plain - peer_row["image"]).abs().max()))
        rows = [("peer", "peer (one shadow ray per sample)", peer_row),
                ("torchvol", "torchvol defaults (shadow='auto')", tv_row)]
        if tv_same is not tv_row:
            rows.append(("torchvol same", "torchvol defaults, at the peer's step", tv_same))
        for key, label, row in rows:
            row["d_peer"] = float((row["image"] - peer_row["image"]).abs().max())
            h = row["step"]
            run = peer_run if key == "peer" else tv_run
            jobs[(light_name, key)] = lambda h=h, run=run: run(h)
            expected[(light_name, key)] = row["image"]
        for _, _, row in rows:
            row.pop("image", None)
        results.append(dict(light=light_name, spec=spec, t_ref=t_ref, rows=[(k, lab, r) for k, lab, r in rows],
                            sweeps={m: [dict((k, v) for k, v in r.items() if k != "image") for r in s]
                                    for m, s in sweeps.items()}, ref=ref, **check))
    # Each timed job once first (the rounds' warm-up): it must give the image its row reports.
    for key, job in jobs.items():
        if not torch.equal(job(), expected[key]):
            raise RuntimeError(f"bench_peer: the timed job {key} does not render its row's image")
    times = time_rounds(jobs, device, repeats, "scattering", warmup=False)
    for res in results:
        t_peer = times[(res["light"], "peer")]
        for key, _, row in res["rows"]:
            row["t"] = times[(res["light"], key)]
            row["speedup"] = t_peer[0] / row["t"][0]
    if mitsuba_spps:  # Mitsuba 3 after the timed rounds (its threads would disturb them)
        for res in results:
            res["mitsuba"] = bench_mitsuba(density64.cpu().numpy(), res["spec"], width, mitsuba_spps, res["ref"],
                                           "the reference")
            t_tv = next(row for key, _, row in res["rows"] if key == "torchvol")["t"][0]
            res["mitsuba"]["speedup"] = res["mitsuba"]["t_target"] / t_tv
    return results


# --------------------------------------------------------------------------- main


def main():
    parser = benchmark_parser(__doc__, "small scenes, a smoke run (peer_quick.md)", PARTS)
    parser.add_argument("--repeats", type=int, default=5, help="timed rounds after the first run (default 5)")
    parser.add_argument("--chunk", type=int, default=8192, help="rays per peer chunk, absorption-emission "
                                                                "(default 8192)")
    parser.add_argument("--scatter-chunk", type=int, default=4096, help="camera rays per peer chunk, single "
                                                                        "scattering (default 4096)")
    parser.add_argument("--peer-steps", type=int, nargs="+", default=[32],
                        help="the peer's single-scattering sweep, steps 2/n (default 32 alone: at 2/24 its error is "
                             "above 1 %%, as bench_scattering's plain march, the same answer, shows)")
    parser.add_argument("--mitsuba-spp", type=int, nargs="+", default=[1, 4, 16],
                        help="Mitsuba 3's samples per pixel, single scattering (default 1 4 16; two seeds each)")
    parser.add_argument("--skip-mitsuba", action="store_true", help="no Mitsuba 3 timing")
    parser.add_argument("--out", default=None, help="markdown path (default benchmarks/results/peer.md)")
    args = parser.parse_args()

    t_start = time.perf_counter()
    device, threads = apply_machine_options(args)
    quick = args.quick
    n_grid, n_rays, step = (32, 64, 2.0 / 64) if quick else (128, 256, 2.0 / 256)
    s_grid, s_width, s_ref = (16, 32, 64) if quick else (64, 256, 256)
    s_steps = [24, 32, 48, 64]
    out_path = Path(args.out) if args.out else RESULTS / ("peer_quick.md" if quick else "peer.md")
    info = machine_info(device, threads)
    print("\n".join(info), flush=True)

    emission_rows = []
    rays = make_rays(n_rays, device)
    if "dense" in args.parts:
        density, emission = make_fields(n_grid, device)
        emission_rows += emission_part("dense", density, emission, rays, step, args.chunk, device, args.repeats)
        del density, emission
    if "sparse" in args.parts:
        density, emission = sparse_fields(n_grid, device)
        emission_rows += emission_part("sparse", density, emission, rays, step, args.chunk, device, args.repeats)
        del density, emission
    scatter_results = []
    if "scattering" in args.parts:
        use_mitsuba = (not args.skip_mitsuba and device.type == "cpu" and mitsuba_reference is not None
                       and mitsuba_reference.available())
        scatter_results = scattering_part(s_grid, s_width, s_steps, args.peer_steps, s_ref, args.scatter_chunk, device,
                                           args.repeats, args.mitsuba_spp if use_mitsuba else None)

    total = time.perf_counter() - t_start
    md = markdown_header("torchvol against a frozen pure-torch peer", info)
    md += [
        f"- reproduce: `{command_line()}` (from the repository root); torchvol under test: {torchvol_source()}; total wall "
        f"time {total:.0f} s",
        "- peer: `benchmarks/peer.py` (frozen: pure torch, (N, S) batch per chunk of rays, `grid_sample`, log-space "
        "transmittance, one marched shadow ray per camera sample); it solves torchvol's midpoint discretisation, so "
        "at the same step both agree to rounding (`tests/test_peer.py`, float64: ~1e-15)",
        f"- times: median (min) in ms of {args.repeats} timed rounds over all configurations of a part, the order "
        "alternating, after an untimed first run of each (the warm-up, which also gives the differences and peak "
        "memory); speed-up = peer median / torchvol median, same run; float32",
        "- peak MB: increase of peak RSS (VmHWM, reset before the call) over the RSS before it, first run",
        "",
    ]
    if emission_rows:
        md += [
            f"## Absorption-emission ({n_grid}³ grid, {n_rays}×{n_rays} rays, step {step_label(step)}, background "
            f"{BACKGROUND:g})",
            "",
            "torchvol: `tv.render(grid, rays, step, background=1)` (defaults: midpoint, skip_empty, early termination "
            f"at {tv.DEFAULT_STOP_TRANSMITTANCE:g}); fwd under `torch.no_grad`, fwd+bwd = DenseGrid(density, emission "
            "leaves) + render + radiance.sum().backward(). Peer: `peer_render` over chunks of "
            f"{args.chunk} rays (one batch of all 65536 rays, measured separately: a peak RSS of 2.1 GB for the "
            "forward alone against 0.6 GB in chunks of 8192, and about 1.5-2× slower); fwd+bwd calls each "
            "chunk's radiance.sum().backward() before the next. Dense scene: `scenes.make_fields` (bench_quadrature.py's); "
            "sparse: `scenes.sparse_fields` (bench_tracking.py's); rays `scenes.make_rays`. Differences: max abs over all rays "
            "(radiance, transmittance), over all cells for gradients (relative to the largest torchvol gradient in "
            "brackets).",
            "",
        ]
        cells = []
        for r in emission_rows:
            if r["kind"] == "fwd":
                diffs = [f"{r['d_first']:.1e}", f"{r['d_second']:.1e}"]
            else:
                diffs = [f"{r['d_first']:.1e} ({r['d_first'] / r['s_first']:.1e})",
                         f"{r['d_second']:.1e} ({r['d_second'] / r['s_second']:.1e})"]
            cells.append([r["scene"], "fwd" if r["kind"] == "fwd" else "fwd+bwd", fmt_ms_min(*r["t_tv"]),
                          fmt_ms_min(*r["t_peer"]), f"{r['speedup']:.1f}×", f"{r['mb_tv']:.0f}", f"{r['mb_peer']:.0f}",
                          *diffs])
        md += markdown_table(["scene", "pass", "torchvol ms", "peer ms", "speed-up", "torchvol peak MB", "peer peak MB",
                              "max abs Δ radiance / ∂σ", "max abs Δ T / ∂L_e"], cells, "ll" + "r" * 7)
        md.append("")
    if scatter_results:
        md += [
            f"## Single scattering ({s_grid}³ grid of bench_scattering, {s_width}×{s_width} × 1 rays, forward)",
            "",
            f"Each method at the coarsest step of {', '.join(f'2/{n}' for n in s_steps)} (the peer: of "
            f"{', '.join(f'2/{n}' for n in args.peer_steps)}; at 2/24 its error is above 1 %: 1.42e-02 directional, "
            "1.23e-02 point, measured with `--peer-steps 24 32` on this machine, as bench_scattering's plain march, "
            "the same answer to rounding, shows) whose rel RMSE (RMS(image − "
            f"ref) / RMS(ref), all pixels) against the reference (torchvol float64, exact shadows, step 2/{s_ref}, "
            f"no early termination) is ≤ {TARGET:.0%}. torchvol: `tv.render(grid, rays, step, lights=[light], "
            "phase=HG(0.5))` with its defaults (shadow='auto'); peer: `peer_single_scattering` over chunks of "
            f"{args.scatter_chunk} camera rays. Max abs Δ: against the peer's image. The peer against torchvol's plain "
            "march (shadow='exact', skip_empty=False, stop_transmittance=0) at the peer's step, max abs Δ: "
            + "; ".join(f"{r['light']} {r['d_plain']:.1e}" for r in scatter_results) + ".",
            "",
        ]
        md += markdown_table(
            ["light", "method", "step", "ms median (min)", "speed-up (peer / it)", "peak MB", "rel RMSE", "max abs Δ"],
            [[res["light"], label, step_label(row["step"]), fmt_ms_min(*row["t"]),
              "1× (baseline)" if key == "peer" else f"{row['speedup']:.1f}×", f"{row['mb']:.0f}", f"{row['err']:.2e}",
              f"{row['d_peer']:.1e}"] for res in scatter_results for key, label, row in res["rows"]],
            "lllrrrrr")
        mitsuba_rows = [res for res in scatter_results if "mitsuba" in res]
        if mitsuba_rows:
            md += ["", "Mitsuba 3 (`volpath`, `max_depth=2`: single scattering; `scalar_rgb`; "
                   f"{', '.join(str(n) for n in args.mitsuba_spp)} spp, two seeds each; its pixel is a box-filtered "
                   "pixel integral, not the pixel centre): time to 1 % from its noise law, noise = c/√spp (c from the "
                   "two seeds' difference) and time = t0 + a·spp (fitted), against torchvol's median above (defaults, "
                   "the first step at 1 %).", ""]
            md += markdown_table(
                ["light", "Mitsuba c (noise × √spp)", "spp for 1 %", "Mitsuba s to 1 %", "torchvol ms", "speed-up",
                 "Mitsuba RMSE vs ref at the largest spp (beyond noise)"],
                [[res["light"], f"{m['c_noise']:.3f}", f"{m['spp_target']:.0f}",
                  f"{m['t_target']:.1f}{' (extrapolated)' if m['extrapolated'] else ''}",
                  f"{1e3 * next(r for k, _, r in res['rows'] if k == 'torchvol')['t'][0]:.1f}",
                  f"{m['speedup']:.0f}×", f"{m['rows'][-1]['err']:.2e} ({m['beyond_noise']:.1e})"]
                 for res in mitsuba_rows for m in [res["mitsuba"]]], "lrrrrrr")
            md += ["", "Mitsuba runs (median of two seeds): " + "; ".join(
                f"{res['light']}: " + ", ".join(f"{r['spp']} spp {r['t']:.2f} s" for r in res["mitsuba"]["rows"])
                for res in mitsuba_rows)]
        md += ["", "Sweeps (first runs, s, and rel RMSE):", ""]
        for res in scatter_results:
            for method, sweep in res["sweeps"].items():
                md.append(f"- {res['light']}, {method}: " + ", ".join(
                    f"{step_label(r['step'])} {r['t_first']:.2f} s {r['err']:.2e}" for r in sweep))
        md.append("")
    write_markdown(out_path, md)
    print(f"wrote {out_path}; total wall time {time.perf_counter() - t_start:.0f} s")


if __name__ == "__main__":
    main()
