"""Light-space coordinates of points (``cpp_ext/light_space.cpp``): ``light_coordinates``, where a
camera sample looks up a light volume (:class:`torchvol.march.scattering.LightSpaceVolume`)."""
from typing import Optional

import torch
from torch import Tensor

from ._ext import has_extension
from ._dispatch import use_cpp


def light_coordinates_torch(points: Tensor, frame: Tensor, origin: Optional[Tensor] = None) -> Tensor:
    """Pure-torch twin of ``torch.ops.torchvol.light_coordinates`` (see :func:`light_coordinates`);
    differentiable."""
    if origin is None:
        return torch.stack([points @ frame[a] for a in range(3)], dim=-1)
    offset = points - origin
    u, v, w = (offset @ frame[a] for a in range(3))
    w = w.clamp_min(torch.finfo(points.dtype).tiny)  # > 0 in the box (the cone); guards rounding
    return torch.stack([u / w, v / w, torch.linalg.vector_norm(offset, dim=-1)], dim=-1)


if has_extension():

    @torch.library.register_fake("torchvol::light_coordinates")
    def _light_coordinates_fake(points, frame, origin):
        return points.new_empty(points.shape)


def light_coordinates(points: Tensor, frame: Tensor, origin: Optional[Tensor] = None) -> Tensor:
    """Lattice coordinates `(P, 3)` of points `(P, 3)` in a light's frame `(3, 3)` (rows u, v, w):
    ``(p·u, p·v, p·w)`` for a directional light (``origin`` None), ``(q·u / q·w, q·v / q·w, |q|)``
    with ``q = p - origin`` for a point light at ``origin`` `(3,)` (q·w floored at the dtype's
    smallest normal). The C++ op (one pass) on CPU where no gradient is asked of ``points``, the
    torch twin otherwise."""
    tensors = [points, frame] + ([] if origin is None else [origin])
    if use_cpp(*tensors) and len({t.dtype for t in tensors}) == 1 and not (
            torch.is_grad_enabled() and any(t.requires_grad for t in tensors)):
        return torch.ops.torchvol.light_coordinates(points, frame, origin)
    return light_coordinates_torch(points, frame, origin)
