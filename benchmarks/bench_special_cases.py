"""What each special case of the march is worth, on the workload it was made for.

Every special case of one ``tv.render`` call — a walk variant, a threshold, a cache, the ray
reordering, the fused march, the stacked copy of the fields — is switched off in turn (the
policy field set to its "never" value, or the module constant patched) and the same work is
timed against the defaults in back-to-back pairs (``harness.paired``; median ratio and a ~95 %
interval). A case keeps its place in the code only where it gains at least 10 % on a realistic
workload (docs/design.md §9); the table says which.

Workloads (all float32, one thread unless ``--threads``):

* ``fit16`` … ``fit256``: the render and backward of one ``torchvol fit`` batch —
  4096 random pixels of the built-in demo's 64 views, the demo's absorbing density resampled to R³ —
  as :mod:`torchvol.fit.fitting` renders it (``bench_fit_step.py``'s ``render``).
* ``rgb64`` / ``rgb256``: the same batch through the smooth medium of ``bench_quadrature.py``
  with 3 emission channels (leaves), R³ — an emission fit's step.
* ``image``: a 256² pinhole image of that 128³ medium without gradient (``bench_quadrature.py``).
* ``image256``: a 128² image of the same medium at 256³ without gradient.
* ``sparse`` / ``sparse_bwd``: the same camera through the sparse blobs of ``bench_tracking.py``
  (128³), without and with the backward.
* ``holes`` / ``holes_bwd``: the smooth medium with an empty slab of a twentieth of the box (nearly
  every coarse cell occupied), likewise.
* ``half_bwd`` / ``half32_bwd``: the smooth medium with its lower half of values set to 0, 128³ and 32³,
  4096 random rays with the backward.
* ``preview``: a 32² image of the smooth medium at 256³ without gradient (a quick look at a big grid).
* ``tolerance`` / ``tolerance128``: ``render(..., tolerance=1e-2)`` of the smooth medium, 64³ with 128² rays
  and 128³ with 256² rays (its pilot marches).

Writes ``benchmarks/results/special_cases.md``.

Usage::

    python benchmarks/bench_special_cases.py            # every case
    python benchmarks/bench_special_cases.py --pairs 9 --cases sort fused
"""
import argparse
import contextlib
import math
import sys
import tempfile
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
import torchvol as tv  # noqa: E402
import torchvol.core.grid as grid_module  # noqa: E402
import torchvol.march.placement as placement_module  # noqa: E402
import torchvol.march.render as render_module  # noqa: E402
from harness import (  # noqa: E402
    RESULTS, command_line, machine_info, markdown_header, markdown_table, median_ci, paired, write_markdown,
)
from scenes import BACKGROUND, BOUNDS, make_fields, make_rays, sparse_fields  # noqa: E402


@contextlib.contextmanager
def policy_field(**values):
    """DEFAULT_POLICY with ``values`` for the duration (every render's default policy)."""
    from torchvol.core.policy import DEFAULT_POLICY as policy
    saved = {name: getattr(policy, name) for name in values}  # (AttributeError for a field it lacks)
    for name, value in values.items():
        object.__setattr__(policy, name, value)
    try:
        yield
    finally:
        for name, value in saved.items():
            object.__setattr__(policy, name, value)


@contextlib.contextmanager
def patched(module, name, value):
    saved = getattr(module, name)
    setattr(module, name, value)
    try:
        yield
    finally:
        setattr(module, name, saved)


def _demo_batch(resolution: int, rays: int = 4096):
    from torchvol.fit.dataset import load_dataset
    from torchvol.fit.demo import procedural_density, write_demo_dataset
    from torchvol.fit.fitting import FitConfig, Fitter, _render

    with tempfile.TemporaryDirectory() as folder:
        write_demo_dataset(folder)
        dataset = load_dataset(folder)
    config = FitConfig(resolution=resolution, start_resolution=resolution, batch_rays=rays, lr=0.01, steps=10**6,
                       checkpoint_every=0)
    fitter = Fitter(dataset, config, torch.device("cpu"))
    with torch.no_grad():
        fitter.fields["density"].copy_(procedural_density(resolution))
    density = fitter.fields["density"]
    generator = torch.Generator().manual_seed(1)
    index = torch.randint(fitter.train_pixels.shape[0], (rays,), generator=generator)
    batch, target = fitter.train_rays[index], fitter.train_pixels[index]

    def run():
        predicted = _render(fitter.grid(), fitter.physics, batch, fitter.step_size, fitter.cell)
        (predicted - target).square().mean().backward()
        density.grad = None

    return run


def _random_rays(n: int, count: int = 4096) -> tv.Rays:
    rays = make_rays(n, torch.device("cpu"))
    flat = tv.Rays(rays.origins.reshape(-1, 3), rays.directions.reshape(-1, 3))
    pick = torch.randperm(flat.origins.shape[0], generator=torch.Generator().manual_seed(3))[:count]
    return tv.Rays(flat.origins[pick], flat.directions[pick])


def _holes(n: int, device) -> tuple:
    """The smooth medium with a slab of empty cells (density and emission 0 (a twentieth of the box): nearly all occupied."""
    density, emission = make_fields(n, device)
    density[:, :, : max(1, n // 20)] = 0
    emission[:, :, :, : max(1, n // 20)] = 0
    return density, emission


def _emission_batch(resolution: int, scale: float = 1.0, fields=make_fields):
    density, emission = fields(resolution, torch.device("cpu"))
    density = (density * scale).requires_grad_(True)
    emission = emission.requires_grad_(True)
    rays = _random_rays(256)

    def run():
        grid = tv.DenseGrid(density, BOUNDS, emission=emission, validate=False)
        tv.render(grid, rays, 1.0 / resolution, background=BACKGROUND, validate=False).radiance.sum().backward()
        density.grad = emission.grad = None

    return run


def _image(fields, resolution: int, width: int, backward: bool = False, scale: float = 1.0, **kw):
    density, emission = fields(resolution, torch.device("cpu"))
    density = density * scale
    rays = make_rays(width, torch.device("cpu"))
    density.requires_grad_(backward)
    emission.requires_grad_(backward)

    def run():
        grid = tv.DenseGrid(density, BOUNDS, emission=emission, validate=False)
        with torch.set_grad_enabled(backward):
            out = tv.render(grid, rays, 1.0 / resolution, background=BACKGROUND, validate=False, **kw)
            if backward:
                out.radiance.sum().backward()
                density.grad = emission.grad = None

    return run


WORKLOADS = {
    "fit16": lambda: _demo_batch(16),
    "fit32": lambda: _demo_batch(32),
    "fit128": lambda: _demo_batch(128),
    "fit256": lambda: _demo_batch(256),
    "rgb64": lambda: _emission_batch(64),
    "rgb256": lambda: _emission_batch(256),
    "image": lambda: _image(make_fields, 128, 256),
    "image256": lambda: _image(make_fields, 256, 128),
    "sparse": lambda: _image(sparse_fields, 128, 256),
    "sparse_bwd": lambda: _image(sparse_fields, 128, 128, backward=True),
    "holes": lambda: _image(_holes, 128, 256),
    "holes_bwd": lambda: _emission_batch(128, fields=_holes),
    "half_bwd": lambda: _emission_batch(128, fields=_half),
    "half32_bwd": lambda: _emission_batch(32, fields=_half),
    "preview": lambda: _image(make_fields, 256, 32),
    "tolerance128": lambda: _image(make_fields, 128, 256, tolerance=1e-2),
    "tolerance": lambda: _image(make_fields, 64, 128, tolerance=1e-2),
}


def _half(n: int, device) -> tuple:
    """The smooth medium with its lower half of values set to 0 (about half the cells empty)."""
    density, emission = make_fields(n, device)
    empty = density < density.median()
    density[empty] = 0
    emission[:, empty] = 0
    return density, emission


def _always_reaches(*args, **kwargs):
    """``optical_depth_reaches`` that says some ray may stop: the search always runs."""
    return torch.ones(1, dtype=torch.bool)


#: name -> (what is switched off, the context that switches it off, the workloads it was made for)
CASES = {
    "fused": ("fused C++ march without a graph (fuse_without_grad)", lambda: policy_field(fuse_without_grad=False),
              ["image", "sparse", "preview"]),
    "fuse_small": ("small renders march unfused (fuse_min_lookups_per_voxel)",
                   lambda: policy_field(fuse_min_lookups_per_voxel=0.0), ["preview", "tolerance"]),
    "sort": ("ray reordering (sort_rays_mean_gap)", lambda: policy_field(sort_rays_mean_gap=math.inf),
             ["fit128", "fit256", "rgb256"]),
    "sort_small": ("small batches are not reordered (sort_rays_min_rays)", lambda: policy_field(sort_rays_min_rays=0),
                   ["tolerance", "tolerance128"]),
    "groups": ("grouped empty-space walk (skip_group_cells)", lambda: policy_field(skip_group_cells=1),
               ["sparse", "sparse_bwd"]),
    "stop_check": ("bound check before the stop search (stop_check_cells)",
                   lambda: patched(placement_module, "optical_depth_reaches", _always_reaches),
                   ["fit128", "image", "image256"]),
    "small_march": ("small marches build no majorant (small_march_samples_per_cell)",
                    lambda: policy_field(small_march_samples_per_cell=0.0), ["preview", "tolerance128"]),
    "skip_threshold_grad": ("higher skip threshold with restored gradients",
                            lambda: policy_field(skip_min_empty_fraction_with_gradient=0.1), ["half_bwd", "half32_bwd", "sparse_bwd"]),
    "skip_threshold": ("skip only where >= 10 % is empty (skip_min_empty_fraction)",
                       lambda: policy_field(skip_min_empty_fraction=0.0), ["fit16", "fit32", "holes", "holes_bwd"]),
    "scratch": ("the fused march's kept buffer for the stacked fields (a fresh copy instead)",
                lambda: patched(grid_module, "_claim_scratch", lambda *args: None), ["image", "image256"]),
    "prepared": ("one prepared copy for tolerance's pilots and the answer",
                 lambda: patched(render_module, "reuse_prepared_fields", contextlib.nullcontext),
                 ["tolerance", "tolerance128"]),
    "nothing": ("nothing (the pairing's own bias)", lambda: policy_field(), ["sparse_bwd", "half_bwd"]),
    "stack_never": ("stacked copy of density + emission in the unfused march (never)",
                    lambda: policy_field(stack_min_points_per_cell=math.inf), ["rgb64", "rgb256"]),
    "stack_always": ("lookups in place for few points per cell (always stack)",
                     lambda: policy_field(stack_min_points_per_cell=0.0), ["rgb256"]),
}


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--cases", nargs="+", choices=sorted(CASES), default=list(CASES))
    parser.add_argument("--pairs", type=int, default=7)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--out", type=Path, default=RESULTS)
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    built = {}
    rows = []
    for name in args.cases:
        what, off, workloads = CASES[name]
        for workload in workloads:
            if workload not in built:
                built[workload] = WORKLOADS[workload]()
            run = built[workload]

            def switched_off(run=run, off=off):
                with off():
                    run()

            pairs = paired(switched_off, run, args.pairs, None)  # ratio: off time / default time
            ratio, lo, hi = median_ci(pairs.ratios)
            default_ms = 1e3 * sorted(pairs.other_times)[len(pairs.other_times) // 2]
            off_ms = 1e3 * sorted(pairs.base_times)[len(pairs.base_times) // 2]
            verdict = "keeps (≥ 10 %)" if ratio >= 1.1 else "< 10 %"
            rows.append([name, what, workload, f"{default_ms:.1f}", f"{off_ms:.1f}", f"{ratio:.2f} [{lo:.2f}, {hi:.2f}]",
                         verdict])
            print(" | ".join(rows[-1]), flush=True)
    lines = markdown_header("What each special case of the march gains", machine_info(torch.device("cpu"),
                                                                                       args.threads)) + [
        f"- {command_line()}",
        f"- {args.pairs} back-to-back pairs per row (the case switched off, then on, alternating); ratio = time "
        "off / time on (> 1: the case saves time), median and ~95 % interval",
        "",
    ] + markdown_table(["case", "switched off", "workload", "on ms", "off ms", "off / on", "verdict"], rows,
                       "lllrrrl")
    write_markdown(args.out / "special_cases.md", lines)


if __name__ == "__main__":
    main()
