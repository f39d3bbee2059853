"""Fitting a dense grid to multi-view images: what ``torchvol fit`` runs.

Parametrisation (``parametrisation``). ``"projected"``, the default: the fitted tensors are
the physical fields — density σ_t ≥ 0, emission ≥ 0 and (with ``fit_albedo``) albedo in
[0, 1] — kept in range by projection after each Adam step (clamped back into range), so
a fit starts from an all-zero grid: with the exact-gradient skipping of
:func:`torchvol.render`, a zero density still gets the derivative of every pixel behind
it, and the projection never leaves a cell stuck (a clamp or ReLU of raw parameters
zeroes its gradient once it went negative). Zero stays exactly zero where the data
want nothing, so skipping keeps paying off during the fit. ``"softplus"``: density and
emission are ``softplus(raw)``, albedo ``sigmoid(raw)``, from a small constant (density
0.05): steps near 0 are multiplicative. On the built-in demo (1000 steps, one run) the
projected fit reached 55.2 dB held-out, the softplus one 52.8 dB (at its best lr, 0.3).

Schedule: coarse to fine. The grid starts at ``start_resolution`` cells along the box's
longest side and doubles until ``resolution``; the first half of the steps is shared
evenly by the coarse levels, the second half is the final level's. At each level change
the fields and Adam's moments are upsampled trilinearly (cell-centred, the grid's own
convention), the moments rescaled to the finer cells (a fine cell collects about 1/r of
its coarse cell's gradient, r = cells per coarse cell: the first moment is divided by r,
the second by r²; carried over unscaled, the coarse second moment throttled the fine
level's steps by ~1/r for the ~1/(1 − β₂) steps Adam remembers, and the final level
learned nothing). The render step is ``cell_step`` cells of the current level. The
initial learning rate is ``lr``, or chosen by short probe runs at the coarsest level, and
the number of steps is ``steps``, or sized to fill ``max_seconds`` (:mod:`torchvol.fit.plan`);
the rate decays exponentially by ``lr_decay`` over the run (emission and albedo
steps are ``field_lr_scale`` of the density's). Loss: the mean squared pixel error of a
batch of ``batch_rays`` rays drawn uniformly from all training views, plus ``tv_weight``
times a 3-D total variation of the fields and ``sparsity_weight`` times the mean
density. Skipping structures are rebuilt from the current density at every render
(:func:`torchvol.render`'s default), so they are never stale.

Everything a fit needs to continue is in its checkpoint (:func:`save_checkpoint`):
fields, Adam state, the batch generator's state, the step and the fitting time; a fit
resumed from it takes the very same steps as one that was never stopped (bitwise on CPU
with one thread, tested; with more threads sums may be reordered, to float rounding).
"""
import math
import os
import time
from dataclasses import asdict, dataclass
from typing import Dict, List, Optional, Sequence, Tuple

import torch
import torch.nn.functional as F
from torch import Tensor

from ..core.io import atomic_open
from .dataset import Dataset, Physics, Views
from .distributed import ProcessGroup
from ..core.grid import DenseGrid
from ..ops.total_variation import total_variation_3d, total_variation_3d_accumulate_
from .plan import Plan, describe_plan, level_fractions, make_plan, replan
from ..core.rays import Rays
from ..march.render import render
from .watch import Watch

__all__ = [
    "FitConfig", "Fitter", "total_variation_3d", "level_resolutions", "grid_shape", "render_views",
    "save_checkpoint", "load_checkpoint", "CHECKPOINT_NAME",
]

#: How the fitted fields are parametrised (see the module docstring).
PARAMETRISATIONS = ("projected", "softplus")
#: Emission (softplus), colour (emission_mode "color") and albedo the fit starts from.
START_EMISSION, START_COLOR, START_ALBEDO = 0.01, 0.5, 0.5

#: Learning rate of each other field / that of density, without ``field_lr_scale`` (docs/fitting.md §2):
#: emission as a source per unit length, emission as a colour (the source is σ_t·c: a step in c
#: moves it σ_t times as far), albedo.
FIELD_LR_SCALES = {"emission": 0.03, "color": 0.01, "albedo": 0.03}

#: Field lookups per chunk of a training render: a step of 4096 rays is one chunk up to 384³ (a second
#: chunk brings a second whole-grid gradient volume, its zeroing and its sum), and a chunk's
#: intermediates stay a few hundred MB (benchmarks/bench_fit_step.py).
FIT_MAX_SAMPLES = 1 << 22

#: File name of the checkpoint in the output folder.
CHECKPOINT_NAME = "checkpoint.pt"
_CHECKPOINT_FORMAT = 2


@dataclass
class FitConfig:
    """Settings of a fit (the options of ``torchvol fit``; defaults are the command's)."""

    resolution: int = 64  #: final cells along the box's longest side
    steps: Optional[int] = None  #: optimiser steps in all (None: 1000, or planned to fill ``max_seconds``)
    max_seconds: Optional[float] = None  #: the fitting time to plan for (without ``steps``) and stop at
    batch_rays: int = 4096  #: rays per step, over all processes
    lr: Optional[float] = None  #: initial Adam learning rate in units of the fields (None: chosen by a probe)
    lr_decay: float = 0.01  #: learning rate at the last step / the initial one
    field_lr_scale: Optional[float] = None  #: learning rate of emission and albedo / that of density (None: FIELD_LR_SCALES)
    tv_weight: float = 1e-4  #: weight of the 3-D total variation of the fields
    sparsity_weight: float = 0.0  #: weight of the mean density
    start_resolution: int = 16  #: cells along the longest side at the first level
    cell_step: float = 0.5  #: render step in cells of the current level
    parametrisation: str = "projected"  #: "projected" or "softplus" (see the module)
    init_density: Optional[float] = None  #: the constant density the fit starts from (None: 0 projected, 0.05 softplus)
    eval_every: Optional[int] = None  #: held-out evaluation every this many steps (0: at the end only; None: 4 in all)
    checkpoint_every: int = 250  #: checkpoint every this many steps (0: at the end only)
    holdout_every: int = 8  #: without a test / val split, every n-th training view is held out
    seed: int = 0

    def check(self) -> None:
        """Raise ``ValueError`` naming the first setting out of range."""
        positive = ("resolution", "steps", "batch_rays", "start_resolution")
        for name in positive:
            value = getattr(self, name)
            if value is None and name == "steps":
                continue
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} must be an integer >= 1, got {value!r}")
        for name in ("lr", "lr_decay", "cell_step", "field_lr_scale"):
            if name in ("lr", "field_lr_scale") and getattr(self, name) is None:
                continue
            if not (getattr(self, name) > 0 and math.isfinite(getattr(self, name))):
                raise ValueError(f"{name} must be finite and > 0, got {getattr(self, name)!r}")
        for name in ("tv_weight", "sparsity_weight", "eval_every", "checkpoint_every"):
            if name == "eval_every" and self.eval_every is None:
                continue
            if not (getattr(self, name) >= 0 and math.isfinite(getattr(self, name))):
                raise ValueError(f"{name} must be finite and >= 0, got {getattr(self, name)!r}")
        if self.holdout_every < 2:
            raise ValueError(f"holdout_every must be >= 2, got {self.holdout_every!r}")
        if self.max_seconds is not None and not self.max_seconds > 0:
            raise ValueError(f"max_seconds must be > 0, got {self.max_seconds!r}")
        if self.parametrisation not in PARAMETRISATIONS:
            raise ValueError(f"parametrisation must be one of {PARAMETRISATIONS}, got {self.parametrisation!r}")
        if self.init_density is not None:
            low_ok = self.init_density > 0 if self.parametrisation == "softplus" else self.init_density >= 0
            if not low_ok:
                raise ValueError(f"init_density must be {'> 0 with softplus' if self.parametrisation == 'softplus' else '>= 0'}"
                                 f", got {self.init_density!r}")

    @property
    def start_density(self) -> float:
        """The density the fit starts from (``init_density``, or the parametrisation's default)."""
        if self.init_density is not None:
            return float(self.init_density)
        return 0.05 if self.parametrisation == "softplus" else 0.0


def level_resolutions(start: int, final: int) -> List[int]:
    """Cells along the longest side per level: ``start`` doubled until ``final``.

    Example:
        >>> level_resolutions(16, 100)
        [16, 32, 64, 100]
    """
    levels = [min(start, final)]
    while levels[-1] * 2 < final:
        levels.append(levels[-1] * 2)
    if levels[-1] != final:
        levels.append(final)
    return levels


def level_starts(n_levels: int, steps: int) -> List[int]:
    """The step at which each level begins: the coarse levels share the first half evenly
    (the layout of :class:`torchvol.fit.plan.Plan` before any replan)."""
    return [round(fraction * steps) for fraction in level_fractions(n_levels)]


def grid_shape(bounds: Tensor, resolution: int) -> Tuple[int, int, int]:
    """`(D, H, W)` with ``resolution`` cells along the longest side of ``bounds`` `(2, 3)` and
    the other sides in proportion (cells as near to cubes as whole numbers allow).

    Example:
        >>> grid_shape(torch.tensor([[0.0, 0, 0], [2, 1, 0.5]]), 32)
        (8, 16, 32)
    """
    extent = (bounds[1] - bounds[0]).tolist()
    longest = max(extent)
    nx, ny, nz = (max(1, round(resolution * e / longest)) for e in extent)
    return nz, ny, nx


def _upsample(volume: Tensor, shape: Sequence[int]) -> Tensor:
    """`(D, H, W)` or `(C, D, H, W)` resampled trilinearly to ``shape`` (cell-centred)."""
    batched = volume.dim() == 4
    x = volume if batched else volume[None]
    x = F.interpolate(x[None], size=tuple(shape), mode="trilinear", align_corners=False)[0]
    return x if batched else x[0]


@torch.no_grad()
def render_views(grid: DenseGrid, physics: Physics, rays: Rays, step: float) -> Tensor:
    """Images `(..., C)` of ``grid`` along ``rays`` `(...)` with the physics of a dataset, no graph."""
    return _render(grid, physics, rays, step, float(grid.cell_size.min()))


def _render(grid: DenseGrid, physics: Physics, rays: Rays, step: float, cell: float) -> Tensor:
    """The images of ``grid`` along ``rays`` with the dataset's physics; ``cell``: the grid's smallest
    cell, given by the caller (on the host: no device sync per step)."""
    device = rays.device
    # Lights and phase are modules: .to moves them in place, once; the background is a copy (C,) per call.
    lights = [light.to(device) for light in physics.lights] if physics.model == "single_scattering" else []
    phase = physics.phase.to(device) if physics.phase is not None else None
    # Light volumes as fine as the grid's cells: the renderer's default is no coarser than 1/64 of the
    # box, which on the coarse levels of a fit costs most of a step for shadows finer than the density
    # they are of (docs/fitting.md, "Shadows on coarse levels").
    spacing = cell if lights else None
    return render(grid, rays, step, lights=lights, phase=phase, background=physics.background.to(device),
                  light_volume_spacing=spacing, validate=False, max_samples=FIT_MAX_SAMPLES).radiance


class Fitter:
    """A fit in progress: its fields, optimiser, batch generator and log.

    Args:
        dataset: what to fit (:func:`torchvol.fit.dataset.load_dataset`).
        config: the settings.
        device: where the fields live and the renders run.
        group: the processes sharing the fit (:mod:`torchvol.fit.distributed`).
        plan: the learning rate and length (:class:`torchvol.fit.plan.Plan`); None: made now
            (:func:`torchvol.fit.plan.make_plan`: the probe, the time plan), its time counted as fitting.
    """

    def __init__(self, dataset: Dataset, config: FitConfig, device: torch.device,
                 group: Optional[ProcessGroup] = None, plan: Optional[Plan] = None):
        config.check()
        self.config, self.device = config, device
        self.group = group or ProcessGroup()
        if config.batch_rays < self.group.world:
            raise ValueError(f"batch_rays ({config.batch_rays}) must be at least the number of processes "
                             f"({self.group.world})")
        self.physics = physics = dataset.physics
        self.bounds = physics.bounds.to(device)
        self.extent = (physics.bounds[1] - physics.bounds[0]).tolist()  # (x, y, z), on the host: no sync per step
        self.channels = dataset.channels
        self.train, self.heldout = _split(dataset, config.holdout_every)
        if self.train.pixels.numel() == 0:
            raise ValueError(f"{dataset.source}: no training rays are left after holding out every "
                             f"{config.holdout_every}-th")
        self.train_rays = self.train.rays.reshape(-1).to(device)
        self.train_pixels = self.train.pixels.reshape(-1, self.channels).to(device)
        #: What a checkpoint must have been fitted to: the rays, channels and physics.
        self.data_signature = {"training_rays": int(self.train_pixels.shape[0]), "channels": self.channels,
                               "physics": physics.to_json()}
        made_here = plan is None
        self.plan = make_plan(dataset, config, device, self.group, fitter_class=type(self)) if made_here else plan
        self.levels = level_resolutions(config.start_resolution, config.resolution)
        self.plan.begin(len(self.levels))
        self.generator = torch.Generator().manual_seed(config.seed)
        self.step = 0
        self.seconds = self.plan.seconds if made_here else 0.0  # fitting time so far (evaluations excluded)
        self.level_started_seconds = self.seconds  # fitting time when the current level began
        self.history: List[Dict[str, float]] = []  # (step, seconds, loss) every few steps
        self.evaluations: List[Dict[str, object]] = []
        self.watch = Watch(self.plan.steps)
        self.shapes = [grid_shape(physics.bounds, n) for n in self.levels]  # (D, H, W) per level, once
        self.fields = self._initial_fields(self.shapes[0])
        self.optimizer = self._optimizer()

    # ------------------------------------------------------------------ the fields

    def _initial_fields(self, shape: Tuple[int, int, int]) -> Dict[str, Tensor]:
        """The parameters (raw under softplus) of the starting fields."""
        physics, device = self.physics, self.device
        projected = self.config.parametrisation == "projected"
        values = {"density": (shape, self.config.start_density)}
        if physics.model == "emission":
            # A colour (emission_mode "color": source σ_t·c) starts grey: from σ = c = 0 neither
            # would get a gradient (each one's derivative is proportional to the other).
            start = START_COLOR if physics.emission_mode == "color" else 0.0 if projected else START_EMISSION
            values["emission"] = ((self.channels, *shape), start)
        if physics.model == "single_scattering" and physics.fit_albedo:
            start = physics.albedo if physics.albedo is not None else START_ALBEDO
            values["albedo"] = ((self.channels, *shape), start)
        fields = {}
        for name, (size, value) in values.items():
            value = torch.as_tensor(value, dtype=torch.float32).reshape(-1, *([1] * 3)) if name == "albedo" \
                else torch.tensor(float(value))
            fields[name] = self._raw(name, value.to(device).expand(size).clone())
        return {name: value.requires_grad_() for name, value in fields.items()}

    def _raw(self, name: str, value: Tensor) -> Tensor:
        """The parameter of a physical field value (the inverse of :meth:`_physical`)."""
        if self.config.parametrisation == "projected":
            return value
        if name == "albedo":
            return torch.logit(value.clamp(1e-4, 1 - 1e-4))
        value = value.clamp_min(1e-6)
        return value + torch.log(-torch.expm1(-value))  # softplus⁻¹, stable for large values

    def _physical(self, name: str, raw: Tensor) -> Tensor:
        """The physical field of a parameter: softplus (sigmoid for albedo), or itself when projected."""
        if self.config.parametrisation == "projected":
            return raw
        return torch.sigmoid(raw) if name == "albedo" else F.softplus(raw)

    def physical_fields(self, fields: Optional[Dict[str, Tensor]] = None) -> Dict[str, Tensor]:
        """The physical fields (density, emission, albedo) of the parameters (differentiable)."""
        fields = self.fields if fields is None else fields
        return {name: self._physical(name, raw) for name, raw in fields.items()}

    def _optimizer(self) -> torch.optim.Adam:
        """Adam with one parameter group per field; emission and albedo steps are a fraction of the
        density's (``field_lr_scale``, else :data:`FIELD_LR_SCALES`)."""
        def scale(name: str) -> float:
            if name == "density":
                return 1.0
            if self.config.field_lr_scale is not None:
                return self.config.field_lr_scale
            return FIELD_LR_SCALES["color" if name == "emission" and self.physics.emission_mode == "color" else name]

        groups = [{"params": [p], "name": name, "scale": scale(name)} for name, p in self.fields.items()]
        # Fused: one pass over each field per step (benchmarks/results/fit_step.md; the same update up
        # to rounding).
        return torch.optim.Adam(groups, lr=self.plan.lr, fused=self.device.type in ("cpu", "cuda"))

    @property
    def steps(self) -> int:
        """Optimiser steps of the whole fit (the plan's)."""
        return self.plan.steps

    @property
    def eval_every(self) -> int:
        """Held-out evaluation every this many steps: the setting, else the plan's."""
        return self.config.eval_every if self.config.eval_every is not None else self.plan.eval_every

    @property
    def level(self) -> int:
        """The level the next step runs at."""
        return max(i for i, start in enumerate(self.plan.starts) if start <= self.step)

    @property
    def cell(self) -> float:
        """The smallest cell of the current fields, world units (from host values: no sync)."""
        shape = self.fields["density"].shape  # (D, H, W)
        return min(e / n for e, n in zip(self.extent, shape[::-1]))

    @property
    def step_size(self) -> float:
        """Render step of the current fields: ``cell_step`` of their smallest cell."""
        return self.config.cell_step * self.cell

    def grid(self, fields: Optional[Dict[str, Tensor]] = None) -> DenseGrid:
        """The physical fields as a grid (differentiable: gradients reach the parameters)."""
        fields, physics = self.physical_fields() if fields is None else fields, self.physics
        albedo = fields.get("albedo", physics.albedo.to(self.device) if physics.albedo is not None else None)
        if physics.model != "single_scattering":
            albedo = None
        return DenseGrid(fields["density"], self.bounds, emission=fields.get("emission"), albedo=albedo,
                         emission_mode=physics.emission_mode, validate=False)

    def predict(self, rays: Rays) -> Tensor:
        """Images `(..., C)` of the current fields along ``rays`` `(...)` (differentiable where grad is on)."""
        return _render(self.grid(), self.physics, rays, self.step_size, self.cell)

    def resize(self, shape: Tuple[int, int, int]) -> None:
        """Upsample the fields and Adam's moments to ``shape`` `(D, H, W)`."""
        old_state = {name: self.optimizer.state.get(p, {}) for name, p in self.fields.items()}
        # A fine cell collects about 1/ratio of its coarse cell's gradient (ratio = cells per old
        # cell): the moments are rescaled to that, else the second moment of the coarse level keeps
        # the fine level's steps ~1/ratio too small for the ~1/(1 - beta2) steps it remembers.
        ratio = math.prod(shape) / self.fields["density"].numel()
        with torch.no_grad():
            self.fields = {name: _upsample(p.detach(), shape).requires_grad_() for name, p in self.fields.items()}
        self.optimizer = self._optimizer()
        for name, p in self.fields.items():
            state = old_state[name]
            if state:
                self.optimizer.state[p] = {
                    "step": state["step"].clone(),
                    "exp_avg": _upsample(state["exp_avg"], shape) / ratio,
                    "exp_avg_sq": _upsample(state["exp_avg_sq"], shape).clamp_min(0.0) / ratio**2,
                }
        self._project()

    @torch.no_grad()
    def _project(self) -> None:
        if self.config.parametrisation != "projected":
            return
        for name, p in self.fields.items():
            if name == "albedo":
                p.clamp_(0.0, 1.0)
            else:
                p.clamp_(min=0.0)

    # ------------------------------------------------------------------ training

    def train_step(self) -> float:
        """One optimiser step; returns the batch's mean squared error (over all ranks)."""
        config, group = self.config, self.group
        shape = self.shapes[self.level]
        if tuple(self.fields["density"].shape) != shape:
            self.resize(shape)
        lr = self.plan.lr * config.lr_decay ** self.plan.progress(self.step)
        for param_group in self.optimizer.param_groups:
            param_group["lr"] = lr * param_group["scale"]
        index = torch.randint(self.train_pixels.shape[0], (config.batch_rays,), generator=self.generator)
        index = group.slice(index).to(self.device)
        physical = self.physical_fields()
        grid = self.grid(physical)
        predicted = _render(grid, self.physics, self.train_rays[index], self.step_size, self.cell)
        # Summed over this rank's rays, divided by the global count: the all-reduced gradient is
        # that of the mean over the global batch.
        squared_error = (predicted - self.train_pixels[index]).square().sum() / (config.batch_rays * self.channels)
        self.optimizer.zero_grad(set_to_none=False)
        squared_error.backward()
        group.sum_gradients(self.fields.values())  # the data term's, over ranks
        self._add_prior_gradients(physical)  # the same on every rank: the priors' never travel
        self.optimizer.step()
        self._project()
        self.step += 1
        mse = float(group.sum(squared_error.detach().reshape(1)))  # the same number on every rank
        if not math.isfinite(mse):
            raise FloatingPointError(f"the loss became {mse} at step {self.step}: lower --lr (now {self.plan.lr:g})")
        return mse

    @torch.no_grad()
    def _add_prior_gradients(self, physical: Dict[str, Tensor]) -> None:
        """Adds the priors' gradients to the fields': ``tv_weight`` × the total variation of density and
        emission (:func:`~torchvol.ops.total_variation.total_variation_3d`), ``sparsity_weight`` × the
        mean density, of the step's ``physical`` fields (:meth:`physical_fields`). In place, one pass
        per field; the priors' values are never computed (nothing reads them)."""
        config = self.config
        for name, raw in self.fields.items():
            tv_weight = config.tv_weight if name != "albedo" else 0.0
            sparsity = config.sparsity_weight if name == "density" else 0.0
            if tv_weight == 0 and sparsity == 0:
                continue
            if raw.grad is None:
                raw.grad = torch.zeros_like(raw)
            projected = config.parametrisation == "projected"
            # (softplus: the physical field's gradient, then softplus' backward, as autograd would)
            gradient = raw.grad if projected else torch.zeros_like(raw)
            if tv_weight > 0:
                total_variation_3d_accumulate_(gradient, physical[name].detach(), tv_weight)
            if sparsity > 0:
                gradient.add_(torch.tensor(sparsity, dtype=raw.dtype, device=raw.device) / raw.numel())
            if not projected:
                raw.grad.add_(torch.ops.aten.softplus_backward(gradient, raw, 1.0, 20.0))

    # ------------------------------------------------------------------ evaluation

    def final_grid(self) -> DenseGrid:
        """The fitted grid at the final resolution (upsampled if the fit stopped at a coarser level)."""
        shape = self.shapes[-1]  # the final level is --resolution
        with torch.no_grad():
            raw = {name: p.detach() if tuple(p.shape[-3:]) == shape else _upsample(p.detach(), shape)
                   for name, p in self.fields.items()}
            fields = self.physical_fields(raw)
        grid = self.grid(fields)
        return DenseGrid(grid.density, grid.bounds, emission=grid.emission, albedo=grid.albedo,
                         emission_mode=grid.emission_mode)  # validated

    def empty_grid(self) -> DenseGrid:
        """A grid with no density and no emission over the same box (what the fit scores against: it
        shows only the background). One cell: an empty grid is the same at any resolution."""
        grid = self.grid()
        one_cell = lambda value: value.detach()[..., :1, :1, :1].clone()  # noqa: E731
        albedo = None if grid.albedo is None else one_cell(grid.albedo) if grid.albedo.dim() == 4 else grid.albedo
        emission = None if grid.emission is None else torch.zeros_like(one_cell(grid.emission))
        return DenseGrid(torch.zeros_like(one_cell(grid.density)), grid.bounds, emission=emission, albedo=albedo,
                         emission_mode=grid.emission_mode)

    @torch.no_grad()
    def evaluate(self, grid: Optional[DenseGrid] = None) -> Dict[str, object]:
        """PSNR and SSIM of the held-out views (PSNR only for held-out rays without images)."""
        import kornia

        grid = self.grid() if grid is None else grid
        step = self.config.cell_step * float(grid.cell_size.min())
        views = self.heldout
        peak = max(1.0, float(views.pixels.max()))
        result: Dict[str, object] = {"step": self.step, "seconds": round(self.seconds, 3)}
        if views.K is not None:  # (V, H, W, C) images, one view at a time (memory: one image)
            per_view, ssim = [], []
            for rays, target in zip(views.rays, views.pixels):
                predicted = render_views(grid, self.physics, rays.to(self.device), step)
                target = target.to(self.device)
                per_view.append(float(kornia.metrics.psnr(predicted, target, peak)))
                to_bchw = lambda image: image.permute(2, 0, 1)[None] / peak  # noqa: E731
                ssim.append(float(kornia.metrics.ssim(to_bchw(predicted), to_bchw(target), window_size=11).mean()))
            result.update(psnr=sum(per_view) / len(per_view), ssim=sum(ssim) / len(ssim), psnr_per_view=per_view)
        else:  # rays: in chunks, the squared error summed
            total, count = 0.0, 0
            for start in range(0, views.pixels.shape[0], 1 << 16):
                rays, target = views.rays[start:start + (1 << 16)], views.pixels[start:start + (1 << 16)]
                predicted = render_views(grid, self.physics, rays.to(self.device), step)
                total += float((predicted - target.to(self.device)).square().sum())
                count += target.numel()
            result.update(psnr=psnr_from_mse(total / max(count, 1), peak), ssim=None)
        return result

    # ------------------------------------------------------------------ checkpoints

    def state(self) -> dict:
        """Everything :meth:`restore` needs, as tensors, numbers, strings, lists and dicts."""
        return {
            "format": _CHECKPOINT_FORMAT,
            "config": asdict(self.config),
            "plan": self.plan.to_dict(),
            "step": self.step,
            "seconds": self.seconds,
            "level_started_seconds": self.level_started_seconds,
            "fields": {name: p.detach().cpu() for name, p in self.fields.items()},
            "optimizer": self.optimizer.state_dict(),
            "generator": self.generator.get_state(),
            "history": self.history,
            "evaluations": self.evaluations,
            "watch": self.watch.to_dict(),
            "data": self.data_signature,
        }

    def restore(self, state: dict) -> None:
        """Continue from :meth:`state` (of a fit with the same settings)."""
        if state.get("format") != _CHECKPOINT_FORMAT:
            raise ValueError(f"checkpoint format {state.get('format')!r}; this torchvol reads {_CHECKPOINT_FORMAT}")
        mine = asdict(self.config)
        differ = [name for name in mine if name not in ("max_seconds", "eval_every", "checkpoint_every")
                  and state["config"].get(name) != mine[name]]
        if differ:
            details = ", ".join(f"{name} {state['config'].get(name)!r} (now {mine[name]!r})" for name in differ)
            raise ValueError(f"the checkpoint was written by a fit with other settings: {details}")
        if state.get("data") != self.data_signature:
            raise ValueError(f"the checkpoint was written by a fit of other data: {state.get('data')} "
                             f"(now {self.data_signature})")
        self.plan = Plan.from_dict(state["plan"])
        self.step, self.seconds = int(state["step"]), float(state["seconds"])
        self.level_started_seconds = float(state["level_started_seconds"])
        self.fields = {name: value.to(self.device).requires_grad_() for name, value in state["fields"].items()}
        self.optimizer = self._optimizer()
        self.optimizer.load_state_dict(state["optimizer"])
        self.generator.set_state(state["generator"])
        self.history, self.evaluations = list(state["history"]), list(state["evaluations"])
        self.watch = Watch.from_dict(state["watch"])


def save_checkpoint(path: "os.PathLike", state: dict) -> None:
    """Write ``state`` (:meth:`Fitter.state`) atomically: a kill mid-write leaves the old checkpoint."""
    with atomic_open(path) as file:
        torch.save(state, file)


def load_checkpoint(path: "os.PathLike") -> dict:
    """Read a checkpoint written by :func:`save_checkpoint` (``weights_only``: no code is unpickled)."""
    try:
        return torch.load(os.fspath(path), map_location="cpu", weights_only=True)
    except Exception as error:  # noqa: BLE001 - a file that is not a checkpoint, whatever the reason
        raise ValueError(f"{os.fspath(path)} is not a readable torchvol checkpoint ({type(error).__name__}: "
                         f"{str(error).splitlines()[0] if str(error) else ''}); remove it to start afresh") from error


def _split(dataset: Dataset, holdout_every: int) -> Tuple[Views, Views]:
    """(training views, held-out views): the held-out split, else every n-th training view."""
    if dataset.heldout is not None:
        return dataset.train, dataset.heldout
    train = dataset.train
    count = train.pixels.shape[0]  # views, or rays of an .npz
    if train.K is not None and count < 2:
        raise ValueError(f"{dataset.source}: one training view and no test or val split: nothing to hold out")
    keep = torch.arange(count) % holdout_every != 0
    return _select(train, keep), _select(train, ~keep)


def _select(views: Views, mask: Tensor) -> Views:
    names = [name for name, kept in zip(views.names, mask.tolist()) if kept] if len(views.names) == len(mask) \
        else list(views.names)
    return Views(
        rays=views.rays[mask], pixels=views.pixels[mask],
        K=None if views.K is None else views.K[mask],
        cam_to_world=None if views.cam_to_world is None else views.cam_to_world[mask],
        names=names,
    )


def psnr_from_mse(mse: float, peak: float = 1.0) -> float:
    """PSNR in dB of a mean squared error (inf for 0)."""
    return math.inf if mse <= 0 else 10.0 * math.log10(peak * peak / mse)


def fit(
    dataset: Dataset,
    config: FitConfig,
    out: "os.PathLike",
    device: "str | torch.device" = "cpu",
    resume: bool = False,
    group: Optional[ProcessGroup] = None,
    progress: bool = True,
) -> Dict[str, object]:
    """Fit a grid to ``dataset`` and write every output to ``out`` (rank 0); returns the metrics.

    Writes ``grid.npz`` (:meth:`DenseGrid.save`, with the physics and the settings),
    ``grid.vol`` (Mitsuba 3 gridvolume: the density), ``metrics.json``, ``curves.png``,
    ``heldout.png`` (held-out views with images), ``turntable.gif`` and ``checkpoint.pt``
    (every ``checkpoint_every`` steps and at the end). With ``resume`` and a checkpoint in
    ``out``, the fit continues from it (and must have the same settings, ``max_seconds``,
    ``eval_every`` and ``checkpoint_every`` aside). The fit stops after ``config.steps``
    steps or, with ``max_seconds``, once that much fitting time has passed; either way
    all outputs are written as at a normal end.
    """
    from pathlib import Path

    from tqdm.auto import tqdm

    from ..core.version import __version__
    from .distributed import process_group

    device = torch.device(device)
    group = group or process_group(device)
    out = Path(out)
    if group.is_writer:
        out.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(config.seed)
    checkpoint = out / CHECKPOINT_NAME
    state = load_checkpoint(checkpoint) if resume and checkpoint.exists() else None
    # A resumed fit continues the plan it made (no new probe, no new timing).
    plan = Plan.from_dict(state["plan"]) if state is not None and isinstance(state.get("plan"), dict) else None
    fitter = Fitter(dataset, config, device, group, plan=plan)
    resumed_from = None
    if state is not None:
        fitter.restore(state)
        resumed_from = fitter.step
    if group.world > 1:  # every rank must continue from the same step (a file system they all see)
        steps = group.sum(torch.tensor([float(fitter.step)], device=device))
        if float(steps) != group.world * fitter.step:
            raise ValueError(f"rank {group.rank} resumed at step {fitter.step}, the ranks together at "
                             f"{float(steps) / group.world:g} on average: --out must be on a file system every "
                             "process sees")
    if progress and group.is_writer and resumed_from is None and (fitter.plan.probe or fitter.plan.seconds_per_step):
        print(describe_plan(fitter.plan), flush=True)
    bar = tqdm(total=fitter.steps, initial=fitter.step, disable=not (progress and group.is_writer),
               desc="fit", unit="step", dynamic_ncols=True, mininterval=0.5)
    evaluate_now = lambda: group.is_writer and fitter.heldout is not None  # noqa: E731
    watch = fitter.watch
    stopped_by_time = False
    while fitter.step < fitter.steps:
        if config.max_seconds is not None:  # before the step: a resumed fit that ran out of time takes none
            over = torch.tensor([float(group.is_writer and fitter.seconds >= config.max_seconds)], device=device)
            stopped_by_time = bool(group.sum(over) > 0)  # rank 0's clock decides for all
            if stopped_by_time:
                break
        started = time.perf_counter()
        mse = fitter.train_step()
        elapsed = time.perf_counter() - started
        fitter.seconds += elapsed
        step = fitter.step
        if replan(fitter):  # a time-planned fit at a level change: the rest of it resized to the time left
            bar.total = fitter.steps
        if fitter.step == fitter.plan.starts[fitter.level]:
            fitter.level_started_seconds = fitter.seconds
        total = fitter.steps
        if step % 10 == 0 or step == total or step == 1:
            fitter.history.append({"step": step, "seconds": round(fitter.seconds, 4), "loss": mse})
        said = watch.loss(step, mse, fitter.level)
        bar.update(1)
        bar.set_postfix(loss=f"{mse:.3g}", psnr=f"{psnr_from_mse(mse):.2f}",
                        rays_s=f"{config.batch_rays / max(elapsed, 1e-9):.3g}", res=fitter.levels[fitter.level])
        last = step == total
        every = fitter.eval_every
        if every and step % every == 0 and not last and evaluate_now():
            fitter.evaluations.append(fitter.evaluate())
            said = said or watch.heldout(step, fitter.evaluations)
            if progress:
                bar.write(f"step {step}: held-out PSNR {fitter.evaluations[-1]['psnr']:.2f} dB")
        if said and group.is_writer:
            bar.write(f"torchvol fit: warning: {said}")
        if config.checkpoint_every and step % config.checkpoint_every == 0 and not last and group.is_writer:
            save_checkpoint(checkpoint, fitter.state())
    bar.close()
    fitter.optimizer.zero_grad(set_to_none=True)  # the gradients' memory, before the final renders
    if not group.is_writer:
        return {}

    grid = fitter.final_grid()
    final = fitter.evaluate(grid) if fitter.heldout is not None else {"step": fitter.step, "psnr": None}
    if not fitter.evaluations or fitter.evaluations[-1]["step"] != fitter.step:
        fitter.evaluations.append(final)
        said = watch.heldout(fitter.step, fitter.evaluations)
        if said:
            print(f"torchvol fit: warning: {said}", flush=True)
    empty = fitter.evaluate(fitter.empty_grid())["psnr"] if fitter.heldout is not None else None
    said = watch.final(fitter.step, final.get("psnr"), empty)
    if said:
        print(f"torchvol fit: warning: {said}", flush=True)
    save_checkpoint(checkpoint, fitter.state())
    physics = dataset.physics.to_json()
    grid.save(out / "grid.npz", metadata={"physics": physics, "config": asdict(config), "steps": fitter.step,
                                          "dataset": str(dataset.source)})
    from .export import write_grid_vol

    write_grid_vol(out / "grid.vol", grid)
    written = _write_images(fitter, grid, out)
    metrics = {
        "torchvol_version": __version__,
        "dataset": str(dataset.source),
        "heldout_split": dataset.heldout_split,
        "model": dataset.physics.model,
        "channels": fitter.channels,
        "grid_shape": list(grid.density.shape),
        "steps": fitter.step,
        "stopped_by_time": stopped_by_time,
        "resumed_from_step": resumed_from,
        "fitting_seconds": round(fitter.seconds, 3),
        "processes": group.world,
        "final": {key: value for key, value in final.items() if key != "psnr_per_view"},
        "empty_grid_psnr": empty,
        "warnings": watch.warnings,
        "plan": fitter.plan.to_dict(),
        "final_psnr_per_view": final.get("psnr_per_view"),
        "evaluations": [{key: value for key, value in e.items() if key != "psnr_per_view"}
                        for e in fitter.evaluations],
        "history": fitter.history,
        "config": asdict(config),
        "outputs": sorted(["grid.npz", "grid.vol", "metrics.json", "curves.png", CHECKPOINT_NAME] + written),
    }
    from .outputs import write_curves, write_metrics

    write_curves(out / "curves.png", fitter.history, fitter.evaluations)
    write_metrics(out / "metrics.json", metrics)
    return metrics


def _write_images(fitter: Fitter, grid: DenseGrid, out) -> List[str]:
    """heldout.png (held-out views with images) and turntable.gif; returns the names written."""
    from .outputs import HELDOUT_MAX_VIEWS, to_uint8, turntable_cameras, write_gif, write_heldout
    from ..core.rays import rays_from_pinhole

    written = []
    physics, step = fitter.physics, fitter.config.cell_step * float(grid.cell_size.min())
    heldout = fitter.heldout
    if heldout is not None and heldout.K is not None:
        shown = heldout.rays[:HELDOUT_MAX_VIEWS]
        fitted = torch.stack([render_views(grid, physics, rays.to(fitter.device), step).cpu() for rays in shown])
        write_heldout(out / "heldout.png", heldout.pixels[:HELDOUT_MAX_VIEWS], fitted)
        written.append("heldout.png")
    train = fitter.train
    size = tuple(train.pixels.shape[1:3]) if train.K is not None else None
    K, poses, h, w = turntable_cameras(physics.bounds, train.cam_to_world, train.K, size)
    rays = rays_from_pinhole(K.to(fitter.device), poses.to(fitter.device), h, w)
    frames = torch.stack([render_views(grid, physics, frame, step).cpu() for frame in rays])
    write_gif(out / "turntable.gif", to_uint8(frames))
    written.append("turntable.gif")
    return written
