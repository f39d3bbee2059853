"""Held-out PSNR of ``torchvol fit``'s defaults on data they were not tuned on, against a sweep.

For every set of the fit suite (``benchmarks/fit_suite.py``: absorption, emission and single
scattering rendered by Mitsuba 3, of many scales, lights, encodings and view counts), under
the same fitting-time budget (``--seconds``, each run in a fresh single-threaded process, two
at a time by default):

* **defaults** — ``FitConfig(max_seconds=T)``, nothing else: the probed learning rate, the
  schedule planned to the budget;
* **sweep** — the learning rate fixed at ``--sweep`` multiples (0.03 … 3) of the one the
  defaults chose, with both parametrisations (``projected``, ``softplus``), planned to the same
  budget; its best run is what a user's learning-rate hunt would find (scored, like everything
  here, on the held-out views, which no run sees);
* **plain loop** — frozen, do not tune: the loop a user writes around ``tv.render`` (the recipe
  of issue 25): density 8·softplus(raw) from raw −4, emission softplus(raw) from −4 (a colour
  from 0.5), a fitted albedo sigmoid(raw) from 0.5, Adam at 0.05 on the raw values, a 48³ grid,
  step half a cell, 4096 rays a step, the plain squared error, ``tv.render``'s defaults (its
  shadows, skipping), until the budget;
* **empty** — the held-out PSNR of a grid with no density (what a failed fit is no better than);
* **truth** — the true field (128³) rendered by torchvol: the ceiling (Mitsuba's noise,
  8-bit quantisation and the pixel integral against a centre ray all show there).

With ``fit_albedo`` the density-weighted mean absolute error of the fitted albedo against
the truth is reported. Writes ``benchmarks/results/fit_suite.md`` and ``fit_suite.png``. Each
run's result is cached in ``benchmarks/.cache/fit_suite_runs`` (keyed by the set, the run, the
budget and torchvol's git commit), so an interrupted benchmark continues where it stopped.

Usage::

    python benchmarks/bench_fit_suite.py --seconds 240              # the whole suite (hours)
    python benchmarks/bench_fit_suite.py --seconds 60 --sets ss_dir_torus abs_white_torus
    python benchmarks/bench_fit_suite.py --seconds 240 --only defaults plain
"""
import argparse
import concurrent.futures
import hashlib
import json
import math
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
import fit_suite  # noqa: E402
import torchvol as tv  # noqa: E402
from harness import (  # noqa: E402
    RESULTS, command_line, machine_info, markdown_header, markdown_table, pyplot, save_figure, torchvol_source,
    write_markdown,
)

RUNS = HERE / ".cache" / "fit_suite_runs"
SWEEP = (0.03, 0.1, 0.3, 1.0, 3.0)
PARAMETRISATIONS = ("projected", "softplus")
#: The frozen plain loop (issue 25's recipe).
PLAIN = {"scale": 8.0, "raw_start": -4.0, "lr": 0.05, "resolution": 48, "cell_step": 0.5, "batch": 4096}


# --------------------------------------------------------------------------- one run (in a worker process)


def _dataset(name):
    from torchvol.fit.dataset import load_dataset

    return load_dataset(fit_suite.dataset_folder(name, verbose=False))


def _scorer(dataset):
    """A Fitter used only for its held-out evaluation (no probe: a rate is given)."""
    from torchvol.fit.fitting import FitConfig, Fitter

    return Fitter(dataset, FitConfig(lr=1.0, steps=1, resolution=8, start_resolution=8), torch.device("cpu"))


def _albedo_error(name, grid) -> float:
    spec = fit_suite.SETS[name]
    if not spec.fit_albedo or grid.albedo is None:
        return None
    truth = torch.tensor(spec.albedo, dtype=torch.float32).reshape(-1, 1, 1, 1)
    weight = grid.density.detach()
    if float(weight.sum()) <= 0:
        return None
    error = (grid.albedo.detach() - truth).abs().mean(dim=0)
    return float((error * weight).sum() / weight.sum().clamp_min(1e-12))


def run_fit(name, config: dict, seconds: float) -> dict:
    from torchvol.fit.fitting import FitConfig, fit

    dataset = _dataset(name)
    with tempfile.TemporaryDirectory() as out:
        metrics = fit(dataset, FitConfig(max_seconds=seconds, checkpoint_every=0, **config), out, progress=False)
        grid = tv.DenseGrid.load(Path(out) / "grid.npz")
    return {"psnr": metrics["final"]["psnr"], "ssim": metrics["final"]["ssim"], "steps": metrics["steps"],
            "seconds": metrics["fitting_seconds"], "lr": metrics["plan"]["lr"], "empty": metrics["empty_grid_psnr"],
            "stopped_by_time": metrics["stopped_by_time"], "warnings": [w["kind"] for w in metrics["warnings"]],
            "probe": metrics["plan"]["probe"], "albedo_error": _albedo_error(name, grid)}


def run_plain(name, seconds: float) -> dict:
    """The frozen plain loop (see the module docstring)."""
    from torchvol.fit.fitting import grid_shape

    dataset = _dataset(name)
    physics = dataset.physics
    shape = grid_shape(physics.bounds, PLAIN["resolution"])
    C = dataset.channels
    raw = {"density": torch.full(shape, PLAIN["raw_start"])}
    if physics.model == "emission":
        start = math.log(math.expm1(0.5)) if physics.emission_mode == "color" else PLAIN["raw_start"]
        raw["emission"] = torch.full((C, *shape), start)
    if physics.model == "single_scattering" and physics.fit_albedo:
        raw["albedo"] = torch.zeros((C, *shape))
    for value in raw.values():
        value.requires_grad_()
    optimizer = torch.optim.Adam(list(raw.values()), lr=PLAIN["lr"])
    cell = float(((physics.bounds[1] - physics.bounds[0]) / torch.tensor(shape[::-1])).min())
    step_size = PLAIN["cell_step"] * cell
    rays = dataset.train.rays.reshape(-1)
    pixels = dataset.train.pixels.reshape(-1, C)
    generator = torch.Generator().manual_seed(0)

    def grid():
        albedo = torch.sigmoid(raw["albedo"]) if "albedo" in raw else (
            physics.albedo if physics.model == "single_scattering" else None)
        return tv.DenseGrid(PLAIN["scale"] * F.softplus(raw["density"]), physics.bounds,
                            emission=F.softplus(raw["emission"]) if "emission" in raw else None, albedo=albedo,
                            emission_mode=physics.emission_mode, validate=False)

    lights = list(physics.lights) if physics.model == "single_scattering" else []

    def render(rays):  # tv.render with its defaults: what a user's loop calls
        return tv.render(grid(), rays, step_size, lights=lights, phase=physics.phase,
                         background=physics.background).radiance

    elapsed, steps = 0.0, 0
    while elapsed < seconds:
        started = time.perf_counter()
        index = torch.randint(pixels.shape[0], (PLAIN["batch"],), generator=generator)
        loss = (render(rays[index]) - pixels[index]).square().mean()
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        elapsed += time.perf_counter() - started
        steps += 1
    with torch.no_grad():
        final = grid()
        result = _scorer(dataset).evaluate(final)
    return {"psnr": result["psnr"], "ssim": result["ssim"], "steps": steps, "seconds": elapsed,
            "albedo_error": _albedo_error(name, final)}


def run_truth(name) -> dict:
    """Held-out PSNR of the true field (the ceiling)."""
    folder = fit_suite.dataset_folder(name, verbose=False)
    dataset = _dataset(name)
    spec = fit_suite.SETS[name]
    truth = np.load(folder / "truth.npz")
    density = torch.from_numpy(truth["density"])
    albedo = None
    if spec.model == "single_scattering":
        albedo = torch.tensor(spec.albedo, dtype=torch.float32).expand(dataset.channels).reshape(-1, 1, 1, 1)
        albedo = albedo.expand(dataset.channels, *density.shape).contiguous()
    grid = tv.DenseGrid(density, dataset.physics.bounds,
                        emission=torch.from_numpy(truth["emission"]) if "emission" in truth else None,
                        albedo=albedo, emission_mode=dataset.physics.emission_mode)
    result = _scorer(dataset).evaluate(grid)
    return {"psnr": result["psnr"], "ssim": result["ssim"]}


def worker(job: dict) -> dict:
    torch.set_num_threads(1)
    if job["kind"] == "fit":
        return run_fit(job["set"], job["config"], job["seconds"])
    if job["kind"] == "plain":
        return run_plain(job["set"], job["seconds"])
    return run_truth(job["set"])


# --------------------------------------------------------------------------- the benchmark


def _commit() -> str:
    """The git tree of the package and its extension (a commit of docs or benchmarks keeps the cache)."""
    try:
        git = ["git", "-C", str(HERE.parent)]
        trees = [subprocess.run(git + ["rev-parse", f"HEAD:{path}"], capture_output=True, text=True,
                                check=True).stdout.strip() for path in ("torchvol", "cpp_ext")]
        dirty = subprocess.run(git + ["status", "--porcelain", "--", "torchvol", "cpp_ext"], capture_output=True,
                               text=True, check=True).stdout.strip()
        return "-".join(t[:10] for t in trees) + ("-dirty" if dirty else "")
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def _run(job: dict, fresh: bool) -> dict:
    """One job in a fresh process (cached by its description and the git commit)."""
    key = hashlib.sha1(json.dumps({**job, "recipe": fit_suite.SETS[job["set"]].key, "commit": _commit()},
                                  sort_keys=True).encode()).hexdigest()[:16]
    path = RUNS / f"{key}.json"
    if path.exists() and not fresh:
        return json.loads(path.read_text())
    proc = subprocess.run([sys.executable, str(Path(__file__).resolve()), "--worker", json.dumps(job)],
                          capture_output=True, text=True, check=False)
    if proc.returncode != 0:
        print(f"  {job} failed: {proc.stderr.strip()[-600:]}", file=sys.stderr, flush=True)
        return {"psnr": None, "failed": True}
    result = json.loads(proc.stdout.strip().splitlines()[-1])
    result["job"] = job
    RUNS.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(result) + "\n")
    return result


def _fmt(value, digits=2):
    return "—" if value is None or (isinstance(value, float) and not math.isfinite(value)) else f"{value:.{digits}f}"


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--sets", nargs="+", default=list(fit_suite.SETS), choices=list(fit_suite.SETS))
    parser.add_argument("--seconds", type=float, default=240.0, help="fitting time of every run")
    parser.add_argument("--sweep", type=float, nargs="+", default=list(SWEEP),
                        help="learning rates of the sweep, as multiples of the defaults' chosen rate")
    parser.add_argument("--only", nargs="+", choices=["defaults", "sweep", "plain", "truth"],
                        default=["defaults", "sweep", "plain", "truth"], help="which runs")
    parser.add_argument("--jobs", type=int, default=2, help="runs at a time (each single-threaded)")
    parser.add_argument("--fresh", action="store_true", help="ignore cached runs")
    parser.add_argument("--out", type=Path, default=RESULTS)
    parser.add_argument("--worker", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.worker:
        print(json.dumps(worker(json.loads(args.worker))))
        return

    for name in args.sets:  # generate first, one at a time (Mitsuba uses every core)
        fit_suite.dataset_folder(name)
    pool = concurrent.futures.ThreadPoolExecutor(args.jobs)
    T = args.seconds
    started = time.perf_counter()
    results = {}
    # defaults, plain and truth first: the sweep's rates are multiples of the defaults' choice
    first = {}
    for name in args.sets:
        if "defaults" in args.only or "sweep" in args.only:
            first[(name, "defaults")] = pool.submit(_run, {"kind": "fit", "set": name, "config": {}, "seconds": T},
                                                    args.fresh)
        if "plain" in args.only:
            first[(name, "plain")] = pool.submit(_run, {"kind": "plain", "set": name, "seconds": T}, args.fresh)
        if "truth" in args.only:
            first[(name, "truth")] = pool.submit(_run, {"kind": "truth", "set": name}, args.fresh)
    sweep = {}
    for (name, kind), future in first.items():
        results[(name, kind)] = future.result()
        print(f"{name} {kind}: {_fmt(results[(name, kind)].get('psnr'))} dB", flush=True)
        if kind == "defaults" and "sweep" in args.only and results[(name, kind)].get("lr"):
            lr = results[(name, kind)]["lr"]
            for multiple in args.sweep:
                for parametrisation in PARAMETRISATIONS:
                    config = {"lr": round(lr * multiple, 8), "parametrisation": parametrisation}
                    job = {"kind": "fit", "set": name, "config": config, "seconds": T}
                    sweep[(name, multiple, parametrisation)] = pool.submit(_run, job, args.fresh)
    for key, future in sweep.items():
        results[key] = future.result()
        print(f"{key[0]} sweep x{key[1]:g} {key[2]}: {_fmt(results[key].get('psnr'))} dB", flush=True)
    pool.shutdown()

    rows, plot = [], []
    for name in args.sets:
        spec = fit_suite.SETS[name]
        d = results.get((name, "defaults"), {})
        plain = results.get((name, "plain"), {})
        truth = results.get((name, "truth"), {})
        runs = [(key[1], key[2], value) for key, value in results.items()
                if len(key) == 3 and key[0] == name and value.get("psnr") is not None]
        best = max(runs, key=lambda r: r[2]["psnr"]) if runs else None
        gap = d.get("psnr") - best[2]["psnr"] if best and d.get("psnr") is not None else None
        albedo = d.get("albedo_error")
        rows.append([
            f"`{name}`", spec.describe(), _fmt(d.get("empty")), _fmt(plain.get("psnr")),
            f"{_fmt(d.get('psnr'))} (lr {d.get('lr', 0):g}, {d.get('steps', '—')} steps)" if d else "—",
            f"{_fmt(best[2]['psnr'])} (×{best[0]:g} {best[1]})" if best else "—", _fmt(gap),
            _fmt(d.get("psnr") - plain["psnr"]) if d.get("psnr") is not None and plain.get("psnr") is not None else "—",
            _fmt(truth.get("psnr")),
            _fmt(albedo, 3) + (f" (plain {_fmt(plain.get('albedo_error'), 3)})" if albedo is not None else "")
            if albedo is not None else "",
            ", ".join(d.get("warnings", [])),
        ])
        plot.append((name, d.get("empty"), plain.get("psnr"), d.get("psnr"), best[2]["psnr"] if best else None,
                     truth.get("psnr")))
    header = markdown_header("torchvol fit on the fit suite: defaults against a learning-rate sweep",
                             machine_info(torch.device("cpu"), 1))
    lines = header + [
        f"- {command_line()}",
        f"- every run {T:g} s of fitting (evaluations excluded), single-threaded, {args.jobs} at a time; "
        f"sweep: lr × {', '.join(f'{m:g}' for m in args.sweep)} of the defaults' choice, "
        f"{' and '.join(PARAMETRISATIONS)}; {time.perf_counter() - started:.0f} s in all",
        "- held-out PSNR in dB (peak 1, or the images' maximum above 1); gap = defaults − best of the sweep; "
        "vs plain = defaults − plain loop",
        "",
    ] + markdown_table(
        ["set", "what", "empty", "plain loop", "defaults", "best of sweep", "gap", "vs plain", "truth",
         "albedo error", "warnings"],
        rows, "llrrrrrrrll")
    write_markdown(args.out / "fit_suite.md", lines)

    plt = pyplot()
    fig, ax = plt.subplots(figsize=(max(8, 0.9 * len(plot)), 4.5))
    labels = ["empty", "plain loop", "defaults", "best of sweep", "truth"]
    width = 0.16
    for i, label in enumerate(labels):
        values = [p[i + 1] if p[i + 1] is not None else 0.0 for p in plot]
        ax.bar([x + (i - 2) * width for x in range(len(plot))], values, width, label=label)
    ax.set_xticks(range(len(plot)))
    ax.set_xticklabels([p[0] for p in plot], rotation=30, ha="right", fontsize=8)
    ax.set_ylabel("held-out PSNR (dB)")
    ax.legend(fontsize=8, ncol=5)
    save_figure(fig, args.out / "fit_suite.png", title=f"fit suite, {T:g} s a run ({torchvol_source()})", fontsize=8)


if __name__ == "__main__":
    main()
