"""Fit a density grid to multi-view images of a lit, scattering medium.

The example builds a cloud-like medium in code (Gaussian puffs and a tilted
ring in the box [-1, 1]^3) with single-scattering albedo 0.8 and a
Henyey-Greenstein phase function of g = 0.4, lights it with one warm
directional light (and, with ``--point-light``, also a bluish point light)
and photographs it from a ring of cameras against a black background. The
target images are rendered by Mitsuba 3 (``volpath`` with ``max_depth=2``:
exactly single scattering, by unbiased delta / ratio tracking) where it is
installed, and by torchvol itself at a fine step otherwise. For Mitsuba,
torchvol renders each pixel with the rays Mitsuba's own sensor generates
(``--pixel-samples`` x ``--pixel-samples`` of them, averaged), so both render
the same pixels.

A dense grid of raw values ``raw``, with density ``softplus(raw)``, is then
fitted by Adam to batches of random training pixels (one of each pixel's rays
at random per step) rendered differentiably through ``tv.render``; albedo, phase function and lights are known, only the
density is fitted. Gradients reach the density through the camera rays and
through the shadow rays (here the light transmittance volume of the
directional light, see :mod:`torchvol.march.scattering`): more matter scatters more
light towards the camera but also shadows the matter behind it.

Every fourth view is held out of training; at the end the fitted grid renders
those views and the script reports their mean PSNR next to that of the grid it
started from. PSNR is measured on images divided by the targets' peak value,
the same normalisation the written images use. Mitsuba's targets carry Monte
Carlo noise (at the default 512 spp the held-out views are 39 to 45 dB from
their noise-free images), which weighs on the held-out PSNR: the defaults
reach about 38 dB against Mitsuba's targets and 42 dB against torchvol's
noise-free ones.

Run it from the repository root (about 40 s on two idle CPU cores, 40 % of it
Mitsuba's renders of the targets)::

    python examples/fit_single_scattering.py
    python examples/fit_single_scattering.py --renderer torchvol       # without Mitsuba
    python examples/fit_single_scattering.py --steps 600 --grid 40 --spp 2048 --out /tmp/fit   # longer, finer

It writes to ``--out`` (default ``outputs/fit_single_scattering``):

* ``heldout.png``: held-out views, targets on the top row, fitted below;
* ``turntable.gif``: the fitted medium on a 24-frame orbit of the ring;
* ``turntable_compare.gif``: the same orbit rendered by torchvol, ground truth
  left, fitted right.
"""
import argparse
import math
import sys
import time
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple

import kornia
import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

import torchvol as tv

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

#: The box holding both the true and the fitted medium, `[[xmin, ymin, zmin], [xmax, ymax, zmax]]`.
BOUNDS = ((-1.0, -1.0, -1.0), (1.0, 1.0, 1.0))
#: Single-scattering albedo sigma_s / sigma_t of the medium (known to the fit).
ALBEDO = 0.8
#: Henyey-Greenstein asymmetry: g > 0 scatters forward (known to the fit).
PHASE_G = 0.4
#: The directional light: the direction it travels (down and across the ring) and its RGB irradiance.
SUN_DIRECTION = (-0.45, 0.35, -0.82)
SUN_IRRADIANCE = (9.0, 8.0, 6.5)
#: The optional point light (``--point-light``): position and RGB intensity (E = I / r^2).
POINT_POSITION = (1.2, -1.1, 0.9)
POINT_INTENSITY = (5.0, 6.0, 8.0)
#: Every HOLDOUT_EVERY-th camera of the ring is kept for evaluation only.
HOLDOUT_EVERY = 4
#: Mitsuba's seeds: view v (< SEED_BASE) of light l (0 or 1) renders with seed SEED_BASE * (2 * --seed + l) + v,
#: so all renders are independent.
SEED_BASE = 1000


# --------------------------------------------------------------------------- the scene


def procedural_density(size: int) -> Tensor:
    """A `(size, size, size)` extinction on the cells of ``BOUNDS``: puffs of a cloud and a tilted ring.

    Smooth, fading out well inside the box, so a coarser fitted grid can
    represent it. Peaks are 2 to 7 per unit length: optical depths through it
    reach about 4, so the light is shadowed noticeably but still reaches the
    far side.
    """
    centres = (torch.arange(size, dtype=torch.float32) + 0.5) / size * 2.0 - 1.0  # cell centres in [-1, 1]
    z, y, x = torch.meshgrid(centres, centres, centres, indexing="ij")  # density[k, j, i]: x on the last axis
    points = torch.stack([x, y, z], dim=-1)

    density = torch.zeros(size, size, size)
    puffs = (  # (centre, standard deviation, peak density)
        ((0.05, 0.00, 0.00), 0.22, 2.0),
        ((0.35, 0.20, 0.30), 0.15, 5.0),
        ((-0.35, 0.25, -0.10), 0.17, 3.5),
        ((0.15, -0.35, -0.30), 0.13, 6.0),
        ((-0.25, -0.25, 0.40), 0.10, 7.0),
    )
    for centre, sigma, peak in puffs:
        r2 = (points - torch.tensor(centre)).square().sum(dim=-1)
        density += peak * torch.exp(-0.5 * r2 / sigma**2)

    # A ring of major radius 0.65 in the plane tilted 35 degrees about y: density
    # falls off as a Gaussian of the distance to its core circle.
    tilt = math.radians(35.0)
    rotate_y = torch.tensor(
        [[math.cos(tilt), 0.0, math.sin(tilt)], [0.0, 1.0, 0.0], [-math.sin(tilt), 0.0, math.cos(tilt)]]
    )
    local = points @ rotate_y  # world -> ring frame (row vectors, so this applies the inverse rotation)
    in_plane = torch.linalg.vector_norm(local[..., :2], dim=-1)
    ring_distance = torch.sqrt((in_plane - 0.65).square() + local[..., 2].square())
    density += 4.0 * torch.exp(-0.5 * (ring_distance / 0.08).square())
    return density


def scene_lights(point_light: bool, device: torch.device) -> List[tv.Light]:
    """The torchvol lights: the directional one, and the point light if asked for."""
    lights = [tv.DirectionalLight(SUN_DIRECTION, SUN_IRRADIANCE)]
    if point_light:
        lights.append(tv.PointLight(POINT_POSITION, POINT_INTENSITY))
    return [light.to(device) for light in lights]


def mitsuba_lights(point_light: bool) -> List[dict]:
    """The same lights as :func:`scene_lights`, as ``mitsuba_reference`` light dicts."""
    lights = [{"type": "directional", "direction": SUN_DIRECTION, "irradiance": SUN_IRRADIANCE}]
    if point_light:
        lights.append({"type": "point", "position": POINT_POSITION, "intensity": POINT_INTENSITY})
    return lights


def pixel_rays(K: Tensor, cam_to_world: Tensor, resolution: int, samples: int) -> tv.Rays:
    """Rays `(V, H, W, S)` at ``samples`` x ``samples`` stratified positions inside each pixel.

    The camera is rendered at ``samples`` times the resolution (pixel centres
    of the fine image are the stratified positions of the coarse one), and the
    fine pixels are grouped by coarse pixel. Sample ``s = a * samples + b`` of
    pixel (row, col) sits at ``(col + (b + 0.5) / samples, row + (a + 0.5) / samples)``,
    the order of ``mitsuba_reference.camera_rays``.
    """
    fine_K = K.clone()
    fine_K[..., :2, :] *= samples  # focal lengths and principal point, in fine pixels
    fine = tv.rays_from_pinhole(fine_K, cam_to_world, resolution * samples, resolution * samples)
    n_views, n = K.shape[0], resolution

    def group(x: Tensor) -> Tensor:  # (V, n*s, n*s, 3) -> (V, n, n, s*s, 3)
        x = x.reshape(n_views, n, samples, n, samples, 3).permute(0, 1, 3, 2, 4, 5)
        return x.reshape(n_views, n, n, samples * samples, 3)

    return tv.Rays(group(fine.origins), group(fine.directions))


def mitsuba_camera(cam_to_world: Tensor, K: Tensor, resolution: int) -> dict:
    """The ``mitsuba_reference`` camera dict of one ring camera: same eye, target, up and field of view."""
    fov = math.degrees(2.0 * math.atan(0.5 * resolution / float(K[0, 0])))  # horizontal, the image is square
    return {
        "origin": cam_to_world[:3, 3].tolist(),
        "target": (0.0, 0.0, 0.0),
        "up": (0.0, 0.0, 1.0),
        "fov": fov,
        "width": resolution,
        "height": resolution,
    }


def load_mitsuba_reference():
    """The ``mitsuba_reference`` helper of the repository's tests (None where it or Mitsuba is missing)."""
    tests = Path(__file__).resolve().parent.parent / "tests"
    if str(tests) not in sys.path:
        sys.path.insert(0, str(tests))
    try:
        import mitsuba_reference
    except ImportError:
        return None
    return mitsuba_reference if mitsuba_reference.available() else None


def mitsuba_targets(
    reference, density: Tensor, K: Tensor, cam_to_world: Tensor, args: argparse.Namespace
) -> Tuple[Tensor, tv.Rays]:
    """Mitsuba's images `(V, H, W, 3)` of the true medium, and its sensor's rays `(V, H, W, S)` for torchvol.

    Single scattering is linear in the lights, so with two lights each is
    rendered on its own (Mitsuba's helper takes one) and the images add up.
    """
    density_np = density.double().cpu().numpy()
    images, origins, directions = [], [], []
    progress = ProgressBar(cam_to_world.shape[0], label="mitsuba")
    for view, pose in enumerate(cam_to_world):
        camera = mitsuba_camera(pose, K[view], args.resolution)
        image = sum(
            reference.render_single_scattering(
                density_np, BOUNDS, ALBEDO, light, PHASE_G, camera, args.spp,
                seed=SEED_BASE * (2 * args.seed + i) + view,
            )
            for i, light in enumerate(mitsuba_lights(args.point_light))
        )
        o, d = reference.camera_rays(camera, args.pixel_samples)  # (H, W, S, 3) each, float64
        images.append(torch.from_numpy(image))
        origins.append(torch.from_numpy(o))
        directions.append(torch.from_numpy(d))
        progress.update(view + 1)
    progress.close()
    rays = tv.Rays(torch.stack(origins).float(), torch.stack(directions).float())
    return torch.stack(images).float(), rays


def render_pixels(
    grid: tv.DenseGrid,
    rays: tv.Rays,
    lights: Sequence[tv.Light],
    phase: tv.PhaseFunction,
    step_size: float,
    spacing: Optional[float],
) -> Tensor:
    """Pixel values `(..., 3)` of ``grid`` along ``rays`` `(..., S)`: the mean radiance over a pixel's S rays.

    ``shadow="volume"``: each light's shadows come from a light transmittance
    volume marched once per call with lattice spacing ``spacing`` (None:
    torchvol's default) and shared by every camera sample — parallel for the
    directional light, perspective for the point light (it lies outside the
    box); a light the lattice cannot cover would get exact shadow rays, here at
    twice the camera step. Both are differentiable.
    """
    out = tv.render(
        grid, rays, step_size, lights=lights, phase=phase, shadow="volume", shadow_step=2.0 * step_size,
        light_volume_spacing=spacing,
    )
    return out.radiance.mean(dim=-2)


@torch.no_grad()
def render_images(grid, rays, lights, phase, step_size, spacing) -> Tensor:
    """Images `(V, H, W, 3)` of ``grid`` along ``rays`` `(V, H, W, S)`, without autograd.

    All views in one call: the light volume is marched once for all of them
    (``tv.render`` splits the samples into chunks that fit in memory).
    """
    return render_pixels(grid, rays, lights, phase, step_size, spacing)


# --------------------------------------------------------------------------- the fit


def fit(
    rays: tv.Rays,
    targets: Tensor,
    args: argparse.Namespace,
    raw: nn.Parameter,
    scene: dict,
) -> float:
    """Fit ``raw`` in place to the training pixels: rays `(N, S)`, normalised values `(N, 3)`; returns the last loss."""
    optimizer = torch.optim.Adam([raw], lr=args.lr)
    # Decay the learning rate tenfold over the run: large steps find the shapes fast,
    # small ones then settle the fine detail that the held-out PSNR measures.
    schedule = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda step: 0.1 ** (step / args.steps))
    n_pixels = targets.shape[0]
    batch = min(args.batch_rays, n_pixels)
    progress = ProgressBar(args.steps, label="fit")
    for step in range(1, args.steps + 1):
        # Random pixels, and one of each pixel's S rays at random: every ray is an unbiased
        # sample of its pixel, and a step sees S times more pixels than with all S at the same cost.
        index = torch.randint(n_pixels, (batch,), device=targets.device)
        sample = torch.randint(rays.shape[-1], (batch,), device=targets.device)
        batch_rays = rays[index, sample].reshape(batch, 1)
        # Rebuilt every step so the graph runs from raw; the values are softplus outputs, so skip validation.
        grid = tv.DenseGrid(F.softplus(raw), scene["bounds"], albedo=ALBEDO, validate=False)
        pred = render_pixels(grid, batch_rays, scene["lights"], scene["phase"], args.step_size, scene["spacing"])
        pred, target = pred * scene["scale"], targets[index]
        loss = F.mse_loss(pred, target) + args.tv_weight * total_variation_3d(grid.density)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        schedule.step()
        progress.update(step, loss=loss.item(), psnr=float(kornia.metrics.psnr(pred.detach(), target, 1.0)))
    progress.close()
    return loss.item()


# --------------------------------------------------------------------------- main


def parse_args(argv: Optional[Sequence[str]]) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.ArgumentDefaultsHelpFormatter
    )
    parser.add_argument("--steps", type=int, default=300, help="optimisation steps")
    parser.add_argument("--resolution", type=int, default=32, help="image height and width in pixels")
    parser.add_argument("--grid", type=int, default=32, help="cells per side of the fitted grid")
    parser.add_argument("--true-grid", type=int, default=32, help="cells per side of the ground-truth grid")
    parser.add_argument("--views", type=int, default=16, help="cameras on the ring (every 4th is held out)")
    parser.add_argument(
        "--renderer", choices=("auto", "mitsuba", "torchvol"), default="auto",
        help="who renders the targets: auto = Mitsuba 3 where it is installed, else torchvol",
    )
    parser.add_argument("--spp", type=int, default=512, help="Mitsuba samples per pixel (per light)")
    parser.add_argument(
        "--pixel-samples", type=int, default=2, help="torchvol renders each pixel as the mean of N x N rays in it"
    )
    parser.add_argument(
        "--point-light", action="store_true",
        help="add a point light (its shadows come from a second, perspective light volume)",
    )
    parser.add_argument("--batch-rays", type=int, default=4096, help="random training rays (one per pixel) per step")
    parser.add_argument("--lr", type=float, default=0.5, help="Adam learning rate on the raw grid")
    parser.add_argument(
        "--tv-weight", type=float, default=1e-4, help="weight of a 3D total-variation prior on density (0 for none)"
    )
    parser.add_argument("--step-size", type=float, default=2.0 / 64, help="render step of the fit, world units")
    parser.add_argument(
        "--target-step-size", type=float, default=2.0 / 128, help="render step of torchvol's targets, world units"
    )
    parser.add_argument("--seed", type=int, default=0, help="random seed")
    parser.add_argument("--out", type=Path, default=Path("outputs/fit_single_scattering"), help="output directory")
    parser.add_argument("--device", default="cpu", help="torch device, e.g. cpu or cuda")
    parser.add_argument(
        "--threads", type=int, default=1,
        help="torch CPU threads while the example runs (0: leave torch's setting); the fit is a long chain of "
        "small operations, and on a busy machine their threads mostly wait for each other",
    )
    args = parser.parse_args(argv)
    if args.views < 2:
        parser.error("--views must be at least 2: one to hold out and one to train on")
    for name in ("steps", "resolution", "grid", "true_grid", "spp", "pixel_samples", "batch_rays"):
        if getattr(args, name) < 1:
            parser.error(f"--{name.replace('_', '-')} must be >= 1")
    if args.threads < 0:
        parser.error("--threads must be >= 0")
    return args


def main(argv: Optional[Sequence[str]] = None) -> Dict[str, object]:
    """Run the example; returns the held-out and initial PSNR (dB), per-view PSNRs, timings, the fitted
    density `(G, G, G)` and the output paths."""
    return run_with_threads(run, parse_args(argv))


def run(args: argparse.Namespace) -> Dict[str, object]:
    """The example with parsed arguments (see :func:`main`)."""
    started = time.perf_counter()
    torch.manual_seed(args.seed)
    device = torch.device(args.device)
    bounds = torch.tensor(BOUNDS, device=device)
    lights = scene_lights(args.point_light, device)
    phase = tv.HenyeyGreenstein(PHASE_G)

    reference = None
    if args.renderer != "torchvol":
        reference = load_mitsuba_reference()
        if reference is None and args.renderer == "mitsuba":
            raise SystemExit("--renderer mitsuba: Mitsuba 3 is not installed (pip install mitsuba)")
    renderer = "mitsuba" if reference is not None else "torchvol"

    # Ground truth: the procedural medium, photographed from every camera of the ring.
    true_density = procedural_density(args.true_grid).to(device)
    true_grid = tv.DenseGrid(true_density, bounds, albedo=ALBEDO)
    K, cam_to_world = ring_cameras(args.views, args.resolution)
    target_started = time.perf_counter()
    if renderer == "mitsuba":
        images, rays = mitsuba_targets(reference, true_density, K, cam_to_world, args)
        images, rays = images.to(device), rays.to(device)
    else:
        rays = pixel_rays(K.to(device), cam_to_world.to(device), args.resolution, args.pixel_samples)
        # A fine step and a fine light volume: the targets are far more accurate than the fit's renders
        # (over 70 dB from renders with all three twice as fine; the fit's own settings are about 60 dB).
        images = render_images(true_grid, rays, lights, phase, args.target_step_size, 2.0 * args.target_step_size)
    target_seconds = time.perf_counter() - target_started
    spp_text = f", {args.spp} spp" if renderer == "mitsuba" else ""
    print(f"targets rendered by {renderer}{spp_text} in {target_seconds:.1f} s")

    # Everything is compared and shown divided by the targets' peak (a high quantile, robust to noise spikes).
    peak = float(torch.quantile(images.flatten()[:: max(1, images.numel() // 100_000)], 0.999))
    scale = 1.0 / max(peak, 1e-12)
    images = images * scale

    heldout = torch.arange(args.views, device=device) % HOLDOUT_EVERY == 0
    train_rays, train_pixels = rays[~heldout].reshape(-1, rays.shape[-1]), images[~heldout].reshape(-1, 3)
    test_rays, test_images = rays[heldout], images[heldout]

    # The fit's light volume is as fine as its grid: finer detail the grid cannot hold anyway.
    spacing = min(hi - lo for lo, hi in zip(*BOUNDS)) / args.grid
    scene = {"bounds": bounds, "lights": lights, "phase": phase, "spacing": spacing, "scale": scale}

    raw = initial_raw_density(args.grid, device)
    initial_grid = tv.DenseGrid(F.softplus(raw.detach()), bounds, albedo=ALBEDO)
    initial = render_images(initial_grid, test_rays, lights, phase, args.step_size, spacing) * scale
    initial_psnr = float(np.mean(psnr_per_view(initial, test_images)))
    print(
        f"{args.views} views at {args.resolution}x{args.resolution}, {args.pixel_samples ** 2} rays per pixel "
        f"({int(heldout.sum())} views held out); fitting a {args.grid}^3 grid to a {args.true_grid}^3 one "
        f"for {args.steps} steps"
    )

    fit_started = time.perf_counter()
    final_loss = fit(train_rays, train_pixels, args, raw, scene)
    fit_seconds = time.perf_counter() - fit_started

    fitted_grid = tv.DenseGrid(F.softplus(raw.detach()), bounds, albedo=ALBEDO)
    fitted = render_images(fitted_grid, test_rays, lights, phase, args.step_size, spacing) * scale
    per_view = psnr_per_view(fitted, test_images)
    heldout_psnr = float(np.mean(per_view))

    # The orbit is turned half a frame against the ring, so no frame is a training view; one ray per pixel.
    K_turn, pose_turn = ring_cameras(TURNTABLE_FRAMES, args.resolution, phase=0.5)
    turn_rays = pixel_rays(K_turn.to(device), pose_turn.to(device), args.resolution, 1)
    paths = save_outputs(
        args.out,
        test_images,
        fitted,
        render_images(true_grid, turn_rays, lights, phase, args.step_size, spacing) * scale,
        render_images(fitted_grid, turn_rays, lights, phase, args.step_size, spacing) * scale,
        gamma=1.0 / 2.2,  # display gamma, so faint scattered light shows
    )

    seconds = time.perf_counter() - started
    per_view_text = ", ".join(f"{p:.2f}" for p in per_view)
    print(f"held-out PSNR {heldout_psnr:.2f} dB (initial grid {initial_psnr:.2f} dB); per view: {per_view_text}")
    print(f"wrote {', '.join(paths.values())}")
    print(f"wall time {seconds:.1f} s (targets {target_seconds:.1f} s, fit {fit_seconds:.1f} s)")
    return {
        "heldout_psnr": heldout_psnr,
        "initial_psnr": initial_psnr,
        "heldout_psnr_per_view": per_view,
        "final_loss": final_loss,
        "renderer": renderer,
        "spp": args.spp if renderer == "mitsuba" else None,
        "target_seconds": target_seconds,
        "fit_seconds": fit_seconds,
        "seconds": seconds,
        "fitted_density": fitted_grid.density,
        "outputs": paths,
    }


if __name__ == "__main__":
    main()
