"""Render outputs and gradients of many configurations, to compare a refactoring with: bitwise.

``python benchmarks/golden_renders.py OUT.pt`` writes every configuration's radiance,
transmittance, optical depth, depth and the gradients of a fixed weighted sum of them with
respect to density, emission, albedo, the lights' power, the phase's g and the background;
``python benchmarks/golden_renders.py OUT.pt --against BEFORE.pt`` also compares with a
previous file and lists every tensor that differs in any bit (exit status 1 if one does).
Configurations: rules x emission modes x lights x dtypes (x a sparse grid: skipping and early
termination act), on one thread.
"""
import argparse
import itertools
import sys

import torch

import torchvol as tv


def scene(dtype, emission_mode, seed=0):
    g = torch.Generator().manual_seed(seed)
    density = torch.rand(12, 10, 14, generator=g, dtype=torch.float64) * 6
    density[density < 2.5] = 0  # empty cells: skipping acts
    density[:, :, :3] = 0
    emission = torch.rand(3, 12, 10, 14, generator=g, dtype=torch.float64) if emission_mode else None
    albedo = torch.rand(3, 12, 10, 14, generator=g, dtype=torch.float64) * 0.9
    origins = torch.tensor([[0.5, 0.4, -2.0]], dtype=torch.float64) + 0.3 * torch.randn(64, 3, generator=g,
                                                                                        dtype=torch.float64)
    directions = torch.nn.functional.normalize(torch.tensor([[0.0, 0.05, 1.0]], dtype=torch.float64)
                                               + 0.25 * torch.randn(64, 3, generator=g, dtype=torch.float64), dim=-1)
    to = lambda t: None if t is None else t.to(dtype).requires_grad_()  # noqa: E731
    return to(density), to(emission), to(albedo), tv.Rays(origins.to(dtype), directions.to(dtype))


def configurations():
    for rule, mode, light, dtype in itertools.product(tv.QUADRATURES, (None, "source", "color"),
                                                       (None, "directional", "point"),
                                                       (torch.float32, torch.float64)):
        yield rule, mode, light, dtype


def render_one(rule, mode, light, dtype):
    density, emission, albedo, rays = scene(dtype, mode)
    bounds = torch.tensor([[0.0, 0.0, 0.0], [1.4, 1.0, 1.2]], dtype=dtype)
    grid = tv.DenseGrid(density, bounds, emission=emission, albedo=albedo if light else None,
                        emission_mode=mode or "source")
    lights, phase, inputs = [], None, {"density": density, "emission": emission, "albedo": albedo}
    if light == "directional":
        lights = [tv.DirectionalLight(torch.tensor([0.3, -1.0, 0.2], dtype=dtype),
                                      torch.nn.Parameter(torch.tensor([2.0, 1.5, 1.0], dtype=dtype)))]
    elif light == "point":
        lights = [tv.PointLight(torch.tensor([0.7, 2.0, 0.6], dtype=dtype),
                                torch.nn.Parameter(torch.tensor([5.0, 4.0, 3.0], dtype=dtype)))]
    if light:
        g = torch.tensor(0.3, dtype=dtype, requires_grad=True)
        phase = tv.HenyeyGreenstein(g)
        inputs["power"] = next(lights[0].parameters())
        inputs["g"] = g
    background = torch.tensor([0.2, 0.3, 0.4], dtype=dtype, requires_grad=True)
    inputs["background"] = background
    out = tv.render(grid, rays, 0.04, lights=lights, phase=phase, background=background, quadrature=rule,
                    stop_transmittance=1e-3)
    loss = (out.radiance * torch.linspace(0.5, 1.5, 3, dtype=dtype)).sum() + out.transmittance.sum() \
        + 0.1 * out.depth.sum()
    used = {k: v for k, v in inputs.items() if v is not None and v.requires_grad}
    grads = torch.autograd.grad(loss, list(used.values()), allow_unused=True)
    result = {"radiance": out.radiance, "transmittance": out.transmittance, "optical_depth": out.optical_depth,
              "depth": out.depth}
    result.update({f"grad_{k}": g for k, g in zip(used, grads) if g is not None})
    return {k: v.detach() for k, v in result.items()}


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("out")
    parser.add_argument("--against")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    results = {str(c): render_one(*c) for c in configurations()}
    torch.save(results, args.out)
    print(f"{len(results)} configurations, {sum(len(r) for r in results.values())} tensors -> {args.out}")
    if args.against:
        before = torch.load(args.against)
        differ = [f"{c} {k}" for c, r in before.items() for k, v in r.items()
                  if c not in results or k not in results[c] or not torch.equal(v, results[c][k])]
        missing = [c for c in results if c not in before]
        print(f"{len(differ)} differ" + "".join(f"\n  {d}" for d in differ) + (f"; new: {missing}" if missing else ""))
        sys.exit(1 if differ else 0)


if __name__ == "__main__":
    main()
