"""Clipping rays to the box (``cpp_ext/ray_box.cpp``): ``ray_box_intersect`` and its twin,
and ``ray_end_points``, where the clipped rays enter and leave the box."""
from typing import Tuple

import torch
from torch import Tensor

from ._ext import has_extension
from ._dispatch import use_cpp


def ray_box_intersect_torch(origins: Tensor, directions: Tensor, bounds: Tensor) -> Tuple[Tensor, Tensor]:
    """Pure-torch slab test of rays against an axis-aligned box.

    Args:
        origins: ray origins, `(N, 3)`.
        directions: ray directions, `(N, 3)` (need not be unit length; t is in their units).
        bounds: `(2, 3)`, rows `[xmin, ymin, zmin]` and `[xmax, ymax, zmax]`.

    Returns:
        `(t_near, t_far)`, each `(N,)`: the ray is inside the box for t in
        `[t_near, t_far]`; `t_near >= 0` (rays starting inside begin at 0); both
        are 0 for rays that miss. Differentiable with respect to origins and directions:
        each is (plane − o_a) / ω_a of the face the ray crosses (0 for a start inside or a miss).
    """
    lo, hi = bounds[0], bounds[1]
    parallel = directions.detach() == 0
    # Parallel axes divide by 1 (their slab is decided below): no inf, so no NaN in the backward.
    inv = 1.0 / torch.where(parallel, torch.ones_like(directions), directions)
    ta, tb = (lo - origins) * inv, (hi - origins) * inv
    t0, t1 = torch.minimum(ta, tb), torch.maximum(ta, tb)
    # Parallel to a slab: inside it for every t, or never (avoids 0 * inf = NaN).
    inside = (origins >= lo) & (origins <= hi)
    inf = torch.full_like(t0, float("inf"))
    t0 = torch.where(parallel, torch.where(inside, -inf, inf), t0)
    t1 = torch.where(parallel, torch.where(inside, inf, -inf), t1)
    t_near = t0.amax(dim=-1).clamp_min(0)
    t_far = t1.amin(dim=-1)
    hit = t_far > t_near
    zero = torch.zeros_like(t_near)
    return torch.where(hit, t_near, zero), torch.where(hit, t_far, zero)


if has_extension():

    @torch.library.register_fake("torchvol::ray_box_intersect")
    def _ray_box_intersect_fake(origins, directions, bounds):
        torch._check(origins.dim() == 2 and origins.shape[1] == 3)
        n_rays = origins.shape[0]
        return origins.new_empty(n_rays), origins.new_empty(n_rays)


def ray_box_intersect(origins: Tensor, directions: Tensor, bounds: Tensor) -> Tuple[Tensor, Tensor]:
    """Clip rays to an axis-aligned box: the C++ op on CPU, its torch twin elsewhere.

    Same arguments and results as :func:`ray_box_intersect_torch`. The result
    carries no gradient (it only places samples).

    Example:
        >>> o = torch.tensor([[-2.0, 0.0, 0.0]]); d = torch.tensor([[1.0, 0.0, 0.0]])
        >>> b = torch.tensor([[-1.0, -1, -1], [1, 1, 1]])
        >>> ray_box_intersect(o, d, b)
        (tensor([1.]), tensor([3.]))
    """
    origins, directions, bounds = origins.detach(), directions.detach(), bounds.detach()
    if use_cpp(origins, dtypes=None):
        return torch.ops.torchvol.ray_box_intersect(origins, directions, bounds)
    return ray_box_intersect_torch(origins, directions, bounds)


def ray_end_points(origins: Tensor, directions: Tensor, t_near: Tensor, path_length: Tensor, bounds: Tensor) -> Tensor:
    """`(R, 6)` each ray's entry point ``origins + t_near * directions`` and exit point
    (``path_length`` further), in box units (0 at ``bounds[0]``, 1 at ``bounds[1]``)."""
    lo, size = bounds[0].repeat(2), (bounds[1] - bounds[0]).repeat(2)
    entry = origins + t_near[:, None] * directions
    return (torch.cat([entry, entry + path_length[:, None] * directions], dim=1) - lo) / size
