"""The frozen peer renderer (benchmarks/peer.py) against torchvol.render at the same step.

The peer and torchvol solve the same discretisation — intervals of ``step`` from the
box entry, the last ending at the exit, σ and the source at each midpoint, each
interval integrated exactly (docs/physics.md (8)-(11)) — so with
``quadrature="midpoint", skip_empty=False, stop_transmittance=0`` (and
``shadow="exact"``: one marched shadow ray per camera sample, clipped to the box and,
for a point light, ending at the light) they agree to float64 rounding: measured
~3e-15 relative for radiance, transmittance and gradients, single scattering included
(the shadow rays are clipped the same way: from the camera sample, t_near = 0 inside
the box, to the box exit or the light, whichever comes first). The tolerances below
(1e-9, and 1e-6 for scattering as the brief allowed) leave room for other summation
orders, not for a different discretisation.

The one documented difference (benchmarks/peer.py): at σ exactly 0 the peer's
``torch.where(σ > 0, (1 - e^{-σδ}) / σ, δ)`` has no derivative in σ, so ∂L/∂σ misses
``-δ²/2 · T · L_e`` at samples where σ = 0 and L_e ≠ 0; values still agree, and the
backward stays finite (tested).
"""
import sys
from pathlib import Path

import pytest
import torch

import torchvol as tv

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
from peer import in_chunks, lookup, peer_render, peer_single_scattering  # noqa: E402

DT = torch.float64
BOUNDS = [[-1.0, -0.8, -0.6], [1.2, 0.9, 1.0]]
STEP = 0.07
FULL = dict(quadrature="midpoint", skip_empty=False, stop_transmittance=0.0)
LIGHTS = {
    "directional": {"type": "directional", "direction": (0.4, 0.3, -1.0), "irradiance": (3.0, 1.5)},
    "point": {"type": "point", "position": (0.6, -1.5, 1.8), "intensity": (8.0, 5.0)},
    "point inside": {"type": "point", "position": (0.2, 0.1, 0.3), "intensity": 2.0},
}


def scene(seed=0, shape=(6, 7, 8), channels=2):
    gen = torch.Generator().manual_seed(seed)
    density = torch.rand(*shape, generator=gen, dtype=DT) * 3 + 0.1
    emission = torch.rand(channels, *shape, generator=gen, dtype=DT)
    return density, emission, torch.tensor(BOUNDS, dtype=DT)


def rays(n=160, seed=1):
    """Rays from distance 3 towards points around the box (some miss), some starting inside it,
    and two axis-parallel ones."""
    gen = torch.Generator().manual_seed(seed)
    origins = torch.randn(n, 3, generator=gen, dtype=DT)
    origins = 3.0 * origins / origins.norm(dim=1, keepdim=True)
    origins[:12] = (torch.rand(12, 3, generator=gen, dtype=DT) - 0.5) * 0.8  # inside the box
    targets = (torch.rand(n, 3, generator=gen, dtype=DT) * 2 - 1) * 1.3
    directions = targets - origins
    origins[-2:] = torch.tensor([[-3.0, 0.1, 0.2], [0.3, -0.2, 4.0]], dtype=DT)
    directions[-2:] = torch.tensor([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0]], dtype=DT)
    return origins, directions / directions.norm(dim=1, keepdim=True)


def rel_err(a, b):
    a, b = a.detach(), b.detach()
    return float(((a - b).abs() / b.abs().clamp_min(1e-300)).max())


def tv_light(spec):
    if spec["type"] == "directional":
        return tv.DirectionalLight(torch.tensor(spec["direction"], dtype=DT), torch.tensor(spec["irradiance"], dtype=DT))
    return tv.PointLight(torch.tensor(spec["position"], dtype=DT), torch.tensor(spec["intensity"], dtype=DT))


def test_lookup_is_torchvol_grid_convention():
    density, emission, bounds = scene()
    gen = torch.Generator().manual_seed(2)
    points = torch.rand(300, 3, generator=gen, dtype=DT) * (bounds[1] - bounds[0]) + bounds[0]
    points[:8] = bounds[0] + 1e-9  # next to the faces: clamped to the border cells
    points[8:16] = bounds[1] - 1e-9
    fields = tv.DenseGrid(density, bounds, emission=emission).lookup(points)
    torch.testing.assert_close(lookup(density[None], points, bounds)[0], fields.density, rtol=1e-12, atol=1e-13)
    torch.testing.assert_close(lookup(emission, points, bounds).transpose(0, 1), fields.emission, rtol=1e-12,
                               atol=1e-13)


@pytest.mark.parametrize("mode", ["source", "color", "absorption"])
def test_absorption_emission_matches_render(mode):
    density, emission, bounds = scene()
    origins, directions = rays()
    background = torch.tensor([0.3, 0.7], dtype=DT)
    emission = None if mode == "absorption" else emission
    emission_mode = "color" if mode == "color" else "source"
    grid = tv.DenseGrid(density, bounds, emission=emission, emission_mode=emission_mode)
    out = tv.render(grid, tv.Rays(origins, directions), STEP, background=background, **FULL)
    radiance, transmittance = peer_render(density, emission, bounds, origins, directions, STEP, background,
                                          emission_mode=emission_mode)
    assert rel_err(radiance, out.radiance) < 1e-9
    assert rel_err(transmittance, out.transmittance) < 1e-9
    assert float(out.transmittance.min()) < 0.01 and float(out.transmittance.max()) == 1.0  # opaque rays and misses


def test_absorption_emission_gradients_match_render():
    density, emission, bounds = scene()
    origins, directions = rays()
    background = torch.tensor([0.3, 0.7], dtype=DT)
    gen = torch.Generator().manual_seed(3)
    w_rad, w_T = torch.rand(origins.shape[0], 2, generator=gen, dtype=DT), torch.rand(origins.shape[0], generator=gen,
                                                                                       dtype=DT)

    def grads(render):
        d, e = density.clone().requires_grad_(True), emission.clone().requires_grad_(True)
        radiance, transmittance = render(d, e)
        ((radiance * w_rad).sum() + (transmittance * w_T).sum()).backward()
        return d.grad, e.grad

    def torchvol_render(d, e):
        out = tv.render(tv.DenseGrid(d, bounds, emission=e), tv.Rays(origins, directions), STEP,
                        background=background, **FULL)
        return out.radiance, out.transmittance

    expected = grads(torchvol_render)
    got = grads(lambda d, e: peer_render(d, e, bounds, origins, directions, STEP, background))
    for g, ref in zip(got, expected):
        assert float(ref.abs().max()) > 0
        assert float((g - ref).abs().max()) < 1e-9 * float(ref.abs().max())


@pytest.mark.parametrize("light", list(LIGHTS))
def test_single_scattering_matches_render_exact_shadows(light):
    """Values and density gradients (through camera and shadow rays) against shadow="exact"."""
    density, _, bounds = scene(seed=4)
    origins, directions = rays(seed=5)
    spec = LIGHTS[light]
    d_tv = density.clone().requires_grad_(True)
    out = tv.render(tv.DenseGrid(d_tv, bounds, albedo=0.8), tv.Rays(origins, directions), STEP,
                    lights=[tv_light(spec)], phase=tv.HenyeyGreenstein(0.5), shadow="exact", **FULL)
    weights = torch.rand(out.radiance.shape, generator=torch.Generator().manual_seed(6), dtype=DT)
    (out.radiance * weights).sum().backward()
    d_peer = density.clone().requires_grad_(True)
    radiance, transmittance = peer_single_scattering(d_peer, 0.8, bounds, origins, directions, STEP, spec, 0.5)
    (radiance * weights).sum().backward()

    hit = out.transmittance < 1
    assert float(out.radiance.detach()[hit].min()) > 0
    assert rel_err(radiance, out.radiance) < 1e-6
    assert rel_err(transmittance, out.transmittance) < 1e-9
    assert float((d_peer.grad - d_tv.grad).abs().max()) < 1e-6 * float(d_tv.grad.abs().max())


def test_zero_density_values_agree_and_backward_is_finite():
    """Where σ = 0 the peer's torch.where takes the δ branch: same values, finite gradients
    (emission gradients are unaffected and agree)."""
    density, emission, bounds = scene(seed=7)
    density[:, :, :4] = 0.0  # an empty slab that still emits
    origins, directions = rays(seed=8)
    background = torch.tensor([0.3, 0.7], dtype=DT)
    d, e = density.clone().requires_grad_(True), emission.clone().requires_grad_(True)
    radiance, transmittance = peer_render(d, e, bounds, origins, directions, STEP, background)
    radiance.sum().backward()
    e_tv = emission.clone().requires_grad_(True)
    out = tv.render(tv.DenseGrid(density, bounds, emission=e_tv), tv.Rays(origins, directions), STEP,
                    background=background, **FULL)
    out.radiance.sum().backward()
    assert rel_err(radiance, out.radiance) < 1e-9
    assert bool(torch.isfinite(d.grad).all())
    assert float((e.grad - e_tv.grad).abs().max()) < 1e-9 * float(e_tv.grad.abs().max())


def test_in_chunks_is_the_unchunked_render():
    density, emission, bounds = scene()
    origins, directions = rays()
    background = torch.tensor([0.3, 0.7], dtype=DT)
    d1, d2 = density.clone().requires_grad_(True), density.clone().requires_grad_(True)
    radiance, transmittance = peer_render(d1, emission, bounds, origins, directions, STEP, background)
    radiance.sum().backward()
    chunked = in_chunks(peer_render, origins, directions, 37, d2, emission, bounds, STEP, background,
                        loss=lambda rad, T: rad.sum())
    torch.testing.assert_close(chunked[0], radiance.detach(), rtol=1e-12, atol=1e-14)
    torch.testing.assert_close(chunked[1], transmittance.detach(), rtol=1e-12, atol=1e-14)
    torch.testing.assert_close(d2.grad, d1.grad, rtol=1e-10, atol=1e-13)


@pytest.mark.slow
def test_bench_peer_times_each_lights_own_renders(tmp_path):
    """bench_peer's single-scattering part on its quick scenes: every timed job renders the image
    its row reports (the script checks it before the rounds; jobs that a later light's loop pass
    rebound timed the point light under the directional rows), and both lights get their rows."""
    import subprocess

    root = Path(__file__).resolve().parents[1]
    out = tmp_path / "peer_quick.md"
    proc = subprocess.run(
        [sys.executable, str(root / "benchmarks" / "bench_peer.py"), "--quick", "--parts", "scattering",
         "--repeats", "1", "--skip-mitsuba", "--out", str(out)],
        capture_output=True, text=True, cwd=root, timeout=300,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    table = out.read_text()
    for light in ("directional", "point"):
        assert f"| {light} | peer (one shadow ray per sample) |" in table
        assert f"| {light} | torchvol defaults (shadow='auto') |" in table
