"""The ``torchvol`` command: ``fit``, ``render`` and ``demo-data``.

::

    torchvol fit [DATA] --out DIR [options]      # fit a grid to a dataset (the built-in demo without DATA)
    torchvol render GRID --cameras transforms.json --out DIR
    torchvol demo-data DIR                       # the built-in demo, written as a dataset folder
    torchrun --nproc_per_node N -m torchvol fit DATA --out DIR   # rays sharded over N processes

``python -m torchvol ...`` is the same command. ``torchvol fit --help`` explains every option;
the dataset format is :mod:`torchvol.fit.dataset`'s (a NeRF-synthetic folder with a
``"torchvol"`` object for the physics, or an ``.npz`` of rays and pixels).
"""
import argparse
import math
import sys
import tempfile
import time
from dataclasses import fields
from pathlib import Path
from typing import Optional, Sequence

import torch

__all__ = ["main"]


def _fit_parser(commands) -> None:
    from .fitting import FitConfig

    defaults = FitConfig()
    parser = commands.add_parser(
        "fit", help="fit a volume to multi-view images",
        description="Fit a dense grid (density, and emission or albedo as the dataset's physics says) to the "
                    "images of DATA, from an all-zero grid, coarse to fine; write grid.npz, grid.vol, "
                    "metrics.json, curves.png, heldout.png, turntable.gif and checkpoint.pt to --out.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    parser.add_argument("data", nargs="?", default=None,
                        help="a dataset folder (transforms_train.json, ...) or an .npz of rays and pixels; "
                             "without it, the built-in demo (torchvol demo-data)")
    parser.add_argument("--out", type=Path, default=Path("outputs/fit"), help="output folder")
    parser.add_argument("--resolution", type=int, default=defaults.resolution,
                        help="final grid cells along the box's longest side")
    parser.add_argument("--start-resolution", type=int, default=defaults.start_resolution,
                        help="cells along the longest side at the first (coarsest) level; doubled until --resolution")
    parser.add_argument("--steps", type=int, default=defaults.steps,
                        help="optimiser steps in all; None: 1000, or, with --max-seconds, as many as the budget "
                             "holds (timed at every level before the fit: the schedule fills the budget)")
    parser.add_argument("--max-seconds", type=float, default=None,
                        help="the fitting time (evaluations excluded) to plan for when --steps is not given; the fit "
                             "stops there in any case and writes every output as at a normal end")
    parser.add_argument("--batch-rays", type=int, default=defaults.batch_rays, help="rays per step, over all processes")
    parser.add_argument("--lr", type=float, default=defaults.lr,
                        help="initial Adam learning rate, in density per step; None: the largest rate that does about "
                             "as well as the best in short probe runs at the coarsest level (docs/fitting.md)")
    parser.add_argument("--lr-decay", type=float, default=defaults.lr_decay,
                        help="learning rate at the last step, as a fraction of --lr (exponential decay)")
    parser.add_argument("--field-lr-scale", type=float, default=defaults.field_lr_scale,
                        help="learning rate of emission and albedo, as a fraction of the density's (default: "
                             "0.03; 0.01 for emission as a colour)")
    parser.add_argument("--tv-weight", type=float, default=defaults.tv_weight,
                        help="weight of the 3-D total-variation prior on density and emission")
    parser.add_argument("--sparsity-weight", type=float, default=defaults.sparsity_weight,
                        help="weight of the mean density (an L1 prior: empty space stays empty)")
    parser.add_argument("--parametrisation", choices=["projected", "softplus"], default=defaults.parametrisation,
                        help="softplus: density = softplus(raw), emission too, albedo = sigmoid(raw) (multiplicative "
                             "steps near 0); projected: the fields themselves, clamped into range after each step "
                             "(starts from an all-zero grid)")
    parser.add_argument("--init-density", type=float, default=None,
                        help="the constant density the fit starts from (default 0.05 with softplus, 0 projected)")
    parser.add_argument("--cell-step", type=float, default=defaults.cell_step,
                        help="render step, in cells of the current level")
    parser.add_argument("--seed", type=int, default=defaults.seed, help="seed of the ray batches")
    parser.add_argument("--device", default="cpu",
                        help="torch device (cpu, cuda, cuda:1); under torchrun with cuda, each rank takes cuda:LOCAL_RANK")
    parser.add_argument("--threads", type=int, default=1,
                        help="CPU threads for torch (0: torch's default). One by default: a step's batch is small, "
                             "and on a machine shared with other jobs more threads stall")
    parser.add_argument("--resume", action="store_true", help="continue from --out/checkpoint.pt if it is there")
    parser.add_argument("--eval-every", type=int, default=defaults.eval_every,
                        help="evaluate the held-out views (PSNR, SSIM) every this many steps (0: at the end only; "
                             "None: four times in all)")
    parser.add_argument("--checkpoint-every", type=int, default=defaults.checkpoint_every,
                        help="write checkpoint.pt every this many steps (0: at the end only)")
    parser.add_argument("--holdout-every", type=int, default=defaults.holdout_every,
                        help="without a test or val split, hold out every n-th training view")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    parser.set_defaults(run=_run_fit)


def _render_parser(commands) -> None:
    parser = commands.add_parser(
        "render", help="render a fitted grid from the cameras of a transforms file",
        description="Render GRID (a grid.npz of torchvol fit) from every camera of a transforms JSON file "
                    "(NeRF-synthetic format, OpenGL poses) with the physics stored in the grid: a PNG per view "
                    "and a turntable GIF in --out.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    parser.add_argument("grid", type=Path, help="grid.npz written by torchvol fit")
    parser.add_argument("--cameras", type=Path, required=True, help="a transforms_*.json file")
    parser.add_argument("--out", type=Path, required=True, help="output folder")
    parser.add_argument("--step", type=float, default=None, help="render step in world units (default: half a cell)")
    parser.add_argument("--device", default="cpu", help="torch device")
    parser.add_argument("--threads", type=int, default=0, help="CPU threads for torch (0: torch's default)")
    parser.set_defaults(run=_run_render)


def _demo_parser(commands) -> None:
    parser = commands.add_parser(
        "demo-data", help="write the built-in demo as a dataset folder",
        description="Write the built-in demo (a procedural absorbing volume seen by a ring of cameras) to DIR "
                    "in the dataset format torchvol fit reads: transforms_train.json, transforms_test.json "
                    "and 16-bit PNGs.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    parser.add_argument("out", type=Path, help="the folder to write")
    parser.add_argument("--views", type=int, default=24, help="cameras on the ring (every 6th is a test view)")
    parser.add_argument("--image-size", type=int, default=64, help="image height and width in pixels")
    parser.add_argument("--truth-resolution", type=int, default=64, help="cells per side of the procedural volume")
    parser.set_defaults(run=_run_demo)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="torchvol", description=__doc__.split("\n\n")[0])
    commands = parser.add_subparsers(dest="command", required=True, metavar="{fit,render,demo-data}")
    _fit_parser(commands)
    _render_parser(commands)
    _demo_parser(commands)
    return parser


def _set_threads(threads: int) -> None:
    if threads < 0:
        raise SystemExit("torchvol: --threads must be >= 0")
    if threads:
        torch.set_num_threads(threads)


def _run_fit(args: argparse.Namespace) -> int:
    import os

    from .dataset import DatasetError, load_dataset
    from .demo import write_demo_dataset
    from .distributed import process_group
    from .fitting import FitConfig, fit

    _set_threads(args.threads)
    names = {f.name for f in fields(FitConfig)}
    config = FitConfig(**{name: getattr(args, name) for name in names if hasattr(args, name)})
    try:
        config.check()
    except ValueError as error:
        raise SystemExit(f"torchvol fit: --{str(error).replace('_', '-')}")
    if args.out.exists() and not args.out.is_dir():
        raise SystemExit(f"torchvol fit: --out {args.out} is a file, not a folder")
    device = torch.device(args.device)
    if device.type == "cuda" and "LOCAL_RANK" in os.environ:
        device = torch.device("cuda", int(os.environ["LOCAL_RANK"]))
    group = process_group(device)
    started = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="torchvol-demo-") as scratch:
        source = args.data
        if source is None:  # the built-in demo, through the same reader as any dataset
            source = Path(scratch) / "demo"
            write_demo_dataset(source)
        try:
            dataset = load_dataset(source)
        except DatasetError as error:
            raise SystemExit(f"torchvol fit: {error}")
        if args.data is None:
            dataset.source = "built-in demo (torchvol demo-data)"
        if group.is_writer:
            train = dataset.train.pixels
            print(f"{dataset.source}: {dataset.physics.model} model, {dataset.channels} channel(s), "
                  f"{train.shape[0]} training {'views' if dataset.train.K is not None else 'rays'}, held out: "
                  f"{dataset.heldout_split}; {group.world} process(es)", flush=True)
        try:
            metrics = fit(dataset, config, args.out, device=device, resume=args.resume, group=group,
                          progress=not args.quiet)
        except (ValueError, FloatingPointError) as error:  # settings that do not fit the data or checkpoint
            raise SystemExit(f"torchvol fit: {error}")
    group.close()
    if metrics:
        final = metrics["final"]
        psnr = final.get("psnr")
        ssim = final.get("ssim")
        print(f"held-out PSNR {psnr:.2f} dB" + (f", SSIM {ssim:.4f}" if ssim is not None else "")
              if psnr is not None else "no held-out views")
        print(f"{metrics['steps']} steps, {metrics['fitting_seconds']:.1f} s of fitting, "
              f"{time.perf_counter() - started:.1f} s in all; wrote {args.out}/: {', '.join(metrics['outputs'])}")
    return 0


def _run_render(args: argparse.Namespace) -> int:
    from .dataset import DatasetError, load_cameras, physics_from_json
    from .fitting import render_views
    from ..core.grid import DenseGrid
    from .outputs import to_uint8, turntable_cameras, write_gif, write_image
    from ..core.rays import rays_from_pinhole

    _set_threads(args.threads)
    if args.step is not None and not (math.isfinite(args.step) and args.step > 0):
        raise SystemExit(f"torchvol render: --step must be a finite number > 0 (world units), got {args.step!r}")
    device = torch.device(args.device)
    try:
        grid = DenseGrid.load(args.grid, device=device)
        metadata = DenseGrid.load_metadata(args.grid)
    except (OSError, ValueError, KeyError) as error:
        raise SystemExit(f"torchvol render: {args.grid}: {error}")
    physics_json = metadata.get("physics")
    background = (physics_json or {}).get("background", 1.0)
    if grid.channels is not None:
        channels = grid.channels
    elif grid.albedo is not None and grid.albedo.dim() >= 1:
        channels = grid.albedo.shape[0]  # (C,) or (C, D, H, W)
    else:
        channels = len(background) if isinstance(background, list) else 1
    try:
        physics = physics_from_json(physics_json or {"model": "absorption"}, channels, where=str(args.grid))
        K, poses, height, width = load_cameras(args.cameras)
    except DatasetError as error:
        raise SystemExit(f"torchvol render: {error}")
    step = args.step if args.step is not None else 0.5 * float(grid.cell_size.min())
    args.out.mkdir(parents=True, exist_ok=True)
    rays = rays_from_pinhole(K.to(device), poses.to(device), height, width)
    peak = None
    for view in range(rays.shape[0]):
        image = render_views(grid, physics, rays[view], step).cpu()
        peak = peak or max(1.0, float(image.max()))
        write_image(args.out / f"view_{view:03d}.png", to_uint8(image, peak, min_size=0))
    K_turn, poses_turn, h, w = turntable_cameras(grid.bounds, poses, K, (height, width))
    frames = render_views(grid, physics, rays_from_pinhole(K_turn.to(device), poses_turn.to(device), h, w), step)
    write_gif(args.out / "turntable.gif", to_uint8(frames.cpu(), peak, min_size=0))
    print(f"wrote {rays.shape[0]} views (view_000.png ...) and turntable.gif to {args.out}/")
    return 0


def _run_demo(args: argparse.Namespace) -> int:
    from .demo import write_demo_dataset

    try:
        write_demo_dataset(args.out, views=args.views, image_size=args.image_size,
                           truth_resolution=args.truth_resolution)
    except ValueError as error:
        raise SystemExit(f"torchvol demo-data: {error}")
    print(f"wrote the built-in demo to {args.out}/ (transforms_train.json, transforms_test.json, train/, test/)")
    return 0


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Run the command with ``argv`` (default ``sys.argv[1:]``); returns the exit status."""
    args = build_parser().parse_args(list(argv) if argv is not None else None)
    return args.run(args)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
