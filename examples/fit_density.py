"""Fit a density grid to images of a procedural volume, end to end with torchvol.

The example builds a smoke-like volume in code (Gaussian blobs and a tilted
torus in the box [-1, 1]^3), renders it with torchvol from a ring of pinhole
cameras looking at the origin, and then recovers it from those images alone:
a dense grid of raw values ``raw``, with density ``softplus(raw)``, is fitted
by Adam to batches of random pixels, each rendered differentiably through
``tv.render``. The medium only absorbs, so each pixel is the transmittance
along its ray times a coloured background, ``T * (1.0, 0.9, 0.8)``.

Every sixth view is held out of training; at the end the fitted grid renders
those views and the script reports their mean PSNR next to that of the grid it
started from.

Run it from the repository root (16-56 s on one core of this project's CPU machine, by its load)::

    python examples/fit_density.py
    python examples/fit_density.py --steps 3000 --grid 64 --out /tmp/fit   # longer, finer
    python examples/fit_density.py --device cuda --threads 0               # on a GPU

It writes to ``--out`` (default ``outputs/fit_density``):

* ``heldout.png``: held-out views, targets on the top row, fitted below;
* ``turntable.gif``: the fitted volume on a 24-frame orbit of the ring;
* ``turntable_compare.gif``: the same orbit, ground truth left, fitted right.
"""
import argparse
import sys
import time
from pathlib import Path
from typing import Dict, Optional, Sequence

import kornia
import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

import torchvol as tv
from torchvol.fit.demo import procedural_density

sys.path.insert(0, str(Path(__file__).resolve().parent))  # the examples' shared module
from _common import (  # noqa: E402
    TURNTABLE_FRAMES,
    ProgressBar,
    initial_raw_density,
    psnr_per_view,
    ring_cameras,
    run_with_threads,
    save_outputs,
    total_variation_3d,
)

#: The box holding both the true and the fitted volume, `[[xmin, ymin, zmin], [xmax, ymax, zmax]]`.
BOUNDS = ((-1.0, -1.0, -1.0), (1.0, 1.0, 1.0))
#: Radiance behind the volume; coloured so all three channels carry the same transmittance at different scales.
BACKGROUND = (1.0, 0.9, 0.8)
#: Every HOLDOUT_EVERY-th camera of the ring is kept for evaluation only.
HOLDOUT_EVERY = 6


# --------------------------------------------------------------------------- the scene
# The procedural volume is the built-in demo's (torchvol.fit.demo): three blobs and a tilted torus.


@torch.no_grad()
def render_images(grid: tv.DenseGrid, rays: tv.Rays, step_size: float, background: Tensor) -> Tensor:
    """Images `(..., H, W, 3)` of ``grid`` seen along ``rays`` `(..., H, W)`, without autograd."""
    return tv.render(grid, rays, step_size, background=background).radiance


# --------------------------------------------------------------------------- the fit


def fit(
    rays: tv.Rays,
    targets: Tensor,
    args: argparse.Namespace,
    raw: nn.Parameter,
    bounds: Tensor,
    background: Tensor,
) -> float:
    """Fit ``raw`` in place to the flat training rays `(N,)` and their pixels `(N, 3)`; returns the last loss."""
    optimizer = torch.optim.Adam([raw], lr=args.lr)
    # Decay the learning rate tenfold over the run: large steps find the shapes fast,
    # small ones then settle the fine detail that the held-out PSNR measures.
    schedule = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda step: 0.1 ** (step / args.steps))
    n_rays = targets.shape[0]
    batch = min(args.batch_rays, n_rays)
    progress = ProgressBar(args.steps)
    for step in range(1, args.steps + 1):
        index = torch.randint(n_rays, (batch,), device=targets.device)
        # Rebuilt every step so the graph runs from raw; the values are softplus outputs, so skip validation.
        grid = tv.DenseGrid(F.softplus(raw), bounds, validate=False)
        pred, target = tv.render(grid, rays[index], args.step_size, background=background).radiance, targets[index]
        loss = F.mse_loss(pred, target) + args.tv_weight * total_variation_3d(grid.density)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        schedule.step()
        loss_value = loss.detach().item()
        progress.update(step, loss=loss_value, psnr=kornia.metrics.psnr(pred.detach(), target, 1.0).item())
    progress.close()
    return loss_value


# --------------------------------------------------------------------------- main


def parse_args(argv: Optional[Sequence[str]]) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.ArgumentDefaultsHelpFormatter
    )
    parser.add_argument("--steps", type=int, default=1000, help="optimisation steps")
    parser.add_argument("--resolution", type=int, default=64, help="image height and width in pixels")
    parser.add_argument("--grid", type=int, default=48, help="cells per side of the fitted grid")
    parser.add_argument("--true-grid", type=int, default=64, help="cells per side of the ground-truth grid")
    parser.add_argument("--views", type=int, default=24, help="cameras on the ring (every 6th is held out)")
    parser.add_argument("--batch-rays", type=int, default=4096, help="random training rays per step")
    parser.add_argument("--lr", type=float, default=0.3, help="initial Adam learning rate on the raw grid")
    parser.add_argument(
        "--tv-weight", type=float, default=1e-4, help="weight of a 3D total-variation prior on density (0 for none)"
    )
    parser.add_argument("--step-size", type=float, default=2.0 / 64, help="render step in world units")
    parser.add_argument("--seed", type=int, default=0, help="random seed")
    parser.add_argument("--out", type=Path, default=Path("outputs/fit_density"), help="output directory")
    parser.add_argument("--device", default="cpu", help="torch device, e.g. cpu or cuda")
    # One thread by default: each step is small, so a second thread gains at most about a third on an idle
    # machine, while on a busy one (other jobs on the cores) torch's worker threads made steps ten times slower.
    parser.add_argument("--threads", type=int, default=1, help="CPU threads for torch; 0 for torch's default")
    args = parser.parse_args(argv)
    if args.views < 2:
        parser.error("--views must be at least 2: one to hold out and one to train on")
    for name in ("steps", "resolution", "grid", "true_grid", "batch_rays"):
        if getattr(args, name) < 1:
            parser.error(f"--{name.replace('_', '-')} must be >= 1")
    if args.threads < 0:
        parser.error("--threads must be >= 0")
    return args


def main(argv: Optional[Sequence[str]] = None) -> Dict[str, object]:
    """Run the example; returns the held-out and initial PSNR (dB), per-view PSNRs, seconds and output paths."""
    return run_with_threads(run, parse_args(argv))


def run(args: argparse.Namespace) -> Dict[str, object]:
    """The example proper, for parsed arguments (see :func:`main`)."""
    started = time.perf_counter()
    torch.manual_seed(args.seed)
    device = torch.device(args.device)
    bounds = torch.tensor(BOUNDS, device=device)
    background = torch.tensor(BACKGROUND, device=device)

    # Ground truth: the procedural volume, rendered by torchvol from every camera.
    true_grid = tv.DenseGrid(procedural_density(args.true_grid).to(device), bounds)
    K, cam_to_world = ring_cameras(args.views, args.resolution)
    rays = tv.rays_from_pinhole(K.to(device), cam_to_world.to(device), args.resolution, args.resolution)
    images = render_images(true_grid, rays, args.step_size, background)  # (V, H, W, 3)

    heldout = torch.arange(args.views, device=device) % HOLDOUT_EVERY == 0
    train_rays, train_pixels = rays[~heldout].reshape(-1), images[~heldout].reshape(-1, 3)
    test_rays, test_images = rays[heldout], images[heldout]

    raw = initial_raw_density(args.grid, device)
    initial = render_images(tv.DenseGrid(F.softplus(raw.detach()), bounds), test_rays, args.step_size, background)
    initial_psnr = float(np.mean(psnr_per_view(initial, test_images)))
    print(
        f"{args.views} views at {args.resolution}x{args.resolution} ({int(heldout.sum())} held out); "
        f"fitting a {args.grid}^3 grid to a {args.true_grid}^3 one for {args.steps} steps"
    )

    final_loss = fit(train_rays, train_pixels, args, raw, bounds, background)

    fitted_grid = tv.DenseGrid(F.softplus(raw.detach()), bounds)
    fitted = render_images(fitted_grid, test_rays, args.step_size, background)
    per_view = psnr_per_view(fitted, test_images)
    heldout_psnr = float(np.mean(per_view))

    # The orbit is turned half a frame against the ring, so with the default 24 views no frame is a training view.
    K_turn, pose_turn = ring_cameras(TURNTABLE_FRAMES, args.resolution, phase=0.5)
    turn_rays = tv.rays_from_pinhole(K_turn.to(device), pose_turn.to(device), args.resolution, args.resolution)
    paths = save_outputs(
        args.out,
        test_images,
        fitted,
        render_images(true_grid, turn_rays, args.step_size, background),
        render_images(fitted_grid, turn_rays, args.step_size, background),
    )

    seconds = time.perf_counter() - started
    per_view_text = ", ".join(f"{p:.2f}" for p in per_view)
    print(f"held-out PSNR {heldout_psnr:.2f} dB (initial grid {initial_psnr:.2f} dB); per view: {per_view_text}")
    print(f"wrote {', '.join(paths.values())}")
    print(f"wall time {seconds:.1f} s")
    return {
        "heldout_psnr": heldout_psnr,
        "initial_psnr": initial_psnr,
        "heldout_psnr_per_view": per_view,
        "final_loss": final_loss,
        "seconds": seconds,
        "outputs": paths,
    }


if __name__ == "__main__":
    main()
