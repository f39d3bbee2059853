"""Fit a field that is no grid — a multiresolution hash encoding and a small MLP, in plain torch —
to the built-in demo, through the same renderer as ``torchvol fit``, and compare held-out PSNR
with the dense grid that ``torchvol.fit.fitting.fit`` gets on the same data.

The field is a :class:`torchvol.Medium`: ``bounds``, ``channels``, ``emission_mode`` and
``sample(points, directions)``. It has no ``bounds_grid`` (nothing bounds an MLP), so empty-space
skipping comes from an :class:`torchvol.OccupancyGrid` estimated by lookups and refreshed every
``--occupancy-every`` steps, which by name treats its empty cells as empty (no gradient there).

    python examples/fit_hash_field.py --steps 300 --out outputs/hash_field

Prints the held-out PSNR of both fits and writes ``metrics.json`` to ``--out``.
"""
import argparse
import json
import math
import sys
import tempfile
import time
from pathlib import Path
from typing import Dict, Optional, Sequence

import torch
from torch import Tensor, nn

import torchvol as tv
from torchvol.fit.dataset import load_dataset
from torchvol.fit.demo import write_demo_dataset
from torchvol.fit.fitting import FitConfig, fit, psnr_from_mse

sys.path.insert(0, str(Path(__file__).resolve().parent))  # the examples' shared module
from _common import run_with_threads  # noqa: E402

#: Large primes of the spatial hash (Teschner et al. 2003, as in Instant NGP).
_PRIMES = (1, 2654435761, 805459861)


class HashField(nn.Module):
    """Density from a multiresolution hash encoding and a one-hidden-layer MLP.

    Level l has ``base * growth^l`` cells per axis; each of the 8 corners of the cell a point is
    in is hashed into a table of ``2^log2_table`` feature vectors, trilinearly blended; the levels'
    features are concatenated and decoded to a density ``softplus(·)`` (absorption only, so no
    emission and no view dependence here).

    Args:
        bounds: `(2, 3)` the box.
        levels, features, log2_table, base, finest: the encoding's size.
        hidden: the MLP's width.
    """

    view_dependent = False

    def __init__(self, bounds: Tensor, levels: int = 6, features: int = 2, log2_table: int = 15, base: int = 8,
                 finest: int = 64, hidden: int = 32, seed: int = 0):
        super().__init__()
        g = torch.Generator().manual_seed(seed)
        self.register_buffer("bounds", bounds.clone())
        growth = math.exp(math.log(finest / base) / max(levels - 1, 1))
        self.resolutions = [int(math.floor(base * growth ** level)) for level in range(levels)]
        self.table_size = 1 << log2_table
        self.tables = nn.Parameter((torch.rand(levels, self.table_size, features, generator=g) * 2 - 1) * 1e-4)
        self.decoder = nn.Sequential(nn.Linear(levels * features, hidden), nn.ReLU(), nn.Linear(hidden, 1))
        self.channels, self.emission_mode = None, "source"
        self.lookup_bytes = self.tables.numel() * self.tables.element_size()  # random batches get reordered

    def encode(self, points: Tensor) -> Tensor:
        """`(P, levels * features)` features of points `(P, 3)` in the box."""
        unit = ((points - self.bounds[0]) / (self.bounds[1] - self.bounds[0])).clamp(0.0, 1.0)
        out = []
        for level, n in enumerate(self.resolutions):
            x = unit * n
            corner = x.floor().long().clamp(max=n - 1)  # (P, 3)
            frac = x - corner
            mixed = 0.0
            for c in range(8):  # the cell's corners (a loop: ~8x faster here than one (P, 8, 3) pass)
                bits = [(c >> a) & 1 for a in range(3)]
                index = (corner[:, 0] + bits[0]) * _PRIMES[0]
                index = index ^ ((corner[:, 1] + bits[1]) * _PRIMES[1]) ^ ((corner[:, 2] + bits[2]) * _PRIMES[2])
                weight = 1.0
                for a in range(3):
                    weight = weight * (frac[:, a] if bits[a] else 1 - frac[:, a])
                mixed = mixed + weight[:, None] * self.tables[level].index_select(0, index % self.table_size)
            out.append(mixed)
        return torch.cat(out, dim=-1)

    def sample(self, points: Tensor, directions: Optional[Tensor] = None) -> tv.Fields:
        density = nn.functional.softplus(self.decoder(self.encode(points))[:, 0] - 2.0)
        return tv.Fields(density, None, None)


def heldout_psnr(field: nn.Module, views, background: Tensor, step: float) -> float:
    """Mean PSNR over the held-out images (peak 1)."""
    scores = []
    with torch.no_grad():
        for rays, target in zip(views.rays, views.pixels):
            image = tv.render(field, rays, step, background=background).radiance
            scores.append(psnr_from_mse(float((image - target).square().mean())))
    return sum(scores) / len(scores)


def fit_field(dataset, steps: int, batch: int, lr: float, step: float, occupancy_every: int, seed: int = 0):
    """Adam on the hash field's parameters, random batches of training rays, squared error."""
    torch.manual_seed(seed)
    field = HashField(dataset.physics.bounds.float())
    background = dataset.physics.background
    rays = dataset.train.rays.reshape(-1)
    pixels = dataset.train.pixels.reshape(-1, dataset.channels)
    optimizer = torch.optim.Adam(field.parameters(), lr=lr, eps=1e-15)
    schedule = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda i: 0.1 ** (i / max(steps, 1)))
    occupancy = tv.OccupancyGrid(field, threshold=0.01, resolution=32, update_every=occupancy_every, samples_per_cell=4)
    generator = torch.Generator().manual_seed(seed)
    for i in range(steps):
        pick = torch.randint(0, pixels.shape[0], (batch,), generator=generator)
        out = tv.render(field, rays[pick], step, background=background, majorant=occupancy)
        loss = (out.radiance - pixels[pick]).square().mean()
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        schedule.step()
        if i >= 32:  # (at first the whole box is occupied anyway)
            occupancy.maybe_update(field)
    return field, occupancy.occupied_fraction


def parse_args(argv: Optional[Sequence[str]]) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--steps", type=int, default=300, help="optimiser steps of each fit")
    parser.add_argument("--batch", type=int, default=1024, help="rays per step of the hash field's fit")
    parser.add_argument("--lr", type=float, default=1e-2, help="Adam learning rate of the hash field")
    parser.add_argument("--step-size", type=float, default=2.0 / 64, help="render step of the hash field, world units")
    parser.add_argument("--occupancy-every", type=int, default=16, help="steps between occupancy estimates")
    parser.add_argument("--views", type=int, default=24, help="demo views (every 6th held out)")
    parser.add_argument("--image-size", type=int, default=64, help="demo image size")
    parser.add_argument("--grid-resolution", type=int, default=64, help="the dense grid fit's final resolution")
    parser.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    parser.add_argument("--out", type=Path, default=Path("outputs/hash_field"), help="output folder")
    return parser.parse_args(argv)


def main(argv: Optional[Sequence[str]] = None) -> Dict[str, object]:
    return run_with_threads(run, parse_args(argv))


def run(args: argparse.Namespace) -> Dict[str, object]:
    args.out.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="torchvol-demo-") as scratch:
        write_demo_dataset(Path(scratch) / "demo", views=args.views, image_size=args.image_size)
        dataset = load_dataset(Path(scratch) / "demo")
    initial, _ = fit_field(dataset, 0, args.batch, args.lr, args.step_size, args.occupancy_every)
    initial_psnr = heldout_psnr(initial, dataset.heldout, dataset.physics.background, args.step_size)
    start = time.perf_counter()
    field, occupied = fit_field(dataset, args.steps, args.batch, args.lr, args.step_size, args.occupancy_every)
    field_seconds = time.perf_counter() - start
    field_psnr = heldout_psnr(field, dataset.heldout, dataset.physics.background, args.step_size)
    start = time.perf_counter()
    config = FitConfig(steps=args.steps, resolution=args.grid_resolution, eval_every=0, checkpoint_every=0)
    dense = fit(dataset, config, args.out / "dense", progress=False)
    grid_seconds = time.perf_counter() - start
    results = {
        "hash_field_heldout_psnr": field_psnr,
        "initial_heldout_psnr": initial_psnr,
        "hash_field_seconds": field_seconds,
        "hash_field_parameters": sum(p.numel() for p in field.parameters()),
        "hash_field_occupied_fraction": occupied,
        "dense_grid_heldout_psnr": dense["final"]["psnr"],
        "dense_grid_seconds": grid_seconds,
        "steps": args.steps,
    }
    (args.out / "metrics.json").write_text(json.dumps(results, indent=2))
    print(f"held-out PSNR after {args.steps} steps: hash field {field_psnr:.2f} dB "
          f"({results['hash_field_parameters']} parameters, {field_seconds:.1f} s, occupancy {occupied:.2f}); "
          f"dense grid {results['dense_grid_heldout_psnr']:.2f} dB ({grid_seconds:.1f} s)")
    return results


if __name__ == "__main__":
    main()
