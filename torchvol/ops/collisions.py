"""Tentative collisions for delta / ratio / residual ratio tracking (``cpp_ext/collisions.cpp``):
``sample_collisions``, a DDA walk over the majorant's coarse grid with exponential free flights."""
from typing import NamedTuple

import torch
from torch import Tensor

from ._ext import has_extension
from ._dispatch import use_cpp


class Collisions(NamedTuple):
    """Packed tentative collisions along rays (see :func:`sample_collisions`).

    Attributes:
        ray_index: `(M,)` int64, sorted, the collisions of ray r in order along it.
        t: `(M,)` distance along the ray.
        rate: `(M,)` the majorant (rate) of the cell where it happened.
        control: `(M,)` the control density of that cell.
        offsets: `(R + 1,)` per-ray starts.
        control_optical_depth: `(R,)` ∫ control along the ray through the box.
    """

    ray_index: Tensor
    t: Tensor
    rate: Tensor
    control: Tensor
    offsets: Tensor
    control_optical_depth: Tensor


def sample_collisions_torch(
    origins: Tensor,
    directions: Tensor,
    t_near: Tensor,
    t_far: Tensor,
    rate: Tensor,
    control: Tensor,
    grid_lo: Tensor,
    cell: Tensor,
    seed: int,
) -> Collisions:
    """Pure-torch twin of ``torch.ops.torchvol.sample_collisions``: the same walk, the same random numbers.

    All rays advance in lockstep, one event (a collision or a cell crossing) per
    iteration, with the Amanatides–Woo DDA over the coarse grid. The distance to
    the next collision is an Exp(1) optical distance consumed at rate
    ``rate[cell]`` across cells, one random number per collision.

    Args:
        origins, directions: `(R, 3)`; t_near, t_far: `(R,)` the ray's span in the box.
        rate: majorant per coarse cell `(Dc, Hc, Wc)`, >= 0.
        control: control density per coarse cell, same shape (zeros for plain ratio tracking).
        grid_lo: `(3,)` coarse grid corner; cell: `(3,)` coarse cell size (x, y, z).
        seed: 32-bit seed.
    """
    from .random import ray_key, uniform53

    dtype, device = origins.dtype, origins.device
    n_rays = origins.shape[0]
    dims = torch.tensor(rate.shape[::-1], device=device)  # (W, H, D)
    length = t_far - t_near
    entry = origins + t_near[:, None] * directions
    idx = torch.floor((entry - grid_lo) / cell)
    idx = torch.minimum(torch.maximum(idx, torch.zeros_like(idx)), (dims - 1).to(dtype)).long()
    positive, negative = directions > 0, directions < 0
    inf = torch.full_like(entry, float("inf"))
    boundary = grid_lo + (idx + positive.long()).to(dtype) * cell
    s_next = torch.where(positive | negative, (boundary - entry) / directions, inf)
    s_delta = torch.where(positive, cell / directions, torch.where(negative, -cell / directions, inf))
    step = positive.long() - negative.long()
    key = ray_key(seed, torch.arange(n_rays, device=device))
    draw = torch.zeros(n_rays, dtype=torch.int64, device=device)
    budget = torch.full((n_rays,), -1.0, dtype=torch.float64, device=device)  # Exp(1) optical distance left
    s = torch.zeros_like(length)
    x = torch.zeros_like(length)  # position of the flight within the current cell
    control_depth = torch.zeros(n_rays, dtype=torch.float64, device=device)
    active = length > 0
    records, iteration = [], 0
    rate_flat, control_flat = rate.reshape(-1), control.reshape(-1)
    rows = torch.arange(n_rays, device=device)
    while bool(active.any()):
        axis = torch.argmin(s_next, dim=1)  # first minimum, like the C++ comparisons
        s_exit = torch.minimum(s_next[rows, axis], length)
        flat = (idx[:, 2] * dims[1] + idx[:, 1]) * dims[0] + idx[:, 0]
        mu, sigma_c = rate_flat[flat], control_flat[flat]
        flying = active & (mu > 0)
        fresh = flying & (budget < 0)
        budget = torch.where(fresh, -torch.log1p(-uniform53(key, draw)), budget)
        draw = draw + fresh.long()
        need = mu.double() * (s_exit - x).double()
        collide = flying & (budget < need)
        x = torch.where(collide, x + (budget / mu.double()).to(dtype), x)
        if bool(collide.any()):
            r = rows[collide]
            records.append((r, t_near[r] + x[r], mu[r], sigma_c[r], torch.full_like(r, iteration)))
        leave = active & ~collide  # the flight passed the cell exit (or no flights here)
        budget = torch.where(collide, -1.0, torch.where(leave & flying, budget - need, budget))
        control_depth = control_depth + torch.where(leave & (s_exit > s), sigma_c.double() * (s_exit - s).double(), 0.0)
        # Leave the cell: advance along the crossing axis.
        s = torch.where(leave, s_exit, s)
        x = torch.where(leave, s_exit, x)
        onehot = torch.nn.functional.one_hot(axis, 3).bool() & leave[:, None]
        idx = idx + onehot.long() * step
        s_next = torch.where(onehot, s_next + s_delta, s_next)
        outside = ((idx < 0) | (idx >= dims)).any(dim=1)
        active = active & ~(leave & ((s >= length) | outside))
        idx = torch.minimum(torch.maximum(idx, torch.zeros_like(idx)), dims - 1)
        iteration += 1
    counts = torch.zeros(n_rays, dtype=torch.int64, device=device)
    if records:
        ray_index, t, mu, sigma_c, order = (torch.cat(parts) for parts in zip(*records))
        sort = torch.argsort(ray_index * (iteration + 1) + order)
        ray_index, t, mu, sigma_c = ray_index[sort], t[sort], mu[sort], sigma_c[sort]
        counts = torch.bincount(ray_index, minlength=n_rays)
    else:
        ray_index = torch.zeros(0, dtype=torch.int64, device=device)
        t = mu = sigma_c = torch.zeros(0, dtype=dtype, device=device)
    offsets = torch.cat([counts.new_zeros(1), torch.cumsum(counts, dim=0)])
    return Collisions(ray_index, t, mu, sigma_c, offsets, control_depth.to(dtype))


if has_extension():

    @torch.library.register_fake("torchvol::sample_collisions")
    def _sample_collisions_fake(origins, directions, t_near, t_far, rate, control, grid_lo, cell, seed):
        n = torch.library.get_ctx().new_dynamic_size()
        n_rays = origins.shape[0]
        return (
            origins.new_empty(n, dtype=torch.int64),
            origins.new_empty(n),
            origins.new_empty(n),
            origins.new_empty(n),
            origins.new_empty(n_rays + 1, dtype=torch.int64),
            origins.new_empty(n_rays),
        )


def sample_collisions(
    origins: Tensor,
    directions: Tensor,
    t_near: Tensor,
    t_far: Tensor,
    rate: Tensor,
    control: Tensor,
    grid_lo: Tensor,
    cell: Tensor,
    seed: int,
) -> Collisions:
    """Tentative collisions along rays: the C++ op on CPU, its torch twin elsewhere (no gradients)."""
    args = [a.detach() for a in (origins, directions, t_near, t_far, rate, control, grid_lo, cell)]
    if use_cpp(origins, dtypes=None):
        return Collisions(*torch.ops.torchvol.sample_collisions(*args, int(seed) & 0xFFFFFFFF))
    return sample_collisions_torch(*args, int(seed) & 0xFFFFFFFF)
