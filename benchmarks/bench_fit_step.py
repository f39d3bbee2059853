"""What a fit step costs, and where, as the grid grows and as the batch grows.

A step of ``torchvol fit`` (:meth:`torchvol.fit.fitting.Fitter.train_step`) on the built-in demo,
single-threaded, at one level of ``R``³ cells (64 … 256, and 384 with ``--large``), starting
from the demo's true density resampled to R (the rays then see what a fit in progress sees:
skipping where it is empty, full marches where it is not). Per configuration: the whole step,
and its parts timed separately on the same grid — the render of the batch with its backward,
the total-variation prior (its gradient added to the step's), Adam's update, the projection and the skip
structures (``bounds_grid``, built from the whole density every render) — median of
``--repeats`` steps after two untimed ones, and the peak resident memory of the process.

Sweeps: ms per step against voxels (4096 rays) and against rays per step (at 64³ and 256³).
Writes ``benchmarks/results/fit_step.md`` and ``fit_step.png``.

Usage::

    python benchmarks/bench_fit_step.py               # 64³, 128³, 256³
    python benchmarks/bench_fit_step.py --large       # and 384³
"""
import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
import torchvol as tv  # noqa: E402
from harness import (  # noqa: E402
    RESULTS, command_line, machine_info, markdown_header, markdown_table, peak_rss_kb, pyplot, reset_peak_rss,
    save_figure, torchvol_source, write_markdown,
)
from torchvol.fit.dataset import load_dataset  # noqa: E402
from torchvol.fit.demo import procedural_density, write_demo_dataset  # noqa: E402
from torchvol.fit.fitting import FitConfig, Fitter, _render  # noqa: E402
from torchvol.ops.total_variation import total_variation_3d_accumulate_  # noqa: E402


def _median_ms(run, repeats: int) -> float:
    run()
    run()
    times = []
    for _ in range(repeats):
        started = time.perf_counter()
        run()
        times.append(time.perf_counter() - started)
    return 1e3 * statistics.median(times)


def measure(dataset, resolution: int, rays: int, repeats: int) -> dict:
    config = FitConfig(resolution=resolution, start_resolution=resolution, batch_rays=rays, lr=0.01, steps=10**6,
                       checkpoint_every=0)
    fitter = Fitter(dataset, config, torch.device("cpu"))
    with torch.no_grad():
        fitter.fields["density"].copy_(procedural_density(resolution))
    reset_peak_rss()
    result = {"resolution": resolution, "rays": rays, "step": _median_ms(fitter.train_step, repeats)}
    result["peak_mb"] = peak_rss_kb() / 1024

    density = fitter.fields["density"]
    generator = torch.Generator().manual_seed(1)

    def render_backward():
        index = torch.randint(fitter.train_pixels.shape[0], (rays,), generator=generator)
        predicted = _render(fitter.grid(), fitter.physics, fitter.train_rays[index], fitter.step_size, fitter.cell)
        (predicted - fitter.train_pixels[index]).square().mean().backward()
        density.grad = None

    buffer = torch.zeros_like(density)

    def prior():
        total_variation_3d_accumulate_(buffer, density.detach(), config.tv_weight)

    def adam():
        density.grad = torch.zeros_like(density) if density.grad is None else density.grad
        fitter.optimizer.step()

    result["render"] = _median_ms(render_backward, repeats)
    result["tv"] = _median_ms(prior, repeats)
    result["adam"] = _median_ms(adam, repeats)
    result["project"] = _median_ms(fitter._project, repeats)
    with torch.no_grad():
        result["skip"] = _median_ms(lambda: fitter.grid().bounds_grid(), repeats)
    return result


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--resolutions", type=int, nargs="+", default=[64, 128, 256])
    parser.add_argument("--large", action="store_true", help="add 384³")
    parser.add_argument("--rays", type=int, nargs="+", default=[1024, 4096, 16384], help="batch sizes of the ray sweep")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--out", type=Path, default=RESULTS)
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    resolutions = args.resolutions + ([384] if args.large else [])
    with tempfile.TemporaryDirectory() as folder:
        write_demo_dataset(folder)
        dataset = load_dataset(folder)
        rows = [measure(dataset, r, 4096, args.repeats) for r in resolutions]
        ray_rows = [measure(dataset, r, n, args.repeats) for r in (resolutions[0], resolutions[-1])
                    for n in args.rays if n != 4096] + [row for row in rows if row["resolution"] in
                                                        (resolutions[0], resolutions[-1])]
    base = rows[0]["step"]
    table = [[f"{r['resolution']}³", r["rays"], f"{r['step']:.0f}", f"{r['step'] / base:.1f}×",
              f"{r['render']:.1f}", f"{r['tv']:.1f}", f"{r['adam']:.1f}", f"{r['project']:.1f}", f"{r['skip']:.1f}",
              f"{r['peak_mb']:.0f}"] for r in rows]
    ray_table = [[f"{r['resolution']}³", r["rays"], f"{r['step']:.0f}", f"{r['render']:.0f}"]
                 for r in sorted(ray_rows, key=lambda r: (r["resolution"], r["rays"]))]
    lines = markdown_header("What a fit step costs, by grid size and batch", machine_info(torch.device("cpu"), 1)) + [
        f"- {command_line()}",
        f"- the built-in demo, one level of R³ cells from the true density resampled, 1 thread; medians of "
        f"{args.repeats} steps (parts timed separately on the same grid); peak RSS of the process so far",
        "",
        "## Against voxels (4096 rays a step)", "",
    ] + markdown_table(["grid", "rays", "step ms", "vs first", "render+backward", "TV prior", "Adam", "projection",
                        "skip structures", "peak MB"], table, "lrrrrrrrrr") + [
        "", "## Against rays per step", "",
    ] + markdown_table(["grid", "rays", "step ms", "render+backward ms"], ray_table, "lrrr")
    write_markdown(args.out / "fit_step.md", lines)

    plt = pyplot()
    fig, (left, right) = plt.subplots(1, 2, figsize=(10, 4))
    voxels = [r["resolution"] ** 3 for r in rows]
    for key, label in (("step", "step"), ("render", "render+backward"), ("tv", "TV prior"), ("adam", "Adam"),
                       ("project", "projection"), ("skip", "skip structures")):
        left.loglog(voxels, [r[key] for r in rows], "o-", label=label)
    left.set_xlabel("voxels")
    left.set_ylabel("ms (4096 rays a step)")
    left.legend(fontsize=8)
    for resolution in sorted({r["resolution"] for r in ray_rows}):
        chosen = sorted((r for r in ray_rows if r["resolution"] == resolution), key=lambda r: r["rays"])
        right.loglog([r["rays"] for r in chosen], [r["step"] for r in chosen], "o-", label=f"{resolution}³ step")
        right.loglog([r["rays"] for r in chosen], [r["render"] for r in chosen], "s--", label=f"{resolution}³ render")
    right.set_xlabel("rays per step")
    right.set_ylabel("ms")
    right.legend(fontsize=8)
    save_figure(fig, args.out / "fit_step.png", title=f"fit step cost ({torchvol_source()})", fontsize=8)


if __name__ == "__main__":
    main()
