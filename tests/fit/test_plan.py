"""What a fit decides before its first step (torchvol.fit.plan) and what it warns about (torchvol.fit.watch)."""
import json
import math

import pytest
import torch

from torchvol.fit import plan as plan_module
from torchvol.fit.dataset import load_dataset
from torchvol.fit.demo import write_demo_dataset
from torchvol.fit.fitting import CHECKPOINT_NAME, FitConfig, Fitter, fit, load_checkpoint, save_checkpoint
from torchvol.fit.plan import NEAR_BEST, Plan, make_plan, probe_learning_rate
from torchvol.fit.watch import HELDOUT_DROP, MIN_PATIENCE, Watch

pytest.importorskip("kornia")
pytest.importorskip("tqdm")
pytest.importorskip("matplotlib")

CPU = torch.device("cpu")
#: Small enough for tests: 8³ then 16³, 256 rays a step.
SMALL = dict(resolution=16, start_resolution=8, batch_rays=256, checkpoint_every=0)


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    folder = tmp_path_factory.mktemp("demo")
    write_demo_dataset(folder, views=12, image_size=24, truth_resolution=32)
    return load_dataset(folder)


def test_probe_keeps_the_largest_rate_near_the_best(demo):
    """Every candidate is scored on the same rays; the choice is the largest within NEAR_BEST of the
    best score, and a rate that sends the grid opaque (10 per step on the demo) scores far worse."""
    lr, probe, fields = probe_learning_rate(demo, FitConfig(**SMALL), CPU, fitter_class=Fitter)
    rates = [p["lr"] for p in probe]
    scores = {p["lr"]: p["score"] for p in probe}
    assert rates == sorted(rates) and set(plan_module.PROBE_RATES) <= set(rates)
    best = min(scores.values())
    assert lr == max(r for r in rates if scores[r] <= NEAR_BEST * best)
    assert scores[max(rates)] > 10 * best  # too large shows at once
    # the chosen run's fields after its steps, at the coarsest level (what the time plan starts from)
    assert fields["density"].shape == (8, 8, 8) and float(fields["density"].max()) > 0
    again, probe_again, _ = probe_learning_rate(demo, FitConfig(**SMALL), CPU, fitter_class=Fitter)
    assert again == lr and probe_again == probe  # deterministic (one thread)


def test_given_rate_and_steps_skip_the_plan(demo):
    plan = make_plan(demo, FitConfig(lr=0.5, steps=40, **SMALL), CPU, fitter_class=Fitter)
    assert (plan.lr, plan.steps, plan.probe, plan.seconds_per_step) == (0.5, 40, [], [])
    assert plan.eval_every == 10  # four evaluations in all
    assert make_plan(demo, FitConfig(lr=0.5, **SMALL), CPU, fitter_class=Fitter).steps == plan_module.DEFAULT_STEPS


def test_a_longer_budget_plans_more_steps(demo, monkeypatch):
    """Without --steps the schedule is sized to the budget: every level timed, the steps filling it.
    (A clock that moves 10 ms per reading: the machine's load must not decide a test.)"""
    ticks = iter(range(10**9))
    monkeypatch.setattr(plan_module.time, "perf_counter", lambda: 0.01 * next(ticks))
    short = make_plan(demo, FitConfig(lr=1.0, max_seconds=3.0, **SMALL), CPU, fitter_class=Fitter)
    long = make_plan(demo, FitConfig(lr=1.0, max_seconds=12.0, **SMALL), CPU, fitter_class=Fitter)
    assert len(short.seconds_per_step) == 2 and all(c > 0 for c in short.seconds_per_step)
    assert long.steps > short.steps, (short, long)
    mean_cost = 0.5 * short.seconds_per_step[0] + 0.5 * short.seconds_per_step[1]
    assert short.steps * mean_cost <= 3.0


def test_stretching_a_plan_keeps_the_decay_continuous_and_begun_levels():
    plan = Plan(lr=1.0, steps=1000, eval_every=250, seconds_per_step=[0.01, 0.02, 0.04])
    plan.begin(3)
    assert plan.starts == [0, 250, 500] and plan.progress(250) == 0.25
    plan.stretch(250, 2000, level=1)  # the first level ran twice as fast as timed
    assert plan.starts[:2] == [0, 250] and plan.steps == 2000
    assert plan.progress(250) == 0.25 and plan.progress(249) == pytest.approx(0.249)
    assert plan.progress(2000) == 1.0
    assert plan.progress(plan.starts[2]) == pytest.approx(0.5, abs=1e-3)  # the final level: the second half
    restored = Plan.from_dict(json.loads(json.dumps(plan.to_dict())))
    assert restored == plan and restored.progress(1234) == plan.progress(1234)


def test_replan_resizes_the_rest_to_the_time_left(demo):
    """At a level change the level just finished says how far off the timings were: twice as slow
    as timed leaves about half the steps for the rest (rank 0's clock; deterministic here)."""
    config = FitConfig(lr=1.0, max_seconds=100.0, **SMALL)
    plan = Plan(lr=1.0, steps=400, eval_every=100, seconds_per_step=[0.1, 0.2])
    fitter = Fitter(demo, config, CPU, plan=plan)
    assert plan.starts == [0, 200]
    fitter.step, fitter.level_started_seconds, fitter.seconds = 200, 0.0, 40.0  # 0.2 s a step, not 0.1
    assert plan_module.replan(fitter)
    # 60 s left at twice the timed 0.2 s a step: 0.9 * 60 / 0.4 = 135 more steps
    assert plan.steps == 200 + 135 and plan.starts == [0, 200] and plan.segments == [[0, 400], [200, 335]]
    assert not plan_module.replan(fitter)  # once per level change
    assert not plan_module.replan(Fitter(demo, FitConfig(lr=1.0, steps=400, **SMALL), CPU))  # --steps: never


@pytest.mark.slow
def test_a_planned_fit_fills_its_budget_and_resumes_its_own_plan(demo, tmp_path):
    """The plan is recorded in the checkpoint: a resumed fit continues it (no new probe, no new
    timing) and ends with the grid of the fit that was never stopped."""
    config = FitConfig(max_seconds=6.0, **SMALL)
    whole = Fitter(demo, config, CPU)  # probes and plans
    planned = whole.plan
    assert planned.probe and planned.seconds_per_step and whole.seconds == planned.seconds
    half = planned.steps // 2
    for _ in range(half):
        whole.train_step()
    save_checkpoint(tmp_path / CHECKPOINT_NAME, whole.state())
    while whole.step < planned.steps:
        whole.train_step()

    state = load_checkpoint(tmp_path / CHECKPOINT_NAME)
    assert Plan.from_dict(state["plan"]) == planned
    resumed = Fitter(demo, config, CPU, plan=Plan.from_dict(state["plan"]))
    resumed.restore(state)
    assert resumed.step == half
    while resumed.step < planned.steps:
        resumed.train_step()
    assert torch.equal(resumed.fields["density"], whole.fields["density"])

    # Through fit(): the resumed run takes the recorded plan (no new probe, no new timing); at a
    # level change still ahead of it, it resizes the rest from its own clock.
    metrics = fit(demo, config, tmp_path, resume=True, progress=False)
    assert metrics["resumed_from_step"] == half and metrics["plan"]["lr"] == planned.lr
    assert metrics["plan"]["segments"][0] == [0, planned.segments[0][1]]
    assert metrics["plan"]["seconds_per_step"] == planned.seconds_per_step
    assert metrics["steps"] == metrics["plan"]["steps"] or metrics["stopped_by_time"]
    written = json.loads((tmp_path / "metrics.json").read_text())
    assert written["plan"]["probe"] == planned.probe


@pytest.mark.slow
def test_a_planned_fit_uses_its_budget(demo, tmp_path):
    metrics = fit(demo, FitConfig(max_seconds=5.0, eval_every=0, **SMALL), tmp_path, progress=False)
    assert metrics["steps"] == metrics["plan"]["steps"] or metrics["stopped_by_time"]
    assert metrics["fitting_seconds"] >= metrics["plan"]["seconds"]
    assert metrics["plan"]["segments"][0][0] == 0 and len(metrics["plan"]["segments"]) <= 2  # <= one replan


def test_watch_warns_once_when_the_loss_rises_for_long():
    watch = Watch(steps=100)
    for step in range(1, 21):
        assert watch.loss(step, 1.0) is None
    said = [watch.loss(step, 10.0) for step in range(21, 21 + 3 * MIN_PATIENCE)]
    messages = [m for m in said if m]
    assert len(messages) == 1 and "risen" in messages[0]
    assert [w["kind"] for w in watch.warnings] == ["loss_rising"]


def test_watch_tells_a_recovering_bump_from_a_stuck_fit():
    """A loss that jumps and comes back down (a finer level's first steps) is no warning; one that
    jumps and stays up is."""
    recovering, stuck = Watch(steps=1000), Watch(steps=1000)
    for step in range(1, 301):
        bump = 1.0 if step < 100 else 20.0 * 0.98 ** (step - 100) + 1.0
        assert recovering.loss(step, bump) is None
        stuck.loss(step, 1.0 if step < 100 else 20.0)
    assert recovering.warnings == [] and [w["kind"] for w in stuck.warnings] == ["loss_rising"]


def test_watch_forgives_a_new_level_and_noise():
    watch = Watch(steps=1000)
    for step in range(1, 200):  # noisy but flat: never a warning
        assert watch.loss(step, 1.0 + 0.5 * math.sin(step)) is None
    for step in range(200, 240):  # a new level starts higher: its own reference
        assert watch.loss(step, 5.0, level=1) is None
    assert watch.warnings == []
    assert watch.loss(300, float("nan"), level=1) is None


def test_watch_warns_when_the_heldout_psnr_falls_or_ends_below_empty():
    watch = Watch(steps=10)
    evaluations = [{"step": 1, "psnr": 30.0}, {"step": 2, "psnr": 30.0 - HELDOUT_DROP + 0.1}]
    assert watch.heldout(2, evaluations) is None
    evaluations.append({"step": 3, "psnr": 30.0 - HELDOUT_DROP - 0.1})
    assert "fell" in watch.heldout(3, evaluations)
    assert watch.final(10, 12.0, 11.0) is None
    assert "no better than an empty grid" in watch.final(10, 10.0, 11.0)
    restored = Watch.from_dict(json.loads(json.dumps(watch.to_dict())))
    assert restored == watch
