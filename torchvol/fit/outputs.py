"""What a fit leaves in its folder, beside the grid: images, a turntable, curves, metrics.

Every file is written atomically (:func:`torchvol.core.io.atomic_open`). Images are the
renderer's linear values, divided by the peak when it exceeds 1, written as 8-bit
(no display curve: a ``"srgb"`` dataset is shown as it was fitted, linear).
"""
import json
import math
import os
from typing import Dict, List, Optional, Tuple

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from ..core.io import atomic_open
from ..core.cameras import look_at

__all__ = ["to_uint8", "write_image", "write_gif", "write_heldout", "write_metrics", "write_curves",
           "turntable_cameras"]

#: Frames of a turntable GIF, and its frame rate.
TURNTABLE_FRAMES = 24
TURNTABLE_FPS = 12
#: heldout.png shows at most this many views.
HELDOUT_MAX_VIEWS = 8


def to_uint8(images: Tensor, peak: Optional[float] = None, min_size: int = 192) -> np.ndarray:
    """Linear images `(..., H, W, C)` to uint8 `(..., H', W', 3)` (C other than 3: the channels'
    mean as grey), values divided by
    ``peak`` (default: max(1, the images' max)) and clipped; images smaller than ``min_size``
    pixels are repeated (nearest) to about that size, so they are comfortable to look at."""
    images = images.detach().float().cpu()
    peak = peak if peak is not None else max(1.0, float(images.max()) if images.numel() else 1.0)
    scale = max(1, min_size // max(1, images.shape[-3]))
    images = images.repeat_interleave(scale, dim=-3).repeat_interleave(scale, dim=-2)
    if images.shape[-1] != 3:  # one channel, or a count no image format shows: their mean, as grey
        images = images.mean(dim=-1, keepdim=True).expand(*images.shape[:-1], 3)
    return (images.div(peak).clamp(0.0, 1.0) * 255.0 + 0.5).to(torch.uint8).numpy()


def write_image(path: "os.PathLike", image: np.ndarray) -> None:
    """A PNG of a uint8 `(H, W, 3)` (or 16-bit) array, atomically."""
    import imageio.v2 as imageio

    with atomic_open(path) as file:
        imageio.imwrite(file, image, format="png")


def write_gif(path: "os.PathLike", frames: np.ndarray, fps: int = TURNTABLE_FPS) -> None:
    """A looping GIF of uint8 frames `(F, H, W, 3)`, atomically."""
    import imageio.v2 as imageio

    with atomic_open(path) as file:
        imageio.mimsave(file, list(frames), format="gif", duration=1000.0 / fps, loop=0)


def write_heldout(path: "os.PathLike", truth: Tensor, fitted: Tensor) -> None:
    """One PNG: the held-out images `(V, H, W, C)` in a row (the first ``HELDOUT_MAX_VIEWS``), the
    fit's below them (one peak for both)."""
    truth, fitted = truth[:HELDOUT_MAX_VIEWS], fitted[:HELDOUT_MAX_VIEWS]
    peak = max(1.0, float(truth.max()))
    strip = torch.cat([torch.cat(list(truth), dim=1), torch.cat(list(fitted), dim=1)], dim=0)
    write_image(path, to_uint8(strip, peak, min_size=2 * 192))  # each row about 192 pixels high


def write_metrics(path: "os.PathLike", metrics: Dict[str, object]) -> None:
    """``metrics`` as indented JSON (non-finite numbers as null), atomically."""
    def clean(value):
        if isinstance(value, float) and not math.isfinite(value):
            return None
        if isinstance(value, dict):
            return {key: clean(item) for key, item in value.items()}
        if isinstance(value, (list, tuple)):
            return [clean(item) for item in value]
        return value

    with atomic_open(path, "w") as file:
        json.dump(clean(metrics), file, indent=1)
        file.write("\n")


def write_curves(path: "os.PathLike", history: List[Dict[str, float]], evaluations: List[Dict[str, object]]) -> None:
    """``curves.png``: training loss and held-out PSNR against fitting time (matplotlib, Agg)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure  # not pyplot: a caller's backend stays as it is

    figure = Figure(figsize=(9, 3.4))
    FigureCanvasAgg(figure)
    loss_axis, psnr_axis = figure.subplots(1, 2)
    if history:
        loss_axis.semilogy([h["seconds"] for h in history], [max(h["loss"], 1e-12) for h in history])
    loss_axis.set(xlabel="fitting time (s)", ylabel="training MSE", title="loss")
    scored = [e for e in evaluations if e.get("psnr") is not None and math.isfinite(e["psnr"])]
    if scored:
        psnr_axis.plot([e["seconds"] for e in scored], [e["psnr"] for e in scored], "o-")
    psnr_axis.set(xlabel="fitting time (s)", ylabel="PSNR (dB)", title="held-out PSNR")
    for axis in (loss_axis, psnr_axis):
        axis.grid(True, alpha=0.3)
    figure.tight_layout()
    with atomic_open(path) as file:
        figure.savefig(file, format="png", dpi=100)


def turntable_cameras(
    bounds: Tensor, cam_to_world: Optional[Tensor], K: Optional[Tensor], size: Optional[Tuple[int, int]],
    frames: int = TURNTABLE_FRAMES,
) -> Tuple[Tensor, Tensor, int, int]:
    """Cameras on a ring about the box's centre: ``(K (F, 3, 3), cam_to_world (F, 4, 4), H, W)``.

    With training cameras (OpenCV `(V, 4, 4)`, their K `(V, 3, 3)` and image size), the ring
    keeps their mean "up" (−y of the cameras), their median distance and elevation and the
    first view's intrinsics, and starts half a step past the first camera. Without (rays
    only), it circles the box at 2.5 times its half-diagonal, z up, 128² pixels framing it.
    """
    bounds = bounds.detach().cpu().double()
    centre = 0.5 * (bounds[0] + bounds[1])
    if cam_to_world is not None:
        poses = cam_to_world.detach().cpu().double()
        up = F.normalize(-poses[:, :3, 1].mean(dim=0), dim=0)
        offsets = poses[:, :3, 3] - centre
        heights = offsets @ up
        flat = offsets - heights[:, None] * up
        radius, height = float(flat.norm(dim=1).median()), float(heights.median())
        first = F.normalize(flat[0], dim=0) if float(flat[0].norm()) > 0 else _perpendicular(up)
        intrinsics = K[0].detach().cpu().double()
        h, w = size
    else:
        up = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)
        half_diagonal = float((bounds[1] - bounds[0]).norm()) / 2
        radius, height, h = 2.5 * half_diagonal, 0.5 * half_diagonal, 128
        w = h
        first = torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64)
        focal = 0.5 * h / math.tan(math.asin(min(half_diagonal / math.hypot(radius, height), 1.0)))
        intrinsics = torch.tensor([[focal, 0, 0.5 * w], [0, focal, 0.5 * h], [0, 0, 1]], dtype=torch.float64)
    second = torch.linalg.cross(up, first)
    poses = []
    for frame in range(frames):
        angle = 2.0 * math.pi * (frame + 0.5) / frames
        eye = centre + height * up + radius * (math.cos(angle) * first + math.sin(angle) * second)
        poses.append(look_at(eye, centre, up, dtype=torch.float64))
    return intrinsics.float().expand(frames, 3, 3), torch.stack(poses).float(), int(h), int(w)


def _perpendicular(axis: Tensor) -> Tensor:
    trial = torch.tensor([1.0, 0.0, 0.0], dtype=axis.dtype)
    if abs(float(axis @ trial)) > 0.9:
        trial = torch.tensor([0.0, 1.0, 0.0], dtype=axis.dtype)
    return F.normalize(torch.linalg.cross(axis, trial), dim=0)
