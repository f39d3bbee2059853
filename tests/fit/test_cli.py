"""The ``torchvol`` command line: help, demo-data, render, bad data before any fitting."""
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch

import torchvol as tv
from torchvol.fit.cli import main

pytest.importorskip("imageio")
pytest.importorskip("tqdm")

ROOT = Path(__file__).resolve().parents[2]


def test_fit_help_explains_every_option(capsys):
    """Every option of ``torchvol fit`` has a help text (argparse prints 'None' help as nothing)."""
    with pytest.raises(SystemExit) as exit_:
        main(["fit", "--help"])
    assert exit_.value.code == 0
    text = capsys.readouterr().out
    for option in ("--out", "--resolution", "--steps", "--max-seconds", "--batch-rays", "--lr", "--tv-weight",
                   "--seed", "--device", "--threads", "--resume", "--eval-every", "--checkpoint-every"):
        assert option in text, option
    parser_actions = __import__("torchvol.fit.cli", fromlist=["build_parser"]).build_parser()._subparsers._group_actions[0]
    for action in parser_actions.choices["fit"]._actions:
        assert action.help, action.dest


@pytest.mark.slow
def test_python_m_torchvol_is_the_command():
    """``python -m torchvol`` runs the same parser as the console script."""
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    result = subprocess.run([sys.executable, "-m", "torchvol", "--help"], capture_output=True, text=True, env=env)
    assert result.returncode == 0 and "fit" in result.stdout and "demo-data" in result.stdout
    script = shutil.which("torchvol", path=str(Path(sys.executable).parent))
    if script is not None:  # installed with pip: the console script too
        result = subprocess.run([script, "--help"], capture_output=True, text=True, env=env)
        assert result.returncode == 0 and "demo-data" in result.stdout


def test_demo_data_writes_a_dataset_the_loader_reads(tmp_path, capsys):
    from torchvol.fit.dataset import load_dataset

    assert main(["demo-data", str(tmp_path), "--views", "6", "--image-size", "16", "--truth-resolution", "16"]) == 0
    transforms = json.loads((tmp_path / "transforms_train.json").read_text())
    assert transforms["torchvol"]["model"] == "absorption" and len(transforms["frames"]) == 5
    dataset = load_dataset(tmp_path)
    assert dataset.train.pixels.shape == (5, 16, 16, 3) and dataset.heldout_split == "test"


def test_render_writes_a_png_per_view_and_a_turntable(tmp_path):
    """``torchvol render`` uses the physics stored in grid.npz: an absorbing grid renders over its
    coloured background (a pixel that misses the box is the background exactly)."""
    from torchvol.fit.dataset import physics_from_json
    from torchvol.fit.demo import procedural_density, write_demo_dataset

    import imageio.v2 as imageio

    write_demo_dataset(tmp_path / "data", views=12, image_size=16, truth_resolution=16)
    physics = physics_from_json({"model": "absorption", "background": [1.0, 0.5, 0.25],
                                 "bounds": [[-1, -1, -1], [1, 1, 1]]}, channels=3)
    grid = tv.DenseGrid(procedural_density(16), physics.bounds)
    grid.save(tmp_path / "grid.npz", metadata={"physics": physics.to_json()})
    assert main(["render", str(tmp_path / "grid.npz"), "--cameras", str(tmp_path / "data" / "transforms_test.json"),
                 "--out", str(tmp_path / "out"), "--threads", "1"]) == 0
    view = imageio.imread(tmp_path / "out" / "view_000.png")
    assert view.shape == (16, 16, 3)
    assert tuple(view[0, 0]) == (255, 128, 64)  # a corner ray misses the box: the background
    assert (tmp_path / "out" / "turntable.gif").stat().st_size > 0
    assert (tmp_path / "out" / "view_001.png").exists()


@pytest.mark.parametrize("model", ["emission", "fitted_albedo"])
def test_render_reads_the_channels_of_any_fitted_grid(tmp_path, model):
    """``torchvol render`` of an emission grid (C from emission) and of a grid with a fitted albedo
    field (C from the albedo's first axis, not its size)."""
    from torchvol.fit.dataset import physics_from_json
    from torchvol.fit.demo import procedural_density, write_demo_dataset

    write_demo_dataset(tmp_path / "data", views=12, image_size=8, truth_resolution=8)
    density = procedural_density(8)
    if model == "emission":
        physics = physics_from_json({"model": "emission", "bounds": [[-1, -1, -1], [1, 1, 1]]}, channels=3)
        grid = tv.DenseGrid(density, physics.bounds, emission=density.expand(3, 8, 8, 8) * 0.1)
    else:
        physics = physics_from_json({"model": "single_scattering", "bounds": [[-1, -1, -1], [1, 1, 1]],
                                     "fit_albedo": True, "lights": [{"type": "directional", "direction": [0, 0, -1]}]},
                                    channels=3)
        grid = tv.DenseGrid(density, physics.bounds, albedo=torch.full((3, 8, 8, 8), 0.5))
    grid.save(tmp_path / "grid.npz", metadata={"physics": physics.to_json()})
    assert main(["render", str(tmp_path / "grid.npz"), "--cameras", str(tmp_path / "data" / "transforms_test.json"),
                 "--out", str(tmp_path / "out"), "--threads", "1"]) == 0
    assert (tmp_path / "out" / "turntable.gif").stat().st_size > 0
    # Each view is tv.render of the grid with the stored physics (lights, background), at half a
    # cell's step, encoded as the command encodes (peak: the first view's, at least 1).
    import imageio.v2 as imageio
    from torchvol.fit.dataset import load_cameras
    from torchvol.fit.outputs import to_uint8

    K, poses, height, width = load_cameras(tmp_path / "data" / "transforms_test.json")
    rays = tv.rays_from_pinhole(K, poses, height, width)
    lights = list(physics.lights) if model != "emission" else []
    images = [tv.render(grid, rays[v], 0.5 * float(grid.cell_size.min()), lights=lights, phase=physics.phase,
                        background=physics.background).radiance for v in (0, 1)]
    peak = max(1.0, float(images[0].max()))
    written = torch.from_numpy(imageio.imread(tmp_path / "out" / "view_001.png").astype("int64"))
    assert written.shape == (height, width, 3)
    expected = torch.from_numpy(to_uint8(images[1], peak, min_size=0).astype("int64"))
    assert int((written - expected).abs().max()) <= 1
    assert int(written.max()) > 0  # (not a black image)


def test_bad_data_fails_before_fitting(tmp_path):
    """A dataset error is reported as one line naming the file, with a non-zero exit, and nothing is written."""
    (tmp_path / "data").mkdir()
    with pytest.raises(SystemExit) as exit_:
        main(["fit", str(tmp_path / "data"), "--out", str(tmp_path / "out"), "--quiet"])
    assert "transforms_train.json" in str(exit_.value.code)
    assert not (tmp_path / "out").exists()


def test_quiet_prints_no_progress(tmp_path, capsys):
    from torchvol.fit.demo import write_demo_dataset

    write_demo_dataset(tmp_path / "data", views=12, image_size=8, truth_resolution=8)
    assert main(["fit", str(tmp_path / "data"), "--out", str(tmp_path / "out"), "--quiet", "--steps", "4",
                 "--eval-every", "2", "--resolution", "8", "--start-resolution", "8", "--batch-rays", "64"]) == 0
    captured = capsys.readouterr()
    assert "held-out PSNR" in captured.out and "step 2" not in captured.out + captured.err and "fit:" not in captured.err
    with pytest.raises(SystemExit) as exit_:
        main(["fit", str(tmp_path / "data"), "--out", str(tmp_path / "data" / "transforms_train.json")])
    assert "is a file, not a folder" in str(exit_.value.code)


def test_bad_option_is_named(tmp_path):
    with pytest.raises(SystemExit) as exit_:
        main(["fit", "--steps", "0", "--out", str(tmp_path)])
    assert "--steps must be an integer >= 1" in str(exit_.value.code)


def test_render_step_is_the_march_step_and_is_checked(tmp_path):
    """``torchvol render --step S`` marches at S world units (the images are render_views' at S, and a
    coarse S gives other images than the default half cell); a step that is not > 0 is named."""
    import imageio.v2 as imageio
    import numpy as np

    from torchvol.fit.dataset import load_cameras, physics_from_json
    from torchvol.fit.demo import procedural_density, write_demo_dataset
    from torchvol.fit.fitting import render_views
    from torchvol.fit.outputs import to_uint8

    write_demo_dataset(tmp_path / "data", views=12, image_size=16, truth_resolution=16)
    physics = physics_from_json({"model": "absorption", "background": 1.0, "bounds": [[-1, -1, -1], [1, 1, 1]]},
                                channels=1)
    grid = tv.DenseGrid(procedural_density(16) * 3, physics.bounds)
    grid.save(tmp_path / "grid.npz", metadata={"physics": physics.to_json()})
    cameras = tmp_path / "data" / "transforms_test.json"
    for name, step in (("coarse", ["--step", "0.4"]), ("default", [])):
        assert main(["render", str(tmp_path / "grid.npz"), "--cameras", str(cameras), "--out", str(tmp_path / name),
                     "--threads", "1", *step]) == 0
    coarse, default = (imageio.imread(tmp_path / name / "view_000.png") for name in ("coarse", "default"))
    assert not np.array_equal(coarse, default)
    K, poses, height, width = load_cameras(cameras)
    expected = render_views(grid, physics, tv.rays_from_pinhole(K, poses, height, width)[0], 0.4)
    written = np.asarray(coarse).reshape(height, width, -1)[..., :1]
    assert np.array_equal(written, np.asarray(to_uint8(expected, max(1.0, float(expected.max())), min_size=0))
                          .reshape(height, width, -1)[..., :1])
    for bad in ("0", "-1", "nan"):
        with pytest.raises(SystemExit) as exit_:
            main(["render", str(tmp_path / "grid.npz"), "--cameras", str(cameras), "--out", str(tmp_path / "bad"),
                  "--step", bad])
        assert "--step must be a finite number > 0" in str(exit_.value.code)

