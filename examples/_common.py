"""Pieces both examples use: the camera ring, the initial grid, the thread setting, a progress bar, a 3-D
TV prior, per-view PSNR, and writing images / GIFs."""
import math
import sys
import time
from pathlib import Path
from typing import Callable, Dict, List

import imageio.v2 as imageio
import kornia
import numpy as np
import torch
from torch import Tensor, nn

from torchvol.fit.demo import ring_cameras  # noqa: F401  (the examples' camera ring)
from torchvol.fit.fitting import total_variation_3d  # noqa: F401  (a 3-D TV prior)

#: Frames in the turntable GIFs.
TURNTABLE_FRAMES = 24
#: Density the fitted grids start from: thin, so the first images are faint.
INIT_DENSITY = 0.05


def initial_raw_density(size: int, device) -> nn.Parameter:
    """A `(size, size, size)` raw grid whose softplus is ``INIT_DENSITY`` everywhere."""
    return nn.Parameter(torch.full((size,) * 3, math.log(math.expm1(INIT_DENSITY)), device=device))


def run_with_threads(run: Callable, args):
    """``run(args)`` with ``torch.set_num_threads(args.threads)`` (0: torch's setting), restored after:
    the thread count is process-wide, and a caller (a test) imports ``main``."""
    threads = torch.get_num_threads()
    if args.threads:
        torch.set_num_threads(args.threads)
    try:
        return run(args)
    finally:
        torch.set_num_threads(threads)


class ProgressBar:
    """One self-overwriting line on stderr: a bar, step/total, metrics and iterations per second."""

    def __init__(self, total: int, width: int = 24, min_interval: float = 0.1, label: str = ""):
        self.total, self.width, self.min_interval = total, width, min_interval
        self.label = f"{label} " if label else ""
        self.start = self.last = time.perf_counter()

    def update(self, step: int, **metrics: float) -> None:
        now = time.perf_counter()
        if step < self.total and now - self.last < self.min_interval:  # redrawing is not free: throttle it
            return
        self.last = now
        filled = int(self.width * step / self.total)
        bar = "#" * filled + "-" * (self.width - filled)
        fields = "".join(f"  {name} {value:.4g}" for name, value in metrics.items())
        rate = step / max(now - self.start, 1e-9)
        sys.stderr.write(f"\r{self.label}[{bar}] {step}/{self.total}{fields}  {rate:.2f} it/s ")
        sys.stderr.flush()

    def close(self) -> None:
        sys.stderr.write("\n")
        sys.stderr.flush()


def psnr_per_view(images: Tensor, targets: Tensor) -> List[float]:
    """PSNR (dB) of each view of `(V, H, W, C)` with peak 1, one call per view: kornia pools one MSE over a batch."""
    return [float(kornia.metrics.psnr(image, target, max_val=1.0)) for image, target in zip(images, targets)]


def to_uint8(images: Tensor, scale: int, gamma: float = 1.0) -> np.ndarray:
    """Images `(..., H, W, 3)` in [0, 1] to uint8 (``gamma`` < 1 shows faint light), each pixel repeated
    ``scale`` times along both axes."""
    images = images.repeat_interleave(scale, dim=-3).repeat_interleave(scale, dim=-2)
    return (images.clamp(0.0, 1.0).pow(gamma) * 255.0 + 0.5).to(torch.uint8).cpu().numpy()


def save_outputs(
    out: Path, targets: Tensor, fitted: Tensor, turntable_true: Tensor, turntable_fit: Tensor, gamma: float = 1.0
) -> Dict[str, str]:
    """Write the held-out strip (targets above, fits below) and the turntable GIFs; returns their paths by name."""
    out.mkdir(parents=True, exist_ok=True)
    scale = max(1, 192 // targets.shape[-2])  # nearest-upscale small renders so they are comfortable to look at
    paths = {
        "heldout": out / "heldout.png",
        "turntable": out / "turntable.gif",
        "turntable_compare": out / "turntable_compare.gif",
    }
    # (V, H, W, 3) per row -> one (2H, V*W, 3) image: targets above, fits below.
    strip = torch.cat([torch.cat(list(targets), dim=1), torch.cat(list(fitted), dim=1)], dim=0)
    imageio.imwrite(paths["heldout"], to_uint8(strip, scale, gamma))
    duration = 1000.0 / 12.0  # ms per frame: 12 frames per second
    imageio.mimsave(paths["turntable"], list(to_uint8(turntable_fit, scale, gamma)), duration=duration, loop=0)
    compare = torch.cat([turntable_true, turntable_fit], dim=-2)  # side by side along the width
    imageio.mimsave(paths["turntable_compare"], list(to_uint8(compare, scale, gamma)), duration=duration, loop=0)
    return {name: str(path) for name, path in paths.items()}
