import os

import numpy as np
import pytest
import torch

DTYPES = [torch.float32, torch.float64]

#: Set by .ci/run: a missing extension or Mitsuba then fails the run instead of skipping tests.
REQUIRE_EXTENSION = os.environ.get("TORCHVOL_REQUIRE_EXTENSION", "0") == "1"
REQUIRE_MITSUBA = os.environ.get("TORCHVOL_REQUIRE_MITSUBA", "0") == "1"


def skip_module_unless_mitsuba():
    """Skip the calling test module where Mitsuba 3 (``scalar_rgb``) is unavailable — or fail it,
    where ``TORCHVOL_REQUIRE_MITSUBA=1`` says it must be there."""
    import mitsuba_reference

    if mitsuba_reference.available():
        return
    reason = f"mitsuba 3 with the scalar_rgb variant is not importable ({mitsuba_reference.import_error()})"
    if REQUIRE_MITSUBA:
        pytest.fail(f"TORCHVOL_REQUIRE_MITSUBA=1 but {reason}", pytrace=False)
    pytest.skip(reason, allow_module_level=True)


# Tolerances for comparisons against float64 closed forms, per dtype.
RTOL = {torch.float32: 2e-5, torch.float64: 1e-11}


@pytest.fixture(params=DTYPES, ids=["float32", "float64"])
def dtype(request):
    return request.param


def box_path_length(origins: np.ndarray, directions: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Length of each ray's path inside the box, float64 numpy, written independently of torchvol.

    Uses the slab method on the unit directions, with rays parallel to an axis
    handled by testing the origin coordinate against that slab.
    """
    o = np.asarray(origins, np.float64)
    d = np.asarray(directions, np.float64)
    d = d / np.linalg.norm(d, axis=-1, keepdims=True)
    t_lo = np.full(o.shape[0], -np.inf)
    t_hi = np.full(o.shape[0], np.inf)
    for axis in range(3):
        da, oa = d[:, axis], o[:, axis]
        parallel = da == 0
        with np.errstate(divide="ignore", invalid="ignore"):
            t1 = (lo[axis] - oa) / da
            t2 = (hi[axis] - oa) / da
        t_min, t_max = np.minimum(t1, t2), np.maximum(t1, t2)
        outside = parallel & ((oa < lo[axis]) | (oa > hi[axis]))
        t_min = np.where(parallel, np.where(outside, np.inf, -np.inf), t_min)
        t_max = np.where(parallel, np.where(outside, -np.inf, np.inf), t_max)
        t_lo, t_hi = np.maximum(t_lo, t_min), np.minimum(t_hi, t_max)
    t_lo = np.maximum(t_lo, 0.0)
    return np.clip(t_hi - t_lo, 0.0, None)


def random_rays(n: int, generator: torch.Generator, spread: float = 3.0, axis_aligned: int = 0):
    """Random origins in [-spread, spread]^3 (some inside a unit-ish box) and random directions.

    The first ``axis_aligned`` rays get directions along +-x, +-y, +-z (zero components).
    """
    origins = (torch.rand(n, 3, generator=generator, dtype=torch.float64) * 2 - 1) * spread
    directions = torch.randn(n, 3, generator=generator, dtype=torch.float64)
    for r in range(min(axis_aligned, n)):
        directions[r] = 0
        directions[r, r % 3] = 1.0 if (r // 3) % 2 == 0 else -1.0
    return origins, directions


def special_rays(dtype):
    """Rays the slab test gets wrong when written carelessly, against the box [-1, 1]^3."""
    o = [
        [-3.0, 0.0, 0.0],  # axis-parallel, hits
        [-3.0, 1.0, 0.0],  # axis-parallel in the face plane y = 1 (grazing: inside the closed slab)
        [-3.0, 1.5, 0.0],  # axis-parallel, misses
        [0.2, 0.3, -0.4],  # starts inside
        [3.0, 3.0, 3.0],  # box behind the ray
        [-1.0, -1.0, -1.0],  # starts on a corner, goes in
        [-2.0, -2.0, -2.0],  # through two corners along the diagonal
        [0.0, 0.0, 5.0],  # -0.0 components
    ]
    d = [
        [1.0, 0.0, 0.0],
        [1.0, 0.0, 0.0],
        [1.0, 0.0, 0.0],
        [0.3, -0.2, 0.9],
        [1.0, 1.0, 1.0],
        [1.0, 1.0, 1.0],
        [1.0, 1.0, 1.0],
        [-0.0, -0.0, -1.0],
    ]
    return torch.tensor(o, dtype=dtype), torch.nn.functional.normalize(torch.tensor(d, dtype=dtype), dim=-1)


# --------------------------------------------------------------------------- CI: nothing skips
# Under the TORCHVOL_REQUIRE_* flags (.ci/run sets them) a run in which any test was skipped or
# deselected fails: a missing optional package or a forgotten marker must not pass silently. The
# one allowed skip: tests/test_cuda.py where no CUDA device is present.
ALLOWED_SKIP = "no CUDA device"
_SKIPPED = []
_DESELECTED = []


def pytest_configure(config):
    config.addinivalue_line("markers", "slow: takes more than a few seconds (pytest -m 'not slow': the fast tier)")


def pytest_runtest_logreport(report):
    if report.skipped and not (isinstance(report.longrepr, tuple) and report.longrepr[-1].endswith(ALLOWED_SKIP)):
        _SKIPPED.append(f"{report.nodeid}: {report.longrepr[-1] if isinstance(report.longrepr, tuple) else ''}")


def pytest_deselected(items):
    _DESELECTED.extend(item.nodeid for item in items)


@pytest.hookimpl(trylast=True)
def pytest_sessionfinish(session, exitstatus):
    if not (REQUIRE_EXTENSION or REQUIRE_MITSUBA) or not (_SKIPPED or _DESELECTED):
        return
    lines = [f"  skipped {s}" for s in _SKIPPED] + [f"  deselected {d}" for d in _DESELECTED[:20]]
    print("\nTORCHVOL_REQUIRE_* is set and tests did not run:\n" + "\n".join(lines), flush=True)
    session.exitstatus = pytest.ExitCode.TESTS_FAILED
