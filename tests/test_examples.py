"""The examples run end to end at tiny sizes and improve on the grid they start from."""
import importlib.util
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def load(name):
    spec = importlib.util.spec_from_file_location(name, ROOT / "examples" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module


def test_fit_density_tiny(tmp_path):
    pytest.importorskip("kornia")
    pytest.importorskip("imageio")
    results = load("fit_density").main(
        ["--steps", "30", "--resolution", "24", "--grid", "16", "--views", "8", "--out", str(tmp_path)]
    )
    assert results["heldout_psnr"] > results["initial_psnr"] + 1
    assert (tmp_path / "heldout.png").exists() and (tmp_path / "turntable.gif").exists()


def test_fit_single_scattering_tiny(tmp_path):
    pytest.importorskip("kornia")
    pytest.importorskip("imageio")
    results = load("fit_single_scattering").main(
        ["--steps", "20", "--resolution", "16", "--grid", "12", "--views", "6", "--renderer", "torchvol",
         "--out", str(tmp_path)]
    )
    assert results["heldout_psnr"] > results["initial_psnr"]
    assert (tmp_path / "heldout.png").exists()


@pytest.mark.slow
def test_fit_hash_field_tiny(tmp_path):
    # A medium that is no grid (hash encoding + MLP), skipped through an estimated occupancy.
    pytest.importorskip("kornia")
    results = load("fit_hash_field").main(
        ["--steps", "12", "--batch", "256", "--views", "6", "--image-size", "12", "--grid-resolution", "16",
         "--occupancy-every", "4", "--out", str(tmp_path)]
    )
    assert results["hash_field_heldout_psnr"] > results["initial_heldout_psnr"]
    assert results["dense_grid_heldout_psnr"] > results["initial_heldout_psnr"]
    assert (tmp_path / "metrics.json").exists()
