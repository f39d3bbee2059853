"""Thread scaling of the main workloads: the same renders at 1, 2, ... threads, in one run.

Workloads (the scenes of the other benchmarks, ``scenes.py``):

* ``dense``: absorption-emission on the 128³ scene with 3 emission channels, 256² camera rays,
  step 2/256 (``bench_quadrature.py``): forward under ``torch.no_grad`` and forward+backward.
* ``sparse``: the same on the sparse scene (``bench_tracking.py``): skipping and early termination act.
* ``scattering``: single scattering, 64³ lumpy medium, a directional light, 128² rays, the light
  transmittance volume (``bench_scattering.py``'s scene): forward.

For each thread count every job is timed in rounds (``harness.time_rounds``: a warm-up, then the
order alternating), so a slow spell of the machine spreads over all of them; the table gives the
median (min) and the speed-up over one thread. Nothing in the design serialises a large batch on one
thread: every C++ op splits its rays (or cells) over threads by work (``cpp_ext/segments.h``).

    python benchmarks/bench_threads.py                 # 1 .. all cores
    python benchmarks/bench_threads.py --quick         # smaller images, fewer rounds
"""
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from harness import (  # noqa: E402
    benchmark_parser, command_line, fmt_ms_min, machine_info, markdown_header, markdown_table, output_dir,
    time_rounds, write_markdown,
)
from scenes import (  # noqa: E402
    BOUNDS, G, LIGHTS, SCATTERING_BOUNDS, fwd, fwd_bwd, make_fields, make_rays, pinhole_rays, render_image,
    scattering_camera, scattering_density, sparse_fields, tv_light,
)

import torchvol as tv  # noqa: E402

PARTS = {
    "dense": "absorption-emission, dense 128³ scene: fwd and fwd+bwd",
    "sparse": "absorption-emission, sparse 128³ scene (skipping acts): fwd and fwd+bwd",
    "scattering": "single scattering, 64³ medium, a directional light, light volume: fwd",
}
STEP = 2.0 / 256


def emission_jobs(name, density, emission, rays):
    grid = tv.DenseGrid(density, BOUNDS, emission=emission)
    d_leaf, e_leaf = density.clone().requires_grad_(), emission.clone().requires_grad_()
    return {(name, "fwd"): lambda: fwd(grid, rays, STEP),
            (name, "fwd+bwd"): lambda: fwd_bwd(d_leaf, e_leaf, rays, STEP)}


def scattering_jobs(width):
    density = torch.from_numpy(scattering_density(64)).float()
    grid = tv.DenseGrid(density, SCATTERING_BOUNDS, albedo=0.8)
    origins, directions = pinhole_rays(scattering_camera(width), 1)
    rays = tv.Rays(torch.from_numpy(origins).float(), torch.from_numpy(directions).float())
    light = tv_light(LIGHTS["directional"], torch.float32, "cpu")
    phase = tv.HenyeyGreenstein(G)
    return {("scattering", "fwd"): lambda: render_image(grid, rays, 1.6 / 128, light, phase, shadow="volume")}


def main(argv=None):
    parser = benchmark_parser(__doc__, quick="smaller images and fewer rounds", parts=PARTS, device=False,
                              threads_help="the largest thread count (default: torch's choice)")
    parser.add_argument("--repeats", type=int, default=None, help="timed rounds per thread count (default 5; quick 2)")
    parser.add_argument("--out-dir", type=Path, default=None, help="where the table goes (default benchmarks/results)")
    args = parser.parse_args(argv)
    top = args.threads or torch.get_num_threads()
    counts = sorted({1, 2, top} if top >= 2 else {1})
    repeats = args.repeats or (2 if args.quick else 5)
    width = 96 if args.quick else 256
    info = machine_info(torch.device("cpu"), top)
    print("\n".join(info))
    jobs = {}
    if "dense" in args.parts:
        density, emission = make_fields(128, "cpu")
        jobs.update(emission_jobs("dense", density, emission, make_rays(width, "cpu")))
    if "sparse" in args.parts:
        density, emission = sparse_fields(128, "cpu")
        jobs.update(emission_jobs("sparse", density, emission, make_rays(width, "cpu")))
    if "scattering" in args.parts:
        jobs.update(scattering_jobs(64 if args.quick else 128))
    times = {}
    for threads in counts:
        torch.set_num_threads(threads)
        times[threads] = time_rounds(jobs, None, repeats, f"{threads} thread{'s' if threads > 1 else ''}")
    torch.set_num_threads(top)
    header = ["workload", "kind"] + [f"{n} thr ms" for n in counts] + [f"{n} thr speed-up" for n in counts[1:]]
    rows = []
    for key in jobs:
        one = times[1][key][0]
        rows.append([key[0], key[1]] + [fmt_ms_min(*times[n][key]) for n in counts]
                    + [f"{one / times[n][key][0]:.2f}×" for n in counts[1:]])
    lines = markdown_header("Thread scaling", info) + [
        f"Rays {width}² (scattering {64 if args.quick else 128}²), step 2/256, {repeats} rounds per thread count; "
        "median (min) ms; speed-up = median at 1 thread / median at n.", "",
    ] + markdown_table(header, rows, ["l", "l"] + ["r"] * (len(header) - 2)) + ["", f"`{command_line()}`"]
    out = output_dir(args.out_dir, args.quick, "threads")
    print(f"wrote {write_markdown(out / ('threads_quick.md' if args.quick else 'threads.md'), lines)}")


if __name__ == "__main__":
    main()
