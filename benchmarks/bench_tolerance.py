"""Time against error: ``render(..., tolerance=ε)`` beside the fixed-step sweep, in one run.

Scenes (``scenes.py``): the dense 128³ scene and the sparse one, 3 emission channels, camera rays
(``--width``², default 128²), midpoint rule, early termination off (so the error is the
quadrature's). Error: relative RMS of the radiance over all rays against a float64 reference
(midpoint at step 2/4096). The fixed steps run 2/16 ... 2/512; the tolerance runs ask for
ε = 1e-2 ... 1e-5 and their time includes the pilot marches that choose the step. The table gives
each run's error, time (median of ``--repeats``) and, for each tolerance run, the time of the
fastest fixed step reaching its error (log-log interpolation of the sweep) and the ratio.

A step per batch cannot beat the best fixed step for the same error (it is one of them, plus
the pilot): the ratio says what the pilot costs and how well ε is met. Per-cell steps are what
could beat it, but no march beats the 'floor' row, a render of the same rays at the largest
step (what every render pays: clip, bounds, the stacked copy, glue); 'floor / fixed' is the
least ratio reachable at each error. How far per-cell steps could go even with an oracle that
knows each segment's error: ``bench_step_bound.py``.

Part ``scattering``: single scattering on the scene of ``bench_scattering.py`` / ``bench_peer.py``
(64³ lumpy medium, albedo 0.8, HG g = 0.5, ``--width``² pinhole rays, a directional and a point
light), torchvol's defaults (``shadow="auto"``, early termination at 1e-5) at fixed steps 2/16 ...
2/96 against ``tolerance=ε`` (1e-2, 3e-3, 1e-3), where the camera step and the shadows' resolution
are chosen separately; error against the float64 reference of ``scenes.scattering_reference``
(exact shadows, step 2/256).

    python benchmarks/bench_tolerance.py            # both scenes, 128²
    python benchmarks/bench_tolerance.py --quick    # 64², fewer repeats
"""
import math
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from harness import (  # noqa: E402
    benchmark_parser, command_line, machine_info, markdown_header, markdown_table, output_dir, pyplot, save_figure,
    write_markdown,
)
from scenes import (  # noqa: E402
    ALBEDO, BACKGROUND, BOUNDS, LIGHTS, SCATTERING_BOUNDS, G, make_fields, make_rays, pinhole_rays, scattering_camera,
    scattering_density, scattering_reference, sparse_fields, tv_light,
)

import torchvol as tv  # noqa: E402
from torchvol.march.tolerance import pilot_step, relative_rms  # noqa: E402

PARTS = {"dense": "the dense 128³ scene", "sparse": "the sparse 128³ scene (skipping acts)",
         "scattering": "single scattering, bench_scattering's scene, two lights"}
SETTINGS = dict(background=BACKGROUND, stop_transmittance=0.0)


def timed(run, repeats):
    times, out = [], None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = run()
        times.append(time.perf_counter() - t0)
    return out, sorted(times)[len(times) // 2]


def scene_rows(name, density, emission, width, repeats):
    grid = tv.DenseGrid(density, BOUNDS, emission=emission)
    rays = make_rays(width, "cpu")
    grid64 = tv.DenseGrid(density.double(), BOUNDS, emission=emission.double())
    rays64 = make_rays(width, "cpu", torch.float64)
    with torch.no_grad():
        t0 = time.perf_counter()
        reference = tv.render(grid64, rays64, 2.0 / 4096, **SETTINGS).radiance
        print(f"{name}: reference {time.perf_counter() - t0:.1f} s", flush=True)
        fixed, adaptive = [], []
        for n in (16, 32, 64, 128, 256, 512):
            out, t = timed(lambda: tv.render(grid, rays, 2.0 / n, **SETTINGS), repeats)
            fixed.append({"what": f"step 2/{n}", "step": 2.0 / n, "error": relative_rms(out.radiance, reference), "t": t})
        # What every render of these rays pays whatever its step (clip, bounds, the stacked copy,
        # glue): one at the largest step a tolerance can choose, a few samples per ray.
        largest = pilot_step(grid, largest=True)
        out, t = timed(lambda: tv.render(grid, rays, largest, **SETTINGS), repeats)
        floor = {"what": f"floor: step {largest:g}", "step": largest, "error": relative_rms(out.radiance, reference),
                 "t": t, "floor": True}
        for eps in (1e-2, 1e-3, 1e-4, 1e-5):
            out, t = timed(lambda: tv.render(grid, rays, tolerance=eps, **SETTINGS), repeats)
            step = tv.tolerance_step(grid, rays, eps, **SETTINGS)
            adaptive.append({"what": f"tolerance {eps:g}", "eps": eps, "step": step,
                             "error": relative_rms(out.radiance, reference), "t": t})
    for row in adaptive:
        row["t_fixed"] = fixed_time_at(fixed, row["error"])
        row["t_floor"] = floor["t"]
    return fixed + [floor], adaptive


def scattering_rows(light_name, width, repeats):
    """Fixed steps and tolerance runs of single scattering with one light: (fixed, adaptive) rows."""
    density64 = torch.from_numpy(scattering_density(64))
    bounds64 = torch.tensor(SCATTERING_BOUNDS, dtype=torch.float64)
    o, d = pinhole_rays(scattering_camera(width), 1)
    rays64 = tv.Rays(torch.from_numpy(o), torch.from_numpy(d))
    rays = tv.Rays(rays64.origins.float(), rays64.directions.float())
    phase = tv.HenyeyGreenstein(G)
    grid64 = tv.DenseGrid(density64, bounds64, albedo=torch.tensor(ALBEDO, dtype=torch.float64))
    grid = tv.DenseGrid(density64.float(), bounds64.float(), albedo=torch.tensor(ALBEDO))
    spec = LIGHTS[light_name]
    reference, _ = scattering_reference(grid64, rays64, 2.0 / 256, tv_light(spec, torch.float64, "cpu"), phase,
                                        1 << 20, torch.device("cpu"), light_name)
    reference = torch.from_numpy(reference)
    light = tv_light(spec, torch.float32, "cpu")

    def image(**kw):
        with torch.no_grad():
            return tv.render(grid, rays, lights=[light], phase=phase, **kw).radiance[..., 0].mean(dim=2).double()

    fixed, adaptive = [], []
    for n in (16, 24, 32, 48, 64, 96):
        out, t = timed(lambda: image(step_size=2.0 / n), repeats)
        fixed.append({"what": f"step 2/{n}", "step": 2.0 / n, "error": relative_rms(out, reference), "t": t})
    for eps in (1e-2, 3e-3, 1e-3):
        out, t = timed(lambda: image(tolerance=eps), repeats)
        steps = tv.tolerance_steps(grid, rays, eps, lights=[light], phase=phase)
        volume = "volume" in steps.shadow
        shadows = (f"{steps.shadow[0]} {2.0 / (steps.light_volume_spacing if volume else steps.shadow_step):.0f}")
        adaptive.append({"what": f"tolerance {eps:g}", "eps": eps, "step": steps.step, "shadows": shadows,
                         "error": relative_rms(out, reference), "t": t})
    for row in adaptive:
        row["t_fixed"] = fixed_time_at(fixed, row["error"])
    return fixed, adaptive


def fixed_time_at(fixed, error):
    """Time of the fixed-step sweep at ``error`` (log-log interpolation; None outside the sweep)."""
    points = sorted((r["error"], r["t"]) for r in fixed)
    for (e0, t0), (e1, t1) in zip(points, points[1:]):
        if e0 <= error <= e1 and e0 > 0:
            w = math.log(error / e0) / math.log(e1 / e0)
            return math.exp(math.log(t0) + w * (math.log(t1) - math.log(t0)))
    return None


def main(argv=None):
    parser = benchmark_parser(__doc__, quick="64² rays, 1 repeat", parts=PARTS, device=False)
    parser.add_argument("--width", type=int, default=None, help="rays per image side (default 128; quick 64)")
    parser.add_argument("--repeats", type=int, default=None, help="timed runs per configuration (default 3; quick 1)")
    parser.add_argument("--out-dir", type=Path, default=None, help="where the table and plot go")
    args = parser.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    width = args.width or (64 if args.quick else 128)
    repeats = args.repeats or (1 if args.quick else 3)
    info = machine_info(torch.device("cpu"), torch.get_num_threads())
    results = {}
    if "dense" in args.parts:
        results["dense"] = scene_rows("dense", *make_fields(128, "cpu"), width, repeats)
    if "sparse" in args.parts:
        results["sparse"] = scene_rows("sparse", *sparse_fields(128, "cpu"), width, repeats)
    if "scattering" in args.parts:
        for light_name in LIGHTS:
            results[f"scattering, {light_name}"] = scattering_rows(light_name, width, repeats)
    lines = markdown_header("Tolerance-driven steps against fixed steps", info) + [
        f"{width}² rays, 128³ grids with 3 emission channels, midpoint, no early termination; error = relative "
        f"RMS radiance against float64 at step 2/4096; time = median of {repeats} (tolerance runs include the "
        "pilot); 'fixed at same error' interpolates the fixed-step sweep (log-log).", "",
    ]
    header = ["scene", "run", "step", "shadows (2/n)", "error", "ms", "fixed at same error ms", "ratio",
              "floor / fixed"]
    rows = []
    for name, (fixed, adaptive) in results.items():
        lit = name.startswith("scattering")
        for r in fixed:
            rows.append([name, r["what"], f"{r['step']:.4f}", "auto, as the step" if lit else "", f"{r['error']:.2e}",
                         f"{1e3 * r['t']:.1f}", "", "", ""])
        for r in adaptive:
            same = r["t_fixed"]
            rows.append([name, f"{r['what']} (achieved / ε {r['error'] / r['eps']:.2f})", f"{r['step']:.4f}",
                         r.get("shadows", ""), f"{r['error']:.2e}", f"{1e3 * r['t']:.1f}",
                         "" if same is None else f"{1e3 * same:.1f}", "" if same is None else f"{r['t'] / same:.2f}×",
                         "" if same is None or "t_floor" not in r else f"{r['t_floor'] / same:.2f}×"])
    if any(name.startswith("scattering") for name in results):
        lines += ["Single scattering: 64³ scene of bench_scattering.py, defaults (shadow='auto', early termination "
                  "1e-5), pixel images against a float64 exact-shadow reference at 2/256; 'shadows' of a tolerance "
                  "run: each light's method and its resolution (light-volume spacing or shadow step) as 2/n.", ""]
    lines += ["'floor': a render of the same rays at the largest step a tolerance can choose (a few samples per "
              "ray): what every render pays whatever its step. 'floor / fixed' is the least ratio any render could "
              "reach at that error, pilot or not.", ""]
    lines += markdown_table(header, rows, ["l", "l", "r", "l", "r", "r", "r", "r", "r"]) + ["", f"`{command_line()}`"]
    out = output_dir(args.out_dir, args.quick, "tolerance")
    write_markdown(out / ("tolerance_quick.md" if args.quick else "tolerance.md"), lines)
    try:
        plt = pyplot()
        fig, axes = plt.subplots(1, len(results), figsize=(5 * len(results), 4), squeeze=False)
        for ax, (name, (fixed, adaptive)) in zip(axes[0], results.items()):
            steps = [r for r in fixed if not r.get("floor")]
            ax.loglog([r["error"] for r in steps], [1e3 * r["t"] for r in steps], "o-", label="fixed steps")
            for r in fixed:
                if r.get("floor"):
                    ax.axhline(1e3 * r["t"], ls=":", color="gray", label="floor (any step)")
            ax.loglog([r["error"] for r in adaptive], [1e3 * r["t"] for r in adaptive], "s--", label="tolerance=ε")
            ax.set(xlabel="relative RMS radiance error", ylabel="ms", title=name)
            ax.legend()
        save_figure(fig, out / ("tolerance_quick.png" if args.quick else "tolerance.png"), "time against error")
    except ImportError:
        pass


if __name__ == "__main__":
    main()
