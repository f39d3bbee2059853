"""What a fit decides before its first step: its learning rate and, given only a time budget, its length.

**The learning rate is measured, not assumed.** The right Adam step for a density grid depends
on what the images are made of — the same density scale wants ~1 per step for an absorbing
volume and ~0.3 for a lit, scattering one, where larger first steps grow walls of density on the
faces the light and cameras see, which the fit never removes — so a constant default holds only
on the data it was tuned on. :func:`probe_learning_rate` runs the fit's first ``PROBE_STEPS``
steps at the coarsest level (cheap: a few seconds) once per candidate rate, a factor √10 apart,
all on the same ray batches, and scores each by the squared error of a fixed batch of
``PROBE_RAYS`` training rays. A rate too large shows at once (a grid gone opaque or into walls
scores 10–100× worse); the best short-run rate is a little smaller than the best rate for the
whole fit (the decay tames a larger one later), so the probe keeps the *largest* candidate
whose score is within ``NEAR_BEST`` of the best. The candidates extend beyond ``PROBE_RATES``
while the best is at an end. Only training rays are used: the held-out views only score.

**A time budget is a plan.** With ``max_seconds`` and no ``steps``, :func:`plan_steps` times a few
steps at every level (the median of five, on the probe's grid resampled) and picks the number of steps whose
schedule — levels, decay, evaluations — fills ``BUDGET_SHARE`` of the budget, so a longer budget
gives a longer, better fit rather than an early stop. Timings of a few steps on a machine shared
with other work are rough (seen here: off by up to 2× either way), so at every level change the
fit plans again (:func:`replan`): the level just finished tells how far off the timings were,
and the rest of the schedule is resized to the time left — the later levels and the learning
rate's decay stretched or shrunk to it, without a jump. The plan (:class:`Plan`), with every such
decision, is stored in the checkpoint: a resumed fit continues the plan it made instead of timing
again, and so takes the same steps as one never stopped.
"""
import math
import statistics
import time
from dataclasses import asdict, dataclass, field, replace
from typing import TYPE_CHECKING, Dict, List, Optional, Type

import torch

if TYPE_CHECKING:  # pragma: no cover
    from .dataset import Dataset
    from .distributed import ProcessGroup
    from .fitting import FitConfig, Fitter

__all__ = ["Plan", "make_plan", "describe_plan", "replan", "level_fractions", "probe_learning_rate", "plan_steps", "PROBE_RATES"]

#: The candidate learning rates, in density per step (√10 apart); extended while the best is at an end.
PROBE_RATES = (0.03, 0.1, 0.3, 1.0, 3.0)
#: Steps per candidate, at the coarsest level, constant rate.
PROBE_STEPS = 60
#: Training rays of the fixed batch that scores the candidates.
PROBE_RAYS = 8192
#: The largest candidate whose score is at most this times the best one's is chosen.
NEAR_BEST = 2.0
#: The probe extends its candidates no further than these rates.
RATE_LIMITS = (1e-4, 100.0)
#: Steps with the full default schedule when there is neither ``steps`` nor a time budget.
DEFAULT_STEPS = 1000
#: The share of a time budget the planned steps should fill (step costs drift as the grid fills).
BUDGET_SHARE = 0.9
#: Steps per level for the time plan: the median of TIMED_STEPS after UNTIMED_STEPS.
UNTIMED_STEPS, TIMED_STEPS = 2, 5
#: Held-out evaluations per fit (the last at the end) when ``eval_every`` is not given.
EVALUATIONS = 4


@dataclass
class Plan:
    """The decided schedule of a fit.

    Attributes:
        lr: the initial learning rate (density per step).
        steps: optimiser steps in all.
        eval_every: held-out evaluation every this many steps (0: at the end only).
        probe: what the probe measured, ``[{"lr": ..., "score": ...}, ...]`` (empty when ``lr`` was given).
        seconds_per_step: the timed cost of a step per level (empty when ``steps`` was given).
        seconds: the time the planning took (counted as fitting time).
        starts: the step at which each level begins (:meth:`begin` fills it).
        segments: ``[step, steps]``: from ``step`` on the fit is ``steps`` long; the first is
            ``[0, steps]``, each replan adds one (:func:`replan`).
    """

    lr: float
    steps: int
    eval_every: int
    probe: List[Dict[str, float]] = field(default_factory=list)
    seconds_per_step: List[float] = field(default_factory=list)
    seconds: float = 0.0
    starts: List[int] = field(default_factory=list)
    segments: List[List[int]] = field(default_factory=list)

    @property
    def timed(self) -> bool:
        """Whether the length was planned from a time budget (and is planned again at level changes)."""
        return bool(self.seconds_per_step)

    def begin(self, levels: int) -> None:
        """Lay out ``levels`` levels over ``steps`` (once; a restored plan keeps its layout)."""
        if not self.segments:
            self.segments = [[0, self.steps]]
            self.starts = [round(fraction * self.steps) for fraction in level_fractions(levels)]

    def progress(self, step: int) -> float:
        """How far through the schedule ``step`` is, 0 to 1 (``step / steps`` until a replan)."""
        done, start, total = 0.0, 0, self.segments[0][1]
        for at, steps in self.segments[1:]:
            if at > step:
                break
            done += (1.0 - done) * (at - start) / max(total - start, 1)
            start, total = at, steps
        return min(1.0, done + (1.0 - done) * (step - start) / max(total - start, 1))

    def stretch(self, step: int, steps: int, level: int) -> None:
        """From ``step`` (where ``level`` begins) on, the fit is ``steps`` long: the later levels
        and the rest of the decay are laid out anew over the steps left."""
        done = self.progress(step)
        self.segments.append([step, steps])
        fractions = level_fractions(len(self.starts))
        for later in range(level + 1, len(self.starts)):
            self.starts[later] = step + max(1, round((fractions[later] - done) / (1.0 - done) * (steps - step)))
        self.steps = steps

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, value: dict) -> "Plan":
        return cls(**value)


def level_fractions(levels: int) -> List[float]:
    """Where each level begins, as a fraction of the schedule: the coarse levels share the first half."""
    return [0.0] if levels == 1 else [0.5 * level / (levels - 1) for level in range(levels)]


def replan(fitter) -> bool:
    """At the first step of a level of a time-planned fit, resize the rest of the schedule to the
    time left (see the module); returns whether it did. Rank 0's clock decides for all."""
    plan, config, level = fitter.plan, fitter.config, fitter.level
    step = fitter.step
    if (not plan.timed or config.max_seconds is None or level == 0 or step != plan.starts[level]
            or any(at == step for at, _ in plan.segments)):
        return False
    finished = plan.starts[level] - plan.starts[level - 1]
    actual = (fitter.seconds - fitter.level_started_seconds) / max(finished, 1)
    correction = actual / plan.seconds_per_step[level - 1]
    fractions = level_fractions(len(plan.starts)) + [1.0]
    done = plan.progress(step)
    mean_cost = sum((fractions[j + 1] - max(fractions[j], done)) / (1.0 - done) * plan.seconds_per_step[j]
                    for j in range(level, len(plan.starts))) * correction
    left = config.max_seconds - fitter.seconds
    steps = step + max(len(plan.starts) - level, int(BUDGET_SHARE * left / mean_cost))
    group = fitter.group  # rank 0's plan is every rank's
    steps = int(group.sum(torch.tensor([float(steps if group.is_writer else 0)], device=fitter.device)))
    plan.stretch(step, steps, level)
    return True


def _score(fitter, index: torch.Tensor) -> float:
    """Mean squared error of the training rays ``index`` (this rank's share), summed over ranks."""
    group = fitter.group
    mine = group.slice(index).to(fitter.device)
    with torch.no_grad():
        predicted = fitter.predict(fitter.train_rays[mine])
        total = (predicted - fitter.train_pixels[mine]).square().sum().reshape(1)
    value = float(group.sum(total)) / (index.numel() * fitter.channels)
    return value if math.isfinite(value) else math.inf


def _probe_config(config: "FitConfig", lr: float) -> "FitConfig":
    """The settings of one probe run: the coarsest level only, ``lr`` held constant."""
    return replace(config, lr=lr, steps=PROBE_STEPS, resolution=min(config.start_resolution, config.resolution),
                   lr_decay=1.0, max_seconds=None, eval_every=0, checkpoint_every=0)


def probe_learning_rate(dataset: "Dataset", config: "FitConfig", device: torch.device,
                        group: Optional["ProcessGroup"] = None, *, fitter_class: Type["Fitter"]):
    """Choose the initial learning rate by short runs at the coarsest level (see the module), each a
    ``fitter_class`` (:class:`~torchvol.fit.fitting.Fitter`, whose construction plans with this).

    Returns:
        ``(lr, probe, fields)``: the chosen rate, every candidate's ``{"lr", "score"}`` in
        increasing ``lr``, and the chosen candidate's fields after its probe steps (they stand
        in for an early fit when the steps are timed).
    """
    scores: Dict[float, float] = {}
    fields = {}  # lr -> the candidate's fields after its steps (only these are kept)
    count = None

    def run(lr: float) -> float:
        nonlocal count
        probe = _probe_config(config, lr)
        fitter = fitter_class(dataset, probe, device, group, plan=Plan(lr=lr, steps=PROBE_STEPS, eval_every=0))
        if count is None:
            count = fitter.train_pixels.shape[0]
        index = torch.randint(count, (min(PROBE_RAYS, count),), generator=torch.Generator().manual_seed(config.seed + 1))
        try:
            for _ in range(PROBE_STEPS):
                fitter.train_step()
            score = _score(fitter, index)
        except FloatingPointError:  # the loss became inf or NaN: too large a rate
            score = math.inf
        scores[lr] = score
        fields[lr] = {name: value.detach() for name, value in fitter.fields.items()}
        return score

    for lr in PROBE_RATES:
        run(lr)
    # Extend while the best candidate is at an end (and, upwards, while larger rates stay near it).
    while True:
        rates = sorted(scores)
        best = min(rates, key=lambda r: scores[r])
        if best == rates[0] and rates[0] / math.sqrt(10) >= RATE_LIMITS[0] and math.isfinite(scores[best]):
            run(rates[0] / math.sqrt(10))
        elif scores[rates[-1]] <= NEAR_BEST * scores[best] and rates[-1] * math.sqrt(10) <= RATE_LIMITS[1]:
            run(rates[-1] * math.sqrt(10))
        else:
            break
    rates = sorted(scores)
    best = min(scores.values())
    if not math.isfinite(best):
        raise FloatingPointError(f"every learning rate from {rates[0]:g} to {rates[-1]:g} made the loss "
                                 "inf or NaN in the first steps; check the data, or give --lr")
    chosen = max(r for r in rates if scores[r] <= NEAR_BEST * best)
    probe = [{"lr": round(r, 6), "score": scores[r]} for r in rates]
    return chosen, probe, fields[chosen]


def plan_steps(dataset: "Dataset", config: "FitConfig", lr: float, seconds_left: float, device: torch.device,
               group: Optional["ProcessGroup"] = None, start=None, *, fitter_class: Type["Fitter"]) -> tuple:
    """The number of steps whose schedule fills ``BUDGET_SHARE`` of ``seconds_left`` of fitting
    (less the time of the timing itself).

    Times ``TIMED_STEPS`` steps per level of a throwaway fit from ``start`` (fields at the
    coarsest level, e.g. the probe's, else a fresh fit's), resampled to each level.

    Returns:
        ``(steps, seconds_per_step)``: steps (at least one per level) and the timed cost per level.
    """
    started = time.perf_counter()
    timer = fitter_class(dataset, replace(config, lr=lr, steps=DEFAULT_STEPS, max_seconds=None), device, group,
                   plan=Plan(lr=lr, steps=DEFAULT_STEPS, eval_every=0))
    if start is not None:
        with torch.no_grad():
            for name, value in start.items():
                timer.fields[name].copy_(value.detach())
    costs = []
    for level, shape in enumerate(timer.shapes):
        timer.step = timer.plan.starts[level]  # the level's first step (the fit resizes to the level of its step)
        timer.resize(shape)
        times = []
        for _ in range(UNTIMED_STEPS + TIMED_STEPS):  # the first ones allocate for the new size
            started = time.perf_counter()
            timer.train_step()
            times.append(time.perf_counter() - started)
        elapsed = statistics.median(times[UNTIMED_STEPS:])
        # rank 0's clock decides for all (the ranks must agree on the plan)
        costs.append(float(timer.group.sum(torch.tensor([elapsed if timer.group.is_writer else 0.0]))))
    levels = len(costs)
    # The schedule's mix of levels (level_fractions): the coarse levels share the first half evenly.
    mean_cost = costs[0] if levels == 1 else 0.5 * sum(costs[:-1]) / (levels - 1) + 0.5 * costs[-1]
    seconds_left -= time.perf_counter() - started
    steps = max(levels, int(BUDGET_SHARE * seconds_left / mean_cost))
    group = timer.group  # rank 0's plan is every rank's
    steps = int(group.sum(torch.tensor([float(steps if group.is_writer else 0)], device=timer.device)))
    return steps, costs


def make_plan(dataset: "Dataset", config: "FitConfig", device: torch.device,
              group: Optional["ProcessGroup"] = None, *, fitter_class: Type["Fitter"]) -> Plan:
    """The :class:`Plan` of a fit: ``config.lr`` or the probe's, ``config.steps`` or the budget's; the
    probe's and the timing's short fits are ``fitter_class``'s."""
    started = time.perf_counter()
    probe, start = [], None
    lr = config.lr
    if lr is None:
        lr, probe, start = probe_learning_rate(dataset, config, device, group, fitter_class=fitter_class)
    costs: List[float] = []
    steps = config.steps
    if steps is None:
        if config.max_seconds is None:
            steps = DEFAULT_STEPS
        else:
            steps, costs = plan_steps(dataset, config, lr, config.max_seconds - (time.perf_counter() - started),
                                      device, group, start, fitter_class=fitter_class)
    eval_every = config.eval_every if config.eval_every is not None else max(1, math.ceil(steps / EVALUATIONS))
    return Plan(lr=lr, steps=steps, eval_every=eval_every, probe=probe, seconds_per_step=costs,
                seconds=time.perf_counter() - started)


def describe_plan(plan: Plan) -> str:
    """One line for the log: the probe's choice and the planned length."""
    parts = []
    if plan.probe:
        scores = ", ".join(f"{p['lr']:g}: {p['score']:.3g}" for p in plan.probe)
        parts.append(f"learning rate {plan.lr:g} (probe, squared error after {PROBE_STEPS} steps: {scores})")
    if plan.seconds_per_step:
        costs = ", ".join(f"{1000 * c:.0f}" for c in plan.seconds_per_step)
        parts.append(f"{plan.steps} steps planned (ms per step by level: {costs})")
    parts.append(f"planning took {plan.seconds:.1f} s")
    return "plan: " + "; ".join(parts)
