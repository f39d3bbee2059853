"""`torchvol fit`: fitting from an all-zero grid, the schedule, outputs, checkpoints, resume, processes."""
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

import torchvol as tv
from torchvol.fit.dataset import load_dataset
from torchvol.fit.demo import write_demo_dataset
from torchvol.ops.total_variation import total_variation_3d_backward_torch, total_variation_3d_torch
from torchvol.fit.fitting import (
    CHECKPOINT_NAME, FitConfig, Fitter, fit, grid_shape, level_resolutions, level_starts, load_checkpoint,
    save_checkpoint, total_variation_3d,
)

pytest.importorskip("kornia")
pytest.importorskip("imageio")
pytest.importorskip("tqdm")
pytest.importorskip("matplotlib")

ROOT = Path(__file__).resolve().parents[2]
#: A fit small enough for tests: 24² images of 8 views, 16³ at the end.
TINY = ["--resolution", "16", "--start-resolution", "8", "--batch-rays", "512", "--threads", "1", "--quiet"]


@pytest.fixture(scope="module")
def demo(tmp_path_factory) -> Path:
    """The built-in demo at 24² pixels and 8 views (two of them test views)."""
    folder = tmp_path_factory.mktemp("demo")
    write_demo_dataset(folder, views=12, image_size=24, truth_resolution=32)
    return folder


def run_command(*args, check=True, **kwargs) -> subprocess.CompletedProcess:
    """``python -m torchvol ARGS`` in a fresh process (the command a user types)."""
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONPATH=str(ROOT))
    result = subprocess.run([sys.executable, "-m", "torchvol", *map(str, args)], capture_output=True, text=True,
                            env=env, **kwargs)
    if check and result.returncode != 0:
        raise AssertionError(f"torchvol {' '.join(map(str, args))} failed:\n{result.stdout}\n{result.stderr}")
    return result


def test_schedule_levels_and_shapes():
    """Coarse to fine doubles up to the final size, the coarse levels share the first half of the
    steps, and a non-cubic box gets cells as near to cubes as whole numbers allow."""
    assert level_resolutions(16, 64) == [16, 32, 64]
    assert level_resolutions(16, 16) == [16]
    assert level_resolutions(32, 16) == [16]
    assert level_starts(3, 1000) == [0, 250, 500]
    assert level_starts(1, 1000) == [0]
    assert grid_shape(torch.tensor([[-1.0, -1, -1], [1, 1, 1]]), 24) == (24, 24, 24)
    assert grid_shape(torch.tensor([[0.0, 0, 0], [3, 1.5, 1]]), 30) == (10, 15, 30)


def test_config_rejects_bad_settings():
    with pytest.raises(ValueError, match="steps must be an integer >= 1"):
        FitConfig(steps=0).check()
    with pytest.raises(ValueError, match="lr must be finite and > 0"):
        FitConfig(lr=-1.0).check()
    with pytest.raises(ValueError, match="lr must be finite and > 0"):
        FitConfig(lr=float("inf")).check()
    with pytest.raises(ValueError, match="tv_weight must be finite and >= 0"):
        FitConfig(tv_weight=float("nan")).check()
    with pytest.raises(ValueError, match="max_seconds must be > 0"):
        FitConfig(max_seconds=0.0).check()


@pytest.mark.slow
def test_fit_from_all_zero_grid_writes_every_output(demo, tmp_path):
    """From exactly zero density (every coarse cell empty: skipping acts everywhere) the fit must
    move: the gradient through skipped stretches is the full march's. Checks every output."""
    dataset = load_dataset(demo)
    config = FitConfig(resolution=16, start_resolution=8, steps=80, batch_rays=1024, eval_every=40,
                       checkpoint_every=40)
    fitter = Fitter(dataset, config, torch.device("cpu"))
    assert float(fitter.fields["density"].detach().abs().max()) == 0.0
    initial = fitter.evaluate()["psnr"]
    metrics = fit(dataset, config, tmp_path, progress=False)
    final = metrics["final"]["psnr"]
    assert final > initial + 8.0, (initial, final)
    assert 0.0 < metrics["final"]["ssim"] <= 1.0
    for name in ("grid.npz", "grid.vol", "metrics.json", "curves.png", "heldout.png", "turntable.gif", CHECKPOINT_NAME):
        assert (tmp_path / name).stat().st_size > 0, name
    grid = tv.DenseGrid.load(tmp_path / "grid.npz")
    assert grid.density.shape == (16, 16, 16) and float(grid.density.min()) >= 0.0
    metadata = tv.DenseGrid.load_metadata(tmp_path / "grid.npz")
    assert metadata["physics"]["model"] == "absorption" and metadata["torchvol_version"] == tv.__version__
    from torchvol.fit.export import read_mitsuba_vol

    volume, box = read_mitsuba_vol(tmp_path / "grid.vol")  # what Mitsuba reads (tests/fit/test_export.py)
    assert np.array_equal(volume[0], grid.density.numpy()) and np.array_equal(box, grid.bounds.numpy())
    written = json.loads((tmp_path / "metrics.json").read_text())
    assert [e["step"] for e in written["evaluations"]] == [40, 80]
    assert written["steps"] == 80 and not written["stopped_by_time"]
    assert not list(tmp_path.glob(".*.tmp")), "a temporary file was left behind"


def test_upsampling_carries_the_optimiser_state(demo):
    """At a level change the fields and Adam's moments are resampled, not reset: the moments keep
    their step count and are rescaled to the finer cells (a fine cell collects 1/8 of its coarse
    cell's gradient: without the rescaling the coarse second moment throttles the fine level)."""
    dataset = load_dataset(demo)
    fitter = Fitter(dataset, FitConfig(resolution=16, start_resolution=8, steps=4, batch_rays=256), torch.device("cpu"))
    fitter.train_step()
    fitter.train_step()
    assert fitter.fields["density"].shape == (8, 8, 8)
    moments = fitter.optimizer.state[fitter.fields["density"]]["exp_avg_sq"].clone()
    fitter.train_step()  # step 2 starts the second level (starts [0, 2])
    density = fitter.fields["density"]
    assert density.shape == (16, 16, 16)
    state = fitter.optimizer.state[density]
    assert int(state["step"]) == 3
    assert torch.allclose(state["exp_avg_sq"].mean(), moments.mean() / 64, rtol=0.3)


def test_softplus_parametrisation_fits_from_a_constant(demo, tmp_path):
    """The softplus choice starts from density 0.05 (it cannot start at 0) and fits too."""
    dataset = load_dataset(demo)
    config = FitConfig(resolution=16, start_resolution=8, steps=60, batch_rays=1024, eval_every=0,
                       checkpoint_every=0, parametrisation="softplus", lr=0.3, lr_decay=0.1)
    fitter = Fitter(dataset, config, torch.device("cpu"))
    assert torch.allclose(fitter.grid().density, torch.tensor(0.05))
    initial = fitter.evaluate()["psnr"]
    assert fit(dataset, config, tmp_path, progress=False)["final"]["psnr"] > initial + 8.0
    with pytest.raises(ValueError, match="init_density must be > 0 with softplus"):
        FitConfig(parametrisation="softplus", init_density=0.0).check()


def test_max_seconds_stops_and_writes_outputs(demo, tmp_path):
    dataset = load_dataset(demo)
    config = FitConfig(resolution=16, start_resolution=8, steps=100000, batch_rays=256, max_seconds=1.0, lr=1.0,
                       eval_every=0, checkpoint_every=0)
    metrics = fit(dataset, config, tmp_path, progress=False)
    assert metrics["stopped_by_time"] and 0 < metrics["steps"] < 100000
    assert 1.0 <= metrics["fitting_seconds"] < 5.0
    assert tv.DenseGrid.load(tmp_path / "grid.npz").density.shape == (16, 16, 16)  # final size even if stopped early
    assert (tmp_path / "turntable.gif").exists() and (tmp_path / "heldout.png").exists()


@pytest.mark.parametrize("model", ["emission", "emission_color", "single_scattering"])
def test_other_models_fit_from_zero(tmp_path, model):
    """Emission (density + RGB emission from zero, both emission modes) and single scattering
    (density from zero, with a fitted albedo) fit images rendered by torchvol from a known grid."""
    emission_mode = "color" if model == "emission_color" else "source"
    model = "emission" if model == "emission_color" else model
    from torchvol.fit.dataset import physics_from_json, write_dataset
    from torchvol.fit.demo import procedural_density, ring_cameras

    density = procedural_density(16)
    physics_json = {"bounds": [[-1, -1, -1], [1, 1, 1]], "model": model}
    if model == "emission":
        physics_json["emission_mode"] = emission_mode
        emission = torch.stack([density * 0.2, density.flip(0) * 0.1, torch.full_like(density, 0.05)])
        if emission_mode == "color":
            emission = emission / emission.max()  # a colour in [0, 1]
        truth = tv.DenseGrid(density, physics_json["bounds"], emission=emission, emission_mode=emission_mode)
    else:
        physics_json.update(fit_albedo=True, lights=[{"type": "directional", "direction": [0.3, 0.2, -1],
                                                      "irradiance": 2.0}], phase={"type": "henyey_greenstein", "g": 0.3})
        truth = tv.DenseGrid(density, physics_json["bounds"], albedo=0.7)
    physics = physics_from_json(physics_json, channels=3 if model == "emission" else 1)
    K, poses = ring_cameras(8, 20)
    rays = tv.rays_from_pinhole(K, poses, 20, 20)
    images = tv.fit.fitting.render_views(truth, physics, rays, 0.03).clamp(0, 1)
    folder = tmp_path / "data"
    write_dataset(folder, {"train": (K[1:], poses[1:], images[1:]), "test": (K[:1], poses[:1], images[:1])}, physics)
    dataset = load_dataset(folder)
    assert dataset.physics.model == model
    # These dim images (peak 0.07) want smaller steps than the demo's default lr of 1 per step.
    config = FitConfig(resolution=16, start_resolution=8, steps=60, batch_rays=1024, eval_every=0,
                       checkpoint_every=0, lr=1.0 if model == "emission" else 0.3)
    fitter = Fitter(dataset, config, torch.device("cpu"))
    initial = fitter.evaluate()["psnr"]
    metrics = fit(dataset, config, tmp_path / "out", progress=False)
    assert metrics["final"]["psnr"] > initial + 3.0, (initial, metrics["final"]["psnr"])
    grid = tv.DenseGrid.load(tmp_path / "out" / "grid.npz")
    if model == "emission":
        assert grid.emission.shape == (3, 16, 16, 16) and float(grid.emission.max()) > 0
        assert grid.emission_mode == emission_mode
    else:
        assert grid.albedo.shape == (1, 16, 16, 16)
        assert 0.0 <= float(grid.albedo.min()) and float(grid.albedo.max()) <= 1.0


def grid_of(folder: Path) -> np.ndarray:
    with np.load(folder / "grid.npz") as data:
        return data["density"]


@pytest.mark.slow
def test_resume_after_sigkill_matches_an_uninterrupted_fit(demo, tmp_path):
    """A fit killed with SIGKILL after a checkpoint and resumed with --resume ends with the same grid,
    bitwise (one thread, CPU), as a fit that was never stopped: everything that decides a step
    (fields, Adam state, the batch generator, the step, the schedule) is in the checkpoint."""
    args = ["fit", demo, *TINY, "--steps", "60", "--checkpoint-every", "10", "--eval-every", "0"]
    run_command(*args, "--out", tmp_path / "whole")

    out = tmp_path / "killed"
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONPATH=str(ROOT))
    process = subprocess.Popen([sys.executable, "-m", "torchvol", *map(str, args), "--out", str(out)],
                               stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env)
    checkpoint, deadline = out / CHECKPOINT_NAME, time.time() + 120
    while time.time() < deadline and process.poll() is None:
        if checkpoint.exists() and load_checkpoint(checkpoint)["step"] >= 20:
            break
        time.sleep(0.05)
    assert process.poll() is None, "the fit ended before it could be killed: make it longer"
    process.send_signal(signal.SIGKILL)
    process.wait()
    killed_at = load_checkpoint(checkpoint)["step"]
    assert 20 <= killed_at < 60 and not (out / "grid.npz").exists()

    result = run_command(*args, "--out", out, "--resume")
    assert "60 steps" in result.stdout
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["resumed_from_step"] == killed_at
    assert np.array_equal(grid_of(out), grid_of(tmp_path / "whole"))


@pytest.mark.slow
def test_a_kill_during_a_checkpoint_write_leaves_a_readable_checkpoint(tmp_path):
    """SIGKILL at random moments of a process that rewrites a 40 MB checkpoint in a loop: the
    checkpoint file is always the last complete one (written to a temporary, then renamed). The
    temporaries a kill leaves behind show that kills did land in the middle of writes."""
    path = tmp_path / CHECKPOINT_NAME
    save_checkpoint(path, {"step": -1, "fields": {"density": torch.full((1,), -1.0)}})
    writer = (
        "import sys, torch\n"
        "from torchvol.fit.fitting import save_checkpoint\n"
        "step = 0\n"
        "while True:\n"
        "    save_checkpoint(sys.argv[1], {'step': step, 'fields': {'density': torch.full((10_000_000,), float(step))}})\n"
        "    step += 1\n"
    )
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    generator = np.random.default_rng(0)
    steps = []
    for attempt in range(12):  # at least 4 kills, and until one landed mid-write
        if attempt >= 4 and list(tmp_path.glob(f".{CHECKPOINT_NAME}.*.tmp")):
            break
        before, deadline = path.stat().st_mtime_ns, time.time() + 60
        process = subprocess.Popen([sys.executable, "-c", writer, str(path)], env=env)
        while path.stat().st_mtime_ns == before and time.time() < deadline:  # until a write completed
            time.sleep(0.01)
        time.sleep(generator.uniform(0.0, 0.4))  # then a random moment of the following writes
        process.send_signal(signal.SIGKILL)
        process.wait()
        state = load_checkpoint(path)
        assert float(state["fields"]["density"][-1]) == state["step"]
        assert state["fields"]["density"].numel() in (1, 10_000_000)
        steps.append(state["step"])
    assert max(steps) >= 0, "the writer never finished a checkpoint: the test proves nothing"
    assert list(tmp_path.glob(f".{CHECKPOINT_NAME}.*.tmp")), "no kill landed during a write"


@pytest.mark.slow
def test_resume_refuses_a_checkpoint_of_other_settings(demo, tmp_path):
    run_command("fit", demo, *TINY, "--steps", "4", "--eval-every", "0", "--out", tmp_path)
    result = run_command("fit", demo, *TINY, "--steps", "4", "--lr", "0.01", "--resume", "--out", tmp_path,
                         check=False)
    assert result.returncode != 0 and "lr None (now 0.01)" in result.stderr


@pytest.mark.slow
def test_resume_refuses_other_data_and_unreadable_checkpoints(demo, tmp_path):
    """A checkpoint of a fit to other data (here: the same images over another background) is
    refused, naming what differs; a file that is not a checkpoint is one line, not a traceback."""
    run_command("fit", demo, *TINY, "--steps", "4", "--eval-every", "0", "--out", tmp_path)
    transforms = json.loads((demo / "transforms_train.json").read_text())
    other = tmp_path / "other"
    shutil.copytree(demo, other)
    transforms["torchvol"]["background"] = [0.5, 0.5, 0.5]
    (other / "transforms_train.json").write_text(json.dumps(transforms))
    result = run_command("fit", other, *TINY, "--steps", "4", "--resume", "--out", tmp_path, check=False)
    assert result.returncode != 0 and "fit of other data" in result.stderr
    (tmp_path / CHECKPOINT_NAME).write_bytes(b"not a checkpoint")
    result = run_command("fit", demo, *TINY, "--steps", "4", "--resume", "--out", tmp_path, check=False)
    assert result.returncode != 0 and "not a readable torchvol checkpoint" in result.stderr
    assert "Traceback" not in result.stderr


def test_rays_dataset_with_five_channels_writes_every_output(tmp_path):
    """An .npz of rays (no cameras) with C = 5: held-out rays are every 8th, the turntable frames
    the box, and images of five channels are shown as grey; the settings are checked at the end."""
    generator = torch.Generator().manual_seed(0)
    origins = torch.randn(400, 3, generator=generator) * 0.2 + torch.tensor([0.0, 0.0, -3.0])
    directions = torch.nn.functional.normalize(torch.tensor([0.0, 0.0, 1.0]) + 0.1 * torch.randn(400, 3, generator=generator), dim=1)
    pixels = torch.rand(400, 5, generator=generator) * 0.5
    np.savez(tmp_path / "rays.npz", origins=origins.numpy(), directions=directions.numpy(), pixels=pixels.numpy())
    (tmp_path / "rays.json").write_text(json.dumps({"model": "emission", "bounds": [[-1, -1, -1], [1, 1, 1]]}))
    dataset = load_dataset(tmp_path / "rays.npz")
    config = FitConfig(resolution=8, start_resolution=8, steps=5, batch_rays=64, eval_every=0, checkpoint_every=0)
    metrics = fit(dataset, config, tmp_path / "out", progress=False)
    assert metrics["heldout_split"] == "none" and metrics["final"]["ssim"] is None
    assert (tmp_path / "out" / "turntable.gif").stat().st_size > 0 and not (tmp_path / "out" / "heldout.png").exists()


def test_a_non_finite_loss_stops_the_fit_with_a_message(demo, monkeypatch):
    """A loss that is NaN (here a render patched to return NaN) stops the fit at that step with a
    FloatingPointError saying what to change, instead of writing NaN grids and checkpoints."""
    import torchvol.fit.fitting as fitting

    fitter = Fitter(load_dataset(demo), FitConfig(resolution=8, start_resolution=8, steps=3, batch_rays=64),
                    torch.device("cpu"))
    monkeypatch.setattr(fitting, "_render", lambda grid, physics, rays, step, cell: torch.full(
        (rays.shape[0], 3), float("nan")) + 0 * grid.density.sum())
    with pytest.raises(FloatingPointError, match="the loss became nan at step 1: lower --lr"):
        fitter.train_step()


@pytest.mark.slow
@pytest.mark.parametrize("grid", ["tiny", "128"])
def test_two_processes_fit_the_same_grid_as_one(demo, tmp_path, grid):
    """torchrun with 2 gloo processes, each rendering half of every global batch, ends with the grid
    of one process with the same global batch (the summed gradient is the same up to the order
    of the sums), and only rank 0 writes. At 128³ with 512 rays a step the gradients are sparse
    and travel as (index, value) pairs (tests/fit/test_distributed.py); on the tiny grid, dense."""
    size = TINY + ["--steps", "20"] if grid == "tiny" else [
        "--resolution", "128", "--start-resolution", "128", "--batch-rays", "512", "--threads", "1", "--quiet",
        "--steps", "4", "--lr", "0.3"]
    args = ["fit", demo, *size, "--eval-every", "0", "--checkpoint-every", "0"]
    run_command(*args, "--out", tmp_path / "one")
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONPATH=str(ROOT))
    result = subprocess.run(
        [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2", "-m", "torchvol",
         *map(str, args), "--out", str(tmp_path / "two")], capture_output=True, text=True, env=env, timeout=300,
    )
    assert result.returncode == 0, result.stdout + result.stderr
    assert "2 process(es)" in result.stdout
    one, two = grid_of(tmp_path / "one"), grid_of(tmp_path / "two")
    assert np.abs(one - two).max() <= 1e-4 * np.abs(one).max(), np.abs(one - two).max()
    assert json.loads((tmp_path / "two" / "metrics.json").read_text())["processes"] == 2


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("shape", [(5, 6, 7), (2, 3, 4, 5), (2, 2, 2), (1, 4, 5), (3, 1, 1)])
def test_total_variation_is_the_plain_expression_with_its_gradient(shape, dtype):
    """The TV prior (the C++ op where the extension is loaded) is the plain slice expression: its
    value up to rounding (an axis of one cell adds nothing, where the expression's empty mean is
    NaN), its gradient bitwise the twin's (the sums in the same order) and autograd's of the
    expression up to the order of the sums (equal neighbours included: abs' subgradient 0 there,
    as torch's); it passes gradcheck and gradgradcheck. Fails if the backward drops a slice, a
    sign, the mean's count or an edge cell."""
    def plain(v):
        return sum(((v.narrow(a, 1, v.shape[a] - 1) - v.narrow(a, 0, v.shape[a] - 1)).abs().mean()
                    for a in (-3, -2, -1) if v.shape[a] > 1), v.new_zeros(()))

    smooth = torch.randn(*shape, dtype=dtype, generator=torch.Generator().manual_seed(3))
    if dtype == torch.float64:
        assert torch.autograd.gradcheck(total_variation_3d, (smooth.clone().requires_grad_(),))
        assert torch.autograd.gradgradcheck(total_variation_3d, (smooth.clone().requires_grad_(),))
    volume = smooth.clone()
    volume[..., 0, :, :] = volume[..., -1, :, :]  # some equal neighbours (a kink: first order only)
    volume[..., :, :, 0] = 0.0
    ours, twin, theirs = (volume.clone().requires_grad_() for _ in range(3))
    value = total_variation_3d(ours)
    torch.testing.assert_close(value, plain(theirs), rtol=1e-6 if dtype == torch.float32 else 1e-13, atol=0)
    (0.7 * value).backward()
    (0.7 * total_variation_3d_torch(twin)).backward()
    (0.7 * plain(theirs)).backward()
    assert torch.equal(ours.grad, total_variation_3d_backward_torch(torch.tensor(0.7, dtype=dtype), volume))
    tight = dict(rtol=1e-12, atol=1e-15) if dtype == torch.float64 else dict(rtol=1e-5, atol=1e-8)
    torch.testing.assert_close(twin.grad, theirs.grad, **tight)
    torch.testing.assert_close(ours.grad, theirs.grad, **tight)
    flat = torch.zeros(4, 4, 4, dtype=dtype, requires_grad=True)
    total_variation_3d(flat).backward()
    assert torch.equal(flat.grad, torch.zeros_like(flat))
