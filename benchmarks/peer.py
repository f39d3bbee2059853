"""A frozen pure-torch peer renderer: the baseline torchvol's speed goals are measured against.

This is volume rendering written the way a PyTorch3D / NeRF-style user writes it
in plain torch, with no torchvol code: a slab clip of each ray to the box, a
batched ``(N, S)`` layout of uniform steps from each ray's entry (``S = ceil(max
path / step)`` for every ray of the batch, the padding masked by zero-length
intervals), ``torch.nn.functional.grid_sample`` for the trilinear lookups,
log-space transmittance (an exclusive cumsum of σδ, then exp), and, for single
scattering, one marched shadow ray per camera sample in an ``(M, S')`` layout of
its own. Where memory runs out, the caller loops over chunks of rays
(:func:`in_chunks`), as such a user would.

It solves the same discretisation as ``torchvol.render`` with
``quadrature="midpoint", skip_empty=False, stop_transmittance=0`` (and
``shadow="exact"`` with lights): intervals of length ``step`` from the box entry,
the last one ending at the exit, σ and the source held at the interval midpoint,
each interval integrated exactly (docs/physics.md (8)-(11)). So both agree to
float rounding at the same step (``tests/test_peer.py``), and a ratio of their
times is a ratio of implementations, not of accuracies.

FROZEN: do not optimise; it is the baseline. It stands still so that speed-ups
measured against it (``benchmarks/bench_peer.py``) mean the same thing from one
version of torchvol to the next. Fix it only where it computes a wrong answer,
and say so in the results.

Known differences from torchvol that a user's code has and this keeps:

* ``(1 - exp(-σδ)) / σ`` is ``torch.where(σ > 0, -expm1(-σδ) / σ_safe, δ)``:
  finite values and gradients (no NaN in the backward), but at σ exactly 0 the
  ``δ`` branch has no derivative in σ, so ∂L/∂σ misses the ``-δ²/2 · T · L_e``
  term there (torchvol's series gives it). It matters only where σ = 0 and L_e ≠ 0.
* Transmittance accumulates in the working dtype (a float32 cumsum in float32;
  torchvol scans in float64): differences of ~1e-6 in float32.
"""
import math

import torch
import torch.nn.functional as F

__all__ = ["peer_render", "peer_single_scattering", "in_chunks", "clip_to_box", "lookup"]


def clip_to_box(origins, directions, bounds):
    """Slab test: (t_near, t_far) `(N,)`, with t_near = max(0, entry); t_far <= t_near for misses."""
    lo, hi = bounds[0], bounds[1]
    # Axis-parallel rays: a tiny component instead of 0, so no 0 * inf.
    safe = torch.where(directions == 0, torch.full_like(directions, 1e-12), directions)
    inv = 1.0 / safe
    t0 = (lo - origins) * inv
    t1 = (hi - origins) * inv
    t_near = torch.minimum(t0, t1).amax(dim=-1).clamp_min(0.0)
    t_far = torch.maximum(t0, t1).amin(dim=-1)
    return t_near, t_far


def lookup(volume, points, bounds):
    """Trilinear lookup of `(C, D, H, W)` at world points `(..., 3)` -> `(C, ...)`.

    ``volume[c, k, j, i]`` is the value at the centre of cell (i, j, k) of ``bounds``
    (x along W): with ``align_corners=False`` grid_sample's -1 / +1 are the outer cell
    faces, i.e. the box faces, and ``padding_mode="border"`` clamps past the outer centres.
    """
    lo, hi = bounds[0], bounds[1]
    coords = 2.0 * (points - lo) / (hi - lo) - 1.0  # (x, y, z) in [-1, 1]: grid_sample's (W, H, D) order
    grid = coords.reshape(1, -1, 1, 1, 3)
    out = F.grid_sample(volume[None], grid, mode="bilinear", padding_mode="border", align_corners=False)
    return out.reshape(volume.shape[0], *points.shape[:-1])


def _march(origins, directions, bounds, step, t_max=None):
    """Uniform steps from each ray's entry: (midpoints (N, S, 3), deltas (N, S), mask (N, S))."""
    t_near, t_far = clip_to_box(origins, directions, bounds)
    if t_max is not None:
        t_far = torch.minimum(t_far, t_max)
    length = (t_far - t_near).clamp_min(0.0)
    max_len = float(length.max()) if length.numel() else 0.0
    n = max(1, math.ceil(max_len / step))
    start = torch.arange(n, dtype=origins.dtype, device=origins.device) * step  # (S,)
    delta = (length[:, None] - start[None, :]).clamp(0.0, step)  # (N, S); the last ends at the exit, 0 = padding
    t_mid = t_near[:, None] + start[None, :] + 0.5 * delta
    points = origins[:, None, :] + t_mid[..., None] * directions[:, None, :]
    return points, delta, delta > 0


def _composite(sigma, delta, source, emission_mode="source"):
    """Per-interval exact integration: (emitted (N, C), transmittance (N,)); source `(C, N, S)` or None."""
    tau = sigma * delta
    tau_cum = torch.cumsum(tau, dim=1)
    tau_before = torch.cat([torch.zeros_like(tau_cum[:, :1]), tau_cum[:, :-1]], dim=1)  # exclusive cumsum
    T = torch.exp(-tau_before)
    alpha = -torch.expm1(-tau)
    transmittance = torch.exp(-tau_cum[:, -1])
    if source is None:
        return None, transmittance
    if emission_mode == "color":
        emitted = (T * alpha)[None] * source
    else:
        positive = sigma > 0
        sigma_safe = torch.where(positive, sigma, torch.ones_like(sigma))
        per_sigma = torch.where(positive, alpha / sigma_safe, delta)  # ∫ exp(-σ s) ds over the interval
        emitted = (T * per_sigma)[None] * source
    return emitted.sum(dim=2).transpose(0, 1), transmittance


def peer_render(density, emission, bounds, origins, directions, step, background=None, emission_mode="source"):
    """Absorption-emission along rays through a cell-centred grid.

    Args:
        density: σ_t `(D, H, W)`.
        emission: `(C, D, H, W)` or None; ``emission_mode="source"``: L_e per unit length,
            ``"color"``: the source is σ_t c (NeRF).
        bounds: `(2, 3)` box, rows min and max.
        origins, directions: `(N, 3)`, unit directions.
        step: interval length.
        background: `(C,)` or None.

    Returns:
        (radiance `(N, C)`, transmittance `(N,)`).
    """
    points, delta, _ = _march(origins, directions, bounds, step)
    sigma = lookup(density[None], points, bounds)[0]  # (N, S)
    source = None if emission is None else lookup(emission, points, bounds)  # (C, N, S)
    emitted, transmittance = _composite(sigma, delta, source, emission_mode)
    if emitted is None:
        channels = 1 if background is None else background.shape[-1]
        emitted = origins.new_zeros(origins.shape[0], channels)
    radiance = emitted if background is None else emitted + transmittance[:, None] * background
    return radiance, transmittance


def _henyey_greenstein(cos_theta, g):
    denom = 1.0 + g * g - 2.0 * g * cos_theta
    return (1.0 - g * g) / (4.0 * math.pi * denom * torch.sqrt(denom))


def peer_single_scattering(density, albedo, bounds, origins, directions, step, light, phase_g):
    """Single scattering of one light, one marched shadow ray per camera sample; black background.

    Args:
        density: σ_t `(D, H, W)`; albedo: a number (σ_s = albedo σ_t).
        bounds, origins, directions, step: as :func:`peer_render`.
        light: ``{"type": "directional", "direction": (3,), "irradiance": number or (C,)}``
            (``direction`` is where the light travels) or
            ``{"type": "point", "position": (3,), "intensity": number or (C,)}`` (E = I / r²).
        phase_g: Henyey-Greenstein g; cos θ = dot(light travel direction, direction to the camera).

    Returns:
        (radiance `(N, C)`, transmittance `(N,)`).
    """
    dtype, device = origins.dtype, origins.device
    as_t = lambda v: torch.as_tensor(v, dtype=dtype, device=device)  # noqa: E731
    points, delta, mask = _march(origins, directions, bounds, step)
    sigma = lookup(density[None], points, bounds)[0]  # (N, S)

    # Shadow rays from the camera samples inside the box (the padding gets none).
    x = points[mask]  # (M, 3)
    if light["type"] == "directional":
        travel = as_t(light["direction"])
        travel = (travel / travel.norm()).expand_as(x)  # where the light travels
        power = as_t(light["irradiance"]).reshape(-1)[None]  # (1, C)
        to_light, t_max = -travel, None
    else:
        offset = x - as_t(light["position"])
        r = offset.norm(dim=-1)
        travel = offset / r[:, None]
        power = as_t(light["intensity"]).reshape(-1)[None] / (r * r)[:, None]  # (M, C)
        to_light, t_max = -travel, r
    shadow_points, shadow_delta, _ = _march(x, to_light, bounds, step, t_max)
    shadow_sigma = lookup(density[None], shadow_points, bounds)[0]  # (M, S')
    light_transmittance = torch.exp(-(shadow_sigma * shadow_delta).sum(dim=1))  # (M,)

    view = -directions[:, None, :].expand_as(points)[mask]  # towards the camera
    cos_theta = (travel * view).sum(dim=-1)
    scattered = albedo * sigma[mask][:, None] * _henyey_greenstein(cos_theta, phase_g)[:, None] * power \
        * light_transmittance[:, None]  # (M, C)
    source = sigma.new_zeros(scattered.shape[1], *sigma.shape)  # (C, N, S)
    source[:, mask] = scattered.transpose(0, 1)
    return _composite(sigma, delta, source)


def in_chunks(fn, origins, directions, chunk, *args, loss=None, **kwargs):
    """``fn(..., origins[i:i + chunk], directions[i:i + chunk], ...)`` over chunks of rays, concatenated.

    ``fn`` is :func:`peer_render` or :func:`peer_single_scattering`, called as
    ``fn(*args[:3], o, d, *args[3:], **kwargs)`` (the rays go after density, emission/albedo
    and bounds). With ``loss`` (a function of (radiance, transmittance) to a scalar), each
    chunk's ``loss(...).backward()`` runs before the next chunk (gradients accumulate in
    the leaves; the user's loop for a batch too large for one graph) and the outputs are
    returned detached.
    """
    head, tail = args[:3], args[3:]
    radiance, transmittance = [], []
    for i in range(0, origins.shape[0], chunk):
        rad, T = fn(*head, origins[i:i + chunk], directions[i:i + chunk], *tail, **kwargs)
        if loss is not None:
            loss(rad, T).backward()
            rad, T = rad.detach(), T.detach()
        radiance.append(rad)
        transmittance.append(T)
    return torch.cat(radiance), torch.cat(transmittance)
