"""Run time against error of the quadrature rules of ``torchvol.render``.

For each rule in ``tv.QUADRATURES`` and each step size, on a 128³ heterogeneous
emitting medium seen by one 256×256 pinhole camera, measures

* forward time (``torch.no_grad``) and forward+backward time (density and
  emission as leaf tensors requiring grad, loss = radiance.sum()), each the
  median (and min) of several repeats after a warm-up, taken in rounds over
  all configs so that a slow spell of a shared machine spreads over all;
* peak memory of the forward and of the forward+backward: on CPU the increase
  of peak RSS (VmHWM; ``ru_maxrss`` off Linux) over the RSS after building the
  scene, each config in a fresh subprocess; on CUDA ``torch.cuda.max_memory_allocated``;
* field lookups per ray (counted at the sampler, padding included) and the
  lookups the rays actually need (``ceil(path / step)``, +1 for the trapezoid);
* error against a converged float64 reference (the trapezoid rule at a much
  finer step, whose own error is estimated from a second reference at twice
  the step): relative RMS error of radiance over the pixels that hit the box,
  and the max abs error of transmittance;
* the observed convergence order between consecutive (halved) steps.

Writes the tables to ``benchmarks/results/quadrature.md`` and a plot of error
against time to ``benchmarks/results/quadrature.png`` (``--quick``:
``quadrature_quick.md`` / ``.png``, so a smoke run does not overwrite the full
results). Where ``render`` has early termination it is off (``--stop-transmittance
0``), so the error is the quadrature's alone.

Usage::

    python benchmarks/bench_quadrature.py            # full: 128³ grid, 256×256 rays
    python benchmarks/bench_quadrature.py --quick    # 32³ grid, 64×64 rays
    python benchmarks/bench_quadrature.py --device cuda

On this project's 2 idle CPU cores the full run takes about 2 minutes (114 s at
b604db9, the float64 reference about 30 s of it); on cores shared with other jobs
it took 7.5-12 min before the extension ran in parallel.
"""
import argparse
import ctypes
import gc
import inspect
import json
import math
import os
import platform
import resource
import statistics
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import torch

import torchvol as tv
from torchvol.ops import ray_box_intersect

RESULTS = Path(__file__).resolve().parent / "results"
BOUNDS = [[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]]
BACKGROUND = 1.0


# --------------------------------------------------------------------------- scene


def make_fields(n: int, device) -> tuple:
    """Smooth heterogeneous density `(n, n, n)` (max ~10) and nonnegative emission `(3, n, n, n)`, float32.

    Built in float64 and rounded once to float32; the reference casts these
    float32 values back to float64, so every render sees the same field.
    """
    dt = torch.float64
    c = (torch.arange(n, dtype=dt, device=device) + 0.5) * (2.0 / n) - 1.0  # cell centres in [-1, 1]
    z, y, x = torch.meshgrid(c, c, c, indexing="ij")  # density[k, j, i] is at (x_i, y_j, z_k)
    gen = torch.Generator().manual_seed(1234)

    def uniform(lo, hi, *shape):
        return (lo + (hi - lo) * torch.rand(*shape, generator=gen, dtype=dt)).tolist()

    # Low-frequency sinusoidal texture in [0.2, 1.8].
    density = 1.0 + 0.8 * torch.sin(1.5 * math.pi * x + 0.4) * torch.cos(1.2 * math.pi * y + 0.3) * torch.sin(
        1.3 * math.pi * z + 0.7
    )
    # Gaussian blobs.
    centres = torch.tensor(uniform(-0.6, 0.6, 8, 3), dtype=dt)
    for (cx, cy, cz), s, a in zip(centres.tolist(), uniform(0.12, 0.3, 8), uniform(2.0, 6.0, 8)):
        density = density + a * torch.exp(-((x - cx) ** 2 + (y - cy) ** 2 + (z - cz) ** 2) / (2 * s * s))
    density = density * (10.0 / float(density.max()))  # peak density 10 per unit length

    emission = []
    for ch in range(3):
        fx, fy, fz, ph = uniform(0.5, 1.5, 4)
        wave = 0.5 * (1 + torch.sin(math.pi * (fx * x + ph)) * torch.cos(math.pi * (fy * y - ph)) * torch.cos(math.pi * fz * z))
        (ex, ey, ez), = uniform(-0.5, 0.5, 1, 3)
        blob = torch.exp(-((x - ex) ** 2 + (y - ey) ** 2 + (z - ez) ** 2) / (2 * 0.3**2))
        emission.append(1.5 * wave + 4.0 * blob)
    emission = torch.stack(emission)
    return density.float().contiguous(), emission.float().contiguous()


def make_rays(width: int, device, dtype=torch.float32) -> tv.Rays:
    """One pinhole camera at distance 3 from the centre, off-axis, whose view covers the box."""
    dt = torch.float64
    eye = torch.tensor([1.4, -1.1, -2.4], dtype=dt)
    eye = eye * (3.0 / eye.norm())
    forward = -eye / eye.norm()
    up = torch.tensor([0.0, 1.0, 0.0], dtype=dt)
    down = -(up - (up @ forward) * forward)
    down = down / down.norm()  # camera y (OpenCV: down)
    right = torch.linalg.cross(down, forward)  # camera x, so that x × y = z
    cam_to_world = torch.eye(4, dtype=dt)
    cam_to_world[:3, 0], cam_to_world[:3, 1], cam_to_world[:3, 2], cam_to_world[:3, 3] = right, down, forward, eye
    # From this eye the box's corners project to |x/z| <= 0.595, |y/z| <= 0.684: tan(half fov) = 0.70
    # frames the whole box with a small margin (about 40 % of the rays hit it).
    f = (width / 2) / 0.70
    K = torch.tensor([[f, 0, width / 2], [0, f, width / 2], [0, 0, 1]], dtype=dt)
    return tv.rays_from_pinhole(K.to(device, dtype), cam_to_world.to(device, dtype), width, width)


# --------------------------------------------------------------------------- helpers


class CountingGrid(tv.DenseGrid):
    """A DenseGrid that counts the points all its samplers are asked for (= field lookups: camera,
    shadow and light-volume ones), from 0 at construction."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.lookups = 0

    def sampler(self, emission: bool = True, expected_points=None):
        inner = super().sampler(emission, expected_points)

        def sample(points):
            self.lookups += points.shape[0]
            return inner(points)

        return sample


def machine_info(device, threads) -> list:
    """Header lines: versions, device, threads, extension, load average, and a warning when the
    machine is too busy for multi-threaded timings (printed to stderr too); shared by the benchmarks."""
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next(line.split(":", 1)[1].strip() for line in f if line.startswith("model name"))
    except (OSError, StopIteration):
        pass
    info = [
        f"torch {torch.__version__}, torchvol {tv.__version__} ({torchvol_source()}), python {platform.python_version()}",
        f"device {device}" + (f" ({torch.cuda.get_device_name(device)})" if device.type == "cuda"
                              else f" ({cpu}, {os.cpu_count()} cores)"),
        f"torch threads {threads}, torchvol.has_extension() = {tv.has_extension()}, "
        f"load average at start {' '.join(f'{x:.2f}' for x in os.getloadavg())}",
    ]
    load = os.getloadavg()[0]
    if device.type == "cpu" and threads > 1 and load > (os.cpu_count() or 1) - 0.5:
        warning = (f"WARNING: load average {load:.1f} with {os.cpu_count()} cores and {threads} torch threads: "
                   "multi-threaded timings on a busy machine stall at every parallel region; use --threads 1 or a "
                   "quiet machine")
        print(warning, file=sys.stderr)
        info.append(warning)
    return info


def sync(device):
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def time_rounds(jobs: dict, device, repeats: int, label: str, warmup: bool = True) -> dict:
    """{key: (median, min)} wall times (s) of the callables in ``jobs``.

    One warm-up round over all jobs (unless ``warmup`` is False: the caller ran them), then
    ``repeats`` timed rounds, the order alternating, so that a slow spell of a shared machine
    spreads over every job instead of skewing a few. Shared by the three benchmarks.
    """
    keys = list(jobs)
    times = {k: [] for k in keys}
    t0 = time.perf_counter()
    first = 0 if warmup else 1
    for rnd in range(first, repeats + 1):
        for k in (keys if rnd % 2 == 0 else keys[::-1]):
            sync(device)
            t1 = time.perf_counter()
            jobs[k]()
            sync(device)
            if rnd:
                times[k].append(time.perf_counter() - t1)
        print(f"  {label}: timing round {rnd}{' (warm-up)' if rnd == 0 else f'/{repeats}'} done at "
              f"{time.perf_counter() - t0:.0f} s", flush=True)
    return {k: (statistics.median(v), min(v)) for k, v in times.items()}


def _proc_status_kb(key: str):
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith(key + ":"):
                    return int(line.split()[1])
    except OSError:
        pass
    return None


def current_rss_kb() -> int:
    rss = _proc_status_kb("VmRSS")
    return rss if rss is not None else resource.getrusage(resource.RUSAGE_SELF).ru_maxrss


def peak_rss_kb() -> int:
    """Peak RSS in kB of this process since it started (or since :func:`reset_peak_rss`).

    ``ru_maxrss`` would be the obvious source, but on Linux a child started from
    a large process inherits the parent's RSS there (the kernel records the
    pre-exec address space's high-water mark at execve), so a subprocess of this
    benchmark would report the parent's ~0.5 GB as its own peak. VmHWM, the
    high-water mark of the current address space, has no such carry-over; it is
    the same quantity otherwise. ru_maxrss is the fallback off Linux.
    """
    hwm = _proc_status_kb("VmHWM")
    return hwm if hwm is not None else resource.getrusage(resource.RUSAGE_SELF).ru_maxrss


def reset_peak_rss() -> bool:
    """Reset the peak RSS to the current RSS (Linux >= 4.0: write 5 to /proc/self/clear_refs)."""
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
        return True
    except OSError:
        return False


def malloc_trim():
    """Hand freed heap memory back to the OS so the RSS baseline is not inflated (glibc only)."""
    try:
        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except (OSError, AttributeError):
        pass


#: Extra keywords for tv.render, only those the installed torchvol has (see render_keywords).
RENDER_KW = {}


def render_keywords(stop_transmittance: float) -> dict:
    """``stop_transmittance`` for torchvol versions whose render has early termination, else nothing."""
    if "stop_transmittance" in inspect.signature(tv.render).parameters:
        return {"stop_transmittance": stop_transmittance}
    return {}


def fwd(grid, rays, step, rule, max_samples, **extra):
    with torch.no_grad():
        return tv.render(grid, rays, step, background=BACKGROUND, quadrature=rule, max_samples=max_samples,
                         **{**RENDER_KW, **extra})


def fwd_bwd(density, emission, rays, step, rule, max_samples):
    density.grad = emission.grad = None
    grid = tv.DenseGrid(density, BOUNDS, emission=emission, validate=False)
    out = tv.render(grid, rays, step, background=BACKGROUND, quadrature=rule, max_samples=max_samples, **RENDER_KW)
    out.radiance.sum().backward()
    return out


def step_label(step: float, box: float = 2.0) -> str:
    n = box / step
    return f"2/{round(n)}" if abs(n - round(n)) < 1e-9 else f"{step:.4g}"


# --------------------------------------------------------------------------- peak memory


def memory_worker(cfg: dict) -> dict:
    """In a fresh process: build the scene, then measure peak memory of one forward and one forward+backward."""
    device = torch.device(cfg["device"])
    torch.set_num_threads(cfg["threads"])
    RENDER_KW.update(cfg["render_kw"])
    density, emission = make_fields(cfg["grid"], device)
    rays = make_rays(cfg["rays"], device)
    density.requires_grad_(True)
    emission.requires_grad_(True)
    # Load the code paths (lazy library init) on a few central rays (they hit the box: a batch
    # that misses it entirely has a radiance without grad_fn) before taking the baseline.
    c = cfg["rays"] // 2
    fwd_bwd(density, emission, rays[c - 1:c + 1, c - 1:c + 1], cfg["step"], cfg["rule"], cfg["max_samples"])
    density.grad = emission.grad = None
    gc.collect()
    malloc_trim()
    base = current_rss_kb()  # the RSS with the scene built
    reset_peak_rss()  # else the peak would include the scene building's transients
    fwd(tv.DenseGrid(density.detach(), BOUNDS, emission=emission.detach()), rays, cfg["step"], cfg["rule"], cfg["max_samples"])
    peak_fwd = peak_rss_kb()
    gc.collect()
    malloc_trim()
    reset_peak_rss()
    fwd_bwd(density, emission, rays, cfg["step"], cfg["rule"], cfg["max_samples"])
    peak_bwd = peak_rss_kb()
    return {"fwd_mb": max(0, peak_fwd - base) / 1024, "fwd_bwd_mb": max(0, peak_bwd - base) / 1024}


def measure_memory(cfg: dict, density, emission, rays) -> dict:
    device = torch.device(cfg["device"])
    if device.type == "cuda":
        res = {}
        d = density.detach().clone().requires_grad_(True)
        e = emission.detach().clone().requires_grad_(True)
        for key, run in (
            ("fwd_mb", lambda: fwd(tv.DenseGrid(d.detach(), BOUNDS, emission=e.detach()), rays, cfg["step"],
                                   cfg["rule"], cfg["max_samples"])),
            ("fwd_bwd_mb", lambda: fwd_bwd(d, e, rays, cfg["step"], cfg["rule"], cfg["max_samples"])),
        ):
            d.grad = e.grad = None
            gc.collect()
            torch.cuda.synchronize(device)
            torch.cuda.reset_peak_memory_stats(device)
            base = torch.cuda.memory_allocated(device)
            out = run()
            torch.cuda.synchronize(device)
            res[key] = (torch.cuda.max_memory_allocated(device) - base) / 2**20
            del out
        return res
    proc = subprocess.run(
        [sys.executable, str(Path(__file__).resolve()), "--_memory-worker", json.dumps(cfg)],
        capture_output=True, text=True, check=False,
    )
    if proc.returncode != 0:
        print(f"  memory worker failed ({proc.returncode}): {proc.stderr.strip()[-400:]}", file=sys.stderr)
        return {"fwd_mb": float("nan"), "fwd_bwd_mb": float("nan")}
    return json.loads(proc.stdout.strip().splitlines()[-1])


# --------------------------------------------------------------------------- main


def torchvol_source() -> str:
    """Where torchvol was imported from, with its git commit and whether its files differ from it."""
    where = Path(tv.__file__).resolve().parent
    try:
        git = ["git", "-C", str(where)]
        commit = subprocess.run(git + ["rev-parse", "--short", "HEAD"], capture_output=True, text=True, check=True)
        dirty = subprocess.run(git + ["status", "--porcelain", "--", "."], capture_output=True, text=True, check=True)
        return f"{where}, git {commit.stdout.strip()}{' + uncommitted changes' if dirty.stdout.strip() else ''}"
    except (OSError, subprocess.CalledProcessError):
        return str(where)


def rel_rms(x, ref, mask):
    d = (x.double() - ref)[mask]
    return float(d.pow(2).mean().sqrt() / ref[mask].pow(2).mean().sqrt())


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="32³ grid, 64×64 rays: a smoke run (about a minute on an idle 2-core machine)")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--grid", type=int, help="grid resolution (default 128, quick 32)")
    parser.add_argument("--rays", type=int, help="image width = height (default 256, quick 64)")
    parser.add_argument("--steps", type=int, nargs="+", default=[32, 64, 128, 256],
                        help="step sizes as divisions of the box width 2: step = 2/n (default 32 64 128 256)")
    parser.add_argument("--ref-steps", type=int, default=4096, help="reference step = 2/n (default 4096)")
    parser.add_argument("--threads", type=int, default=None, help="torch.set_num_threads (default: torch's choice)")
    parser.add_argument("--repeats", type=int, default=None,
                        help="timed rounds over all configs, after one warm-up round (default 3, quick 5)")
    parser.add_argument("--max-samples", type=int, default=tv.DEFAULT_MAX_SAMPLES, help="max_samples for the benchmarked renders")
    parser.add_argument("--ref-max-samples", type=int, default=1 << 21, help="max_samples for the float64 reference")
    parser.add_argument("--stop-transmittance", type=float, default=0.0,
                        help="render's early termination, where torchvol has it (default 0: march every step, so "
                             "the error is the quadrature's alone; the reference always uses 0)")
    parser.add_argument("--no-memory", action="store_true", help="skip the peak-memory measurements")
    parser.add_argument("--memory-jobs", type=int, default=2,
                        help="CPU: memory-measuring subprocesses run at once, after the timings (default 2)")
    parser.add_argument("--out", default=None, help="output stem (default benchmarks/results/quadrature, quick: quadrature_quick)")
    parser.add_argument("--_memory-worker", dest="memory_worker", default=None, help=argparse.SUPPRESS)
    args = parser.parse_args()

    if args.memory_worker is not None:
        print(json.dumps(memory_worker(json.loads(args.memory_worker))))
        return

    t_start = time.perf_counter()
    if args.threads:
        torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    n_grid = args.grid or (32 if args.quick else 128)
    n_rays = args.rays or (64 if args.quick else 256)
    steps = [2.0 / n for n in args.steps]
    threads = torch.get_num_threads()
    args.repeats = args.repeats or (5 if args.quick else 3)
    RENDER_KW.update(render_keywords(args.stop_transmittance))
    out_stem = Path(args.out) if args.out else RESULTS / ("quadrature_quick" if args.quick else "quadrature")
    out_stem.parent.mkdir(parents=True, exist_ok=True)

    info = machine_info(device, threads) + [
        f"scene: {n_grid}³ density (max 10/unit) + 3-channel emission ('source') in [-1, 1]³, "
        f"{n_rays}×{n_rays} pinhole rays from distance 3, background {BACKGROUND}; benchmarked in float32, "
        f"max_samples {args.max_samples}, other render keywords {RENDER_KW or 'none'} (else torchvol's defaults)",
    ]
    print("\n".join(info), flush=True)

    density, emission = make_fields(n_grid, device)
    rays = make_rays(n_rays, device)
    grid = tv.DenseGrid(density, BOUNDS, emission=emission)
    t_near, t_far = ray_box_intersect(rays.origins.reshape(-1, 3), rays.directions.reshape(-1, 3), grid.bounds)
    hit = (t_far > t_near).reshape(rays.shape)
    path = (t_far - t_near).double()[hit.reshape(-1)]
    n_hit = int(hit.sum())
    print(f"{n_hit} of {hit.numel()} rays hit the box; path length in box: mean {float(path.mean()):.3f}, "
          f"max {float(path.max()):.3f}", flush=True)

    # ---- reference: float64 trapezoid at a fine step, and at twice that step to estimate its error
    grid64 = tv.DenseGrid(density.double(), torch.tensor(BOUNDS, dtype=torch.float64), emission=emission.double())
    rays64 = make_rays(n_rays, device, torch.float64)
    ref_step = 2.0 / args.ref_steps
    refs = {}
    t0 = time.perf_counter()
    for s in (2 * ref_step, ref_step):
        t1 = time.perf_counter()
        refs[s] = fwd(grid64, rays64, s, "trapezoid", args.ref_max_samples, **render_keywords(0.0))
        sync(device)
        print(f"reference trapezoid float64 step {step_label(s)}: {time.perf_counter() - t1:.1f} s", flush=True)
    t_ref = time.perf_counter() - t0
    ref = refs[ref_step]
    ref_rad, ref_T = ref.radiance, ref.transmittance
    # Second-order rule: err(h) ≈ (R(2h) - R(h)) / 3.
    diff_rad = rel_rms(refs[2 * ref_step].radiance, ref_rad, hit)
    diff_T = float((refs[2 * ref_step].transmittance - ref_T).abs().max())
    ref_err_rad, ref_err_T = diff_rad / 3, diff_T / 3
    print(f"reference error estimate (|R(2h) - R(h)| / 3): radiance rel RMS {ref_err_rad:.2e}, "
          f"transmittance max abs {ref_err_T:.2e}", flush=True)
    del refs, grid64

    # ---- benchmarked configs: errors and lookups first (one counted forward each) ...
    rows = []
    for rule in tv.QUADRATURES:
        for step in steps:
            counting = CountingGrid(density, BOUNDS, emission=emission)
            out = fwd(counting, rays, step, rule, args.max_samples)
            rows.append(dict(
                rule=rule, step=step, lookups=counting.lookups / n_hit,
                needed=float(torch.ceil(path / step).clamp(min=1).mean()) + (1 if rule == "trapezoid" else 0),
                err_rad=rel_rms(out.radiance, ref_rad, hit),
                err_T=float((out.transmittance.double() - ref_T).abs().max()),
                fwd_mb=float("nan"), fwd_bwd_mb=float("nan"), times_fwd=[], times_bwd=[],
            ))
            del out, counting

    # ... then the timings, in rounds over all configs (round 0 is the warm-up, the order alternates), so
    # that a slow spell of a shared machine spreads over every config instead of skewing a few.
    density_leaf = density.clone().requires_grad_(True)
    emission_leaf = emission.clone().requires_grad_(True)
    t0 = time.perf_counter()
    for rnd in range(args.repeats + 1):
        for r in (rows if rnd % 2 == 0 else rows[::-1]):
            for key, run in (
                ("times_fwd", lambda: fwd(grid, rays, r["step"], r["rule"], args.max_samples)),
                ("times_bwd", lambda: fwd_bwd(density_leaf, emission_leaf, rays, r["step"], r["rule"], args.max_samples)),
            ):
                sync(device)
                t1 = time.perf_counter()
                run()
                sync(device)
                if rnd:
                    r[key].append(time.perf_counter() - t1)
        print(f"timing round {rnd}{' (warm-up)' if rnd == 0 else ''} done at {time.perf_counter() - t0:.0f} s",
              flush=True)
    del density_leaf, emission_leaf
    for r in rows:
        r["t_fwd"], r["t_fwd_min"] = statistics.median(r["times_fwd"]), min(r["times_fwd"])
        r["t_bwd"], r["t_bwd_min"] = statistics.median(r["times_bwd"]), min(r["times_bwd"])
        print(f"{r['rule']:9s} {step_label(r['step']):>6s}  lookups/ray {r['lookups']:7.1f} (needed {r['needed']:6.1f})  "
              f"fwd {r['t_fwd'] * 1e3:7.0f} ({r['t_fwd_min'] * 1e3:5.0f}) ms  "
              f"fwd+bwd {r['t_bwd'] * 1e3:7.0f} ({r['t_bwd_min'] * 1e3:5.0f}) ms  "
              f"rad err {r['err_rad']:.2e}  T err {r['err_T']:.2e}", flush=True)

    # ---- ray order: the same rays in image order and shuffled (a random training batch), midpoint at
    # the finest benchmarked step; render puts the shuffled rays in a coherent order (and back).
    order_step = min(steps)
    perm = torch.randperm(rays.origins.reshape(-1, 3).shape[0], generator=torch.Generator().manual_seed(0))
    shuffled = tv.Rays(rays.origins.reshape(-1, 3)[perm.to(device)], rays.directions.reshape(-1, 3)[perm.to(device)])
    flat = tv.Rays(rays.origins.reshape(-1, 3), rays.directions.reshape(-1, 3))
    density_leaf = density.clone().requires_grad_(True)
    emission_leaf = emission.clone().requires_grad_(True)
    # "shuffled, not reordered": render's reordering switched off (its gap threshold set to infinity).
    render_module = sys.modules[tv.render.__module__]
    gap = getattr(render_module, "SORT_RAYS_MEAN_GAP", None)
    order_rows = {"image order": {"rays": flat, "gap": gap}, "shuffled": {"rays": shuffled, "gap": gap}}
    if gap is not None:
        order_rows["shuffled, not reordered"] = {"rays": shuffled, "gap": math.inf}

    def job(row, run):  # with render's reordering set as the row wants it
        def timed():
            if gap is not None:
                render_module.SORT_RAYS_MEAN_GAP = row["gap"]
            return run()
        return timed

    jobs = {}
    for name, row in order_rows.items():
        row["radiance"] = job(row, lambda: fwd(grid, row["rays"], order_step, "midpoint", args.max_samples))().radiance
        jobs[name, "fwd"] = job(row, lambda row=row: fwd(grid, row["rays"], order_step, "midpoint", args.max_samples))
        jobs[name, "bwd"] = job(row, lambda row=row: fwd_bwd(density_leaf, emission_leaf, row["rays"], order_step,
                                                              "midpoint", args.max_samples))
    times = time_rounds(jobs, device, args.repeats, "ray order")
    if gap is not None:
        render_module.SORT_RAYS_MEAN_GAP = gap
    del density_leaf, emission_leaf, jobs
    for name, row in order_rows.items():
        (row["t_fwd"], row["t_fwd_min"]), (row["t_bwd"], row["t_bwd_min"]) = times[name, "fwd"], times[name, "bwd"]
    order_diff = float((order_rows["shuffled"]["radiance"] - order_rows["image order"]["radiance"][perm.to(device)]).abs().max())
    for name, row in order_rows.items():
        print(f"ray order {name:12s} fwd {row['t_fwd'] * 1e3:7.0f} ms  fwd+bwd {row['t_bwd'] * 1e3:7.0f} ms", flush=True)

    # ---- peak memory, after all timings: fresh subprocesses on CPU (run `--memory-jobs` at a time)
    if not args.no_memory:
        t0 = time.perf_counter()
        cfgs = [{"device": str(device), "threads": threads, "grid": n_grid, "rays": n_rays, "step": r["step"],
                 "rule": r["rule"], "max_samples": args.max_samples, "render_kw": RENDER_KW} for r in rows]
        jobs = 1 if device.type == "cuda" else max(1, args.memory_jobs)
        with ThreadPoolExecutor(max_workers=jobs) as pool:
            mems = list(pool.map(lambda cfg: measure_memory(cfg, density, emission, rays), cfgs))
        for r, mem in zip(rows, mems):
            r.update(mem)
            print(f"{r['rule']:9s} {step_label(r['step']):>6s}  peak memory fwd {mem['fwd_mb']:7.1f} MB, "
                  f"fwd+bwd {mem['fwd_bwd_mb']:7.1f} MB")
        print(f"peak memory measurements: {time.perf_counter() - t0:.0f} s", flush=True)

    # ---- convergence orders
    orders = {}
    for rule in tv.QUADRATURES:
        rr = [r for r in rows if r["rule"] == rule]
        orders[rule] = [
            (a["step"], b["step"],
             math.log(a["err_rad"] / b["err_rad"]) / math.log(a["step"] / b["step"]),
             math.log(a["err_T"] / b["err_T"]) / math.log(a["step"] / b["step"]))
            for a, b in zip(rr, rr[1:])
        ]

    total = time.perf_counter() - t_start
    finest = min(r["err_rad"] for r in rows)
    mem_kind = ("torch.cuda.max_memory_allocated above the allocation before the call" if device.type == "cuda"
                else "increase of peak RSS (VmHWM, reset before each measurement; ru_maxrss is polluted in a child "
                     "process, see peak_rss_kb) over the RSS after building the scene, in a fresh subprocess per "
                     "config, run after the timings")

    md = ["# Quadrature rules: run time against error", ""]
    md += [f"- {line}" for line in info]
    md += [
        f"- reference: float64 trapezoid at step {step_label(ref_step)} ({t_ref:.0f} s for it and the check at "
        f"{step_label(2 * ref_step)}); estimated own error (|R(2h) − R(h)| / 3): radiance rel RMS "
        f"{ref_err_rad:.1e}, transmittance max abs {ref_err_T:.1e} "
        f"({finest / ref_err_rad:.0f}× below the smallest benchmarked radiance error)",
        f"- {n_hit} of {hit.numel()} rays hit the box (path in box: mean {float(path.mean()):.2f}, max "
        f"{float(path.max()):.2f}); errors and lookups/ray are over those rays",
        f"- times: median (and min) of {args.repeats} repeats, taken in rounds over all configs after a warm-up "
        f"round; fwd under torch.no_grad, fwd+bwd = "
        f"DenseGrid(density, emission leaves) + render + radiance.sum().backward()",
        f"- peak memory: {mem_kind}",
        f"- lookups/ray: points passed to the grid sampler (padding included); needed: ceil(path/step) "
        f"(+1 for trapezoid), the lookups without padding to the longest ray",
        f"- total benchmark wall time {total:.0f} s",
        "",
        "| rule | step | lookups/ray | needed | fwd ms median (min) | fwd+bwd ms median (min) | peak fwd MB | peak fwd+bwd MB | "
        "radiance rel RMS err | T max abs err |",
        "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        md.append(
            f"| {r['rule']} | {step_label(r['step'])} | {r['lookups']:.0f} | {r['needed']:.0f} | "
            f"{r['t_fwd'] * 1e3:.0f} ({r['t_fwd_min'] * 1e3:.0f}) | "
            f"{r['t_bwd'] * 1e3:.0f} ({r['t_bwd_min'] * 1e3:.0f}) | {r['fwd_mb']:.0f} | {r['fwd_bwd_mb']:.0f} | "
            f"{r['err_rad']:.2e} | {r['err_T']:.2e} |"
        )
    image_row = order_rows["image order"]
    md += [
        "",
        f"Ray order (midpoint, step {step_label(order_step)}): the same rays in image order and shuffled (a fixed random "
        f"permutation, as a random training batch is); render marches incoherent batches in a coherent order and "
        f"puts the results back. Max abs radiance difference (shuffled, unshuffled, against image order): "
        f"{order_diff:.1e}.",
        "",
        "| rays | fwd ms median (min) | fwd+bwd ms median (min) |",
        "|---|---:|---:|",
    ]
    for name, row in order_rows.items():
        md.append(f"| {name} | {row['t_fwd'] * 1e3:.0f} ({row['t_fwd_min'] * 1e3:.0f}) | "
                  f"{row['t_bwd'] * 1e3:.0f} ({row['t_bwd_min'] * 1e3:.0f}) |")
    for name, row in order_rows.items():
        if name != "image order":
            md.append(f"| {name} / image order | {row['t_fwd'] / image_row['t_fwd']:.2f}× | "
                      f"{row['t_bwd'] / image_row['t_bwd']:.2f}× |")
    md += ["", "Observed convergence order, log(err(h) / err(h/2)) / log 2: radiance rel RMS (transmittance max abs)", ""]
    pairs = [f"{step_label(a)} → {step_label(b)}" for a, b, _, _ in orders[tv.QUADRATURES[0]]]
    md += ["| rule | " + " | ".join(pairs) + " |", "|---|" + "---:|" * len(pairs)]
    for rule in tv.QUADRATURES:
        md.append(f"| {rule} | " + " | ".join(f"{p:.2f} ({q:.2f})" for _, _, p, q in orders[rule]) + " |")
    text = "\n".join(md) + "\n"
    print()
    print(text)
    out_stem.with_suffix(".md").write_text(text)

    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        import matplotlib.ticker

        fig, axes = plt.subplots(1, 2, figsize=(11, 4.5), sharey=True)
        for ax, key, title in ((axes[0], "t_fwd", "forward (no grad)"), (axes[1], "t_bwd", "forward + backward")):
            for i, rule in enumerate(tv.QUADRATURES):
                rr = [r for r in rows if r["rule"] == rule]
                ax.loglog([r[key] * 1e3 for r in rr], [r["err_rad"] for r in rr], "o-", color=f"C{i}",
                          label=f"{rule} (median)")
                ax.loglog([r[key + "_min"] * 1e3 for r in rr], [r["err_rad"] for r in rr], "x--", color=f"C{i}",
                          lw=0.8, alpha=0.6, label=f"{rule} (min)")
                for r in rr:
                    ax.annotate(step_label(r["step"]), (r[key] * 1e3, r["err_rad"]), textcoords="offset points",
                                xytext=(4, 4), fontsize=7)
            ax.axhline(ref_err_rad, color="gray", ls=":", lw=1, label="reference error (est.)")
            ax.set_xlabel(f"{title} time [ms]")
            ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
            ax.set_title(title)
            ax.grid(True, which="both", alpha=0.3)
        axes[0].set_ylabel("radiance relative RMS error")
        axes[0].legend(fontsize=8)
        fig.suptitle(f"torchvol quadrature: {n_grid}³ grid, {n_rays}×{n_rays} rays, float32, {device}, {threads} threads",
                     fontsize=10)
        fig.tight_layout()
        fig.savefig(out_stem.with_suffix(".png"), dpi=120)
        print(f"wrote {out_stem.with_suffix('.md')} and {out_stem.with_suffix('.png')}")
    except ImportError:
        print(f"wrote {out_stem.with_suffix('.md')} (matplotlib not installed: no plot)")
    print(f"total wall time {time.perf_counter() - t_start:.0f} s")


if __name__ == "__main__":
    main()
