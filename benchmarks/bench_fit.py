"""Held-out PSNR against fitting time on the built-in demo: ``torchvol fit`` against a plain Adam loop.

Both fit the demo dataset (``torchvol demo-data``: 20 training and 4 test views of 64², an
absorbing procedural volume over a coloured background) for the same fitting time, on the
same rays, with the same batch size, and are evaluated on the test views every
``--eval-every`` steps (evaluation time is not counted).

*plain loop* — frozen here as the baseline, do not tune it: what a user writes around
``tv.render`` (the recipe of ``examples/fit_density.py``): a raw grid at the final resolution
with density ``softplus(raw)``, starting at density 0.05, Adam at learning rate 0.3 decaying
tenfold over ``--steps``, a 3-D TV prior of weight 1e-4, the render step half a cell.

*torchvol fit* — the command's defaults (:class:`torchvol.fit.fitting.FitConfig`), from an
all-zero grid, coarse to fine.

Writes ``benchmarks/results/fit.md`` and ``fit.png``. Usage::

    python benchmarks/bench_fit.py                 # 60 s each, resolution 64
    python benchmarks/bench_fit.py --seconds 20    # shorter
"""
import json
import math
import sys
import tempfile
import time
from pathlib import Path

import torch
import torch.nn.functional as F

sys.path.insert(0, str(Path(__file__).resolve().parent))
import torchvol as tv  # noqa: E402
from harness import (  # noqa: E402
    RESULTS, apply_machine_options, benchmark_parser, machine_info, markdown_header, markdown_table, pyplot,
    save_figure, torchvol_source, write_markdown,
)
from torchvol.fit.dataset import load_dataset  # noqa: E402
from torchvol.fit.demo import write_demo_dataset  # noqa: E402
from torchvol.fit.fitting import FitConfig, Fitter, fit, grid_shape, render_views, total_variation_3d  # noqa: E402

#: The frozen plain loop's recipe.
PLAIN = {"lr": 0.3, "lr_decay": 0.1, "tv_weight": 1e-4, "init_density": 0.05, "cell_step": 0.5}


def plain_loop(dataset, resolution: int, steps: int, seconds: float, batch: int, eval_every: int, seed: int):
    """The baseline: softplus grid at the final resolution, Adam, TV; returns its evaluations."""
    generator = torch.Generator().manual_seed(seed)
    bounds = dataset.physics.bounds
    shape = grid_shape(bounds, resolution)
    raw = torch.full(shape, math.log(math.expm1(PLAIN["init_density"])), requires_grad=True)
    optimizer = torch.optim.Adam([raw], lr=PLAIN["lr"])
    rays = dataset.train.rays.reshape(-1)
    pixels = dataset.train.pixels.reshape(-1, dataset.channels)
    step_size = PLAIN["cell_step"] * float(((bounds[1] - bounds[0]) / torch.tensor(shape[::-1])).min())
    background = dataset.physics.background
    heldout = dataset.heldout
    evaluations, elapsed = [], 0.0

    def evaluate(step):
        grid = tv.DenseGrid(F.softplus(raw.detach()), bounds)
        predicted = render_views(grid, dataset.physics, heldout.rays, step_size)
        psnr = [float(tv_psnr(p, t)) for p, t in zip(predicted, heldout.pixels)]
        evaluations.append({"step": step, "seconds": elapsed, "psnr": sum(psnr) / len(psnr)})

    step = 0
    while step < steps and elapsed < seconds:
        started = time.perf_counter()
        for group in optimizer.param_groups:
            group["lr"] = PLAIN["lr"] * PLAIN["lr_decay"] ** (step / steps)
        index = torch.randint(pixels.shape[0], (batch,), generator=generator)
        grid = tv.DenseGrid(F.softplus(raw), bounds, validate=False)
        predicted = tv.render(grid, rays[index], step_size, background=background, validate=False).radiance
        loss = F.mse_loss(predicted, pixels[index]) + PLAIN["tv_weight"] * total_variation_3d(grid.density)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        step += 1
        elapsed += time.perf_counter() - started
        if step % eval_every == 0:
            evaluate(step)
    if not evaluations or evaluations[-1]["step"] != step:
        evaluate(step)
    return evaluations


def tv_psnr(predicted, target):
    import kornia

    return kornia.metrics.psnr(predicted, target, 1.0)


def command_fit(dataset, resolution: int, steps: int, seconds: float, batch: int, eval_every: int, seed: int):
    config = FitConfig(resolution=resolution, steps=steps, max_seconds=seconds, batch_rays=batch,
                       eval_every=eval_every, checkpoint_every=0, seed=seed)
    with tempfile.TemporaryDirectory() as out:
        metrics = fit(dataset, config, out, progress=False)
    return [{"step": e["step"], "seconds": e["seconds"], "psnr": e["psnr"]} for e in metrics["evaluations"]]


def first_time_at(evaluations, psnr):
    """Fitting seconds of the first evaluation at or above ``psnr`` (None if never)."""
    for e in evaluations:
        if e["psnr"] >= psnr:
            return e["seconds"]
    return None


def main():
    parser = benchmark_parser(__doc__, device=False, threads_help="torch.set_num_threads (default 1)", threads_default=1)
    parser.add_argument("--seconds", type=float, default=60.0, help="fitting time of each method")
    parser.add_argument("--steps", type=int, default=FitConfig().steps, help="schedule length of both")
    parser.add_argument("--resolution", type=int, default=FitConfig().resolution)
    parser.add_argument("--batch-rays", type=int, default=FitConfig().batch_rays)
    parser.add_argument("--eval-every", type=int, default=50)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    apply_machine_options(args)
    started = time.perf_counter()
    with tempfile.TemporaryDirectory() as folder:
        write_demo_dataset(folder)
        dataset = load_dataset(folder)
    common = (args.resolution, args.steps, args.seconds, args.batch_rays, args.eval_every, args.seed)
    zero = Fitter(dataset, FitConfig(resolution=args.resolution), torch.device("cpu")).evaluate()["psnr"]
    runs = {"torchvol fit": command_fit(dataset, *common), "plain loop": plain_loop(dataset, *common)}

    plain_final = runs["plain loop"][-1]["psnr"]
    command_final = runs["torchvol fit"][-1]["psnr"]
    reach = first_time_at(runs["torchvol fit"], plain_final)
    plain_time = runs["plain loop"][-1]["seconds"]
    lines = markdown_header("Fitting the built-in demo: held-out PSNR against fitting time",
                            machine_info(torch.device("cpu"), args.threads)) + [
        f"- torchvol: {torchvol_source()}",
        f"- reproduce: `python benchmarks/bench_fit.py --seconds {args.seconds:g}`; total wall time "
        f"{time.perf_counter() - started:.0f} s",
        f"- data: the built-in demo (20 training, 4 test views of 64²); batch {args.batch_rays} rays; "
        f"final resolution {args.resolution}³; schedule {args.steps} steps; at most {args.seconds:g} s of "
        f"fitting each (evaluations every {args.eval_every} steps, not counted); {args.threads} thread(s)",
        f"- plain loop (frozen): softplus grid at {args.resolution}³ from density 0.05, Adam lr 0.3 decaying 10× "
        "over the schedule, TV 1e-4, step half a cell; torchvol fit: its defaults from an all-zero grid "
        f"(held-out PSNR of that grid {zero:.2f} dB)",
        "",
    ]
    lines += markdown_table(
        ["method", "steps", "fitting s", "held-out PSNR dB", "best PSNR dB"],
        [[name, e[-1]["step"], f"{e[-1]['seconds']:.1f}", f"{e[-1]['psnr']:.2f}", f"{max(x['psnr'] for x in e):.2f}"]
         for name, e in runs.items()], "lrrrr")
    lines += [
        "",
        f"torchvol fit reaches the plain loop's final {plain_final:.2f} dB after "
        + (f"{reach:.1f} s ({reach / plain_time:.2f}× the plain loop's {plain_time:.1f} s)" if reach is not None
           else "— (never)")
        + f"; it ends {command_final - plain_final:+.2f} dB from it.",
        "",
        "Evaluations (fitting seconds, PSNR dB):",
        "",
    ]
    picks = {name: [e[round(i * (len(e) - 1) / 7)] for i in range(8)] for name, e in runs.items()}
    lines += markdown_table(["method"] + [f"e{i}" for i in range(1, 9)],
                            [[name] + [f"{e['seconds']:.1f} s: {e['psnr']:.2f}" for e in p] for name, p in picks.items()],
                            "l" + "r" * 8)
    write_markdown(RESULTS / "fit.md", lines)
    (RESULTS / "fit.json").write_text(json.dumps(runs, indent=1) + "\n")
    try:
        figure, axis = pyplot().subplots(figsize=(6, 3.6))
        for name, evaluations in runs.items():
            axis.plot([e["seconds"] for e in evaluations], [e["psnr"] for e in evaluations], label=name)
        axis.set(xlabel="fitting time (s)", ylabel="held-out PSNR (dB)", title="built-in demo")
        axis.grid(True, alpha=0.3)
        axis.legend()
        save_figure(figure, RESULTS / "fit.png", dpi=110)
    except ImportError:
        pass


if __name__ == "__main__":
    main()
