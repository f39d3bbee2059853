"""Single scattering: run time against error of torchvol's shadow strategies, a plain march and Mitsuba 3.

Scenes (``--quick`` shrinks them, see below): a 64³ heterogeneous medium — smooth
lumps made of a few Gaussian blobs modulated by five octaves of sinusoidal
noise (wavelengths from ~2 down to ~0.13, i.e. 4 fine cells), cut at a level so
that about half of the cells are exactly empty, rescaled to peak σ_t = 10 —
albedo 0.8, Henyey–Greenstein g = 0.5, in the box [-1, 1] × [-0.8, 0.8] ×
[-0.6, 1] of ``tests/march/test_scattering_mitsuba.py``, seen by that test's camera
(Mitsuba ``perspective`` sensor, horizontal fov 40°, square images), lit by

* ``directional``: a directional light travelling along (0.4, 0.3, -1), E = 3;
* ``point``: a point light at (0.6, -1.5, 1.8) (above the front of the box), I = 8.

Two images per scene: **40×40 pixels × 9 rays** (3×3 stratified film
positions per pixel, averaged) and **256×256 pixels × 1 ray** (pixel centres).
The rays are Mitsuba's own camera rays (``tests/mitsuba_reference.camera_rays``)
so that Mitsuba and torchvol see the same pixels (without Mitsuba: the same
rays from a numpy pinhole that reproduces Mitsuba's sensor to 1e-7).

torchvol methods, forward only (``torch.no_grad``), float32, each swept over
the step h = 2/n (camera step = shadow step = h; 2 is the box's longest side),
n = 8, 12, 16, 24, 32, ..., from coarse to fine until its error is at most
``--stop-error`` (or its error stops falling, or a run takes longer than
``--max-config-s``):

* *plain march*: ``shadow="exact", skip_empty=False, stop_transmittance=0`` —
  one marched shadow ray per camera sample, no caching, no skipping;
* *exact*: ``shadow="exact"`` with the defaults (empty-space skipping and early
  termination at 1e-5, for camera and shadow rays);
* *auto*: ``shadow="auto"``, default ``light_volume_spacing`` (a parallel lattice
  for the directional light, a perspective one for the point light);
* *volume, spacing h*: ``shadow="volume", light_volume_spacing=h``;
* *volume, spacing 2/m*: ``shadow="volume"`` at fixed spacings (``--spacings``).

and, as a floor for any shadow strategy, the *camera pass alone*: the same
camera march (skipping + early termination) with no lights, through an
emitting copy of the medium, at the steps of *exact* and paired with exact
shadows' error there (what a free, exact shadow method would cost).

Error: relative RMSE of the image against a reference, RMS(image − ref) /
RMS(ref) over all pixels (those that miss the box are 0 in both). torchvol's
errors are against the **same rays** rendered in float64 with exact shadows at
step 2/256 (``--ref-steps``), skipping on (exact: only cells where σ_t = 0 are
skipped) and no early termination; its own error is estimated from a second
render at twice the step as |R(2h) − R(h)| / 3 (second-order convergence).
This renderer matches Mitsuba within Mitsuba's noise in
``tests/march/test_scattering_mitsuba.py``.

Time to 1 % RMSE per method: log-log interpolation of time against error
between the two consecutive steps whose errors bracket 1 % (the fastest
measured configuration under 1 % is given too); the speed-up is the plain
march's time to 1 % over the method's, both from the same run.

Mitsuba 3 (``volpath``, ``max_depth=2``: single scattering; ``scalar_rgb``,
drjit threads = torch threads) renders each scene at spp = 4, 16, 64, 256,
1024 (40×40; 1, 4, 16 at 256×256), two seeds each. Mitsuba's pixel is a box
filter, the average over the pixel's area, so at 40×40 its error is against a
**pixel-integral reference**: torchvol float64, exact shadows, 6×6 stratified
rays per pixel at step 2/128 (its pixel-quadrature error estimated from the
difference with the 3×3 image at the same step, its step error from the 3×3
images at 2/128 and 2/256). Mitsuba is unbiased, so its error against the true
pixel integral is its noise, which the two seeds give without any reference:
RMS(image_a − image_b) / √2 / RMS(ref). The noise is fitted as c / √spp (the
law of a mean of independent samples) and the time as t0 + a·spp; the time to
1 % is t0 + a·(c / 0.01)², labelled *extrapolated* where that spp is beyond
the largest rendered. At 256×256 only the noise is used (the 1-ray reference
is not a pixel integral; the RMSE against it is shown, labelled, for
completeness). Mitsuba times include building its scene (~ms).

Timing as in ``bench_quadrature.py`` (``harness.time_rounds``): the first (untimed) run of each
configuration gives its error and lookup count and warms up; then
``--repeats`` timed rounds over all configurations of an image, the order
alternating, so that a slow spell of a shared machine spreads over all;
times are medians (min in brackets).

Parts (``--parts``, default all; ``--scenes`` and ``--sizes`` select them too): one image
each, ``directional-small``, ``directional-large``, ``point-small``, ``point-large``.

Writes ``benchmarks/results/scattering.md`` and ``scattering.png`` (error
against time, log-log, all methods); ``--quick`` writes to a temporary
directory unless ``--out-dir`` is given, so that a smoke run leaves the
results alone.

Usage::

    python benchmarks/bench_scattering.py                 # full (about 2 minutes on 2 idle cores)
    python benchmarks/bench_scattering.py --quick         # 32³ grid, 20×20 × 2×2 and 64×64 images (< 2 minutes)
    python benchmarks/bench_scattering.py --skip-mitsuba  # torchvol only
    python benchmarks/bench_scattering.py --device cuda   # torchvol on the GPU (Mitsuba stays on the CPU)
    python benchmarks/bench_scattering.py --quick --parts point-small   # one image
"""
import argparse
import math
import resource
import time
from pathlib import Path

import numpy as np
import torch

import torchvol as tv

from harness import (
    CountingGrid, apply_machine_options, benchmark_parser, command_line, fmt_ms, fmt_ms_min, machine_info,
    markdown_header, markdown_table, output_dir, pyplot, save_figure, step_label, sync, time_rounds, write_markdown,
)
from scenes import (
    ALBEDO, G, LIGHTS, PEAK_DENSITY, PLAIN, SCATTERING_BOUNDS, SCATTERING_CAMERA, TARGET, pinhole_rays, rel_rmse,
    bench_mitsuba, mitsuba_reference, render_image, scattering_camera, scattering_density, scattering_reference,
    to_numpy, tv_light,
)

HERE = Path(__file__).resolve().parent
RESULTS = HERE / "results"
from peer import in_chunks, peer_single_scattering  # noqa: E402

#: Camera rays per chunk of the peer's single-scattering march (as bench_peer.py's --scatter-chunk).
PEER_SCATTER_CHUNK = 4096

BOX = 2.0  # the box's longest side: steps and spacings are BOX / n


# --------------------------------------------------------------------------- scene


def make_rays(width: int, samples_per_axis: int, use_mitsuba: bool):
    """(origins, directions) `(H, W, S, 3)` float64 numpy: Mitsuba's sensor rays, or the numpy twin."""
    cam = scattering_camera(width)
    if use_mitsuba:
        return mitsuba_reference.camera_rays(cam, samples_per_axis)
    return pinhole_rays(cam, samples_per_axis)


class VolumeSpy:
    """Counts the light-space volumes a render builds, their lattice shape (what ``auto`` chose) and build time.

    Wraps ``torchvol.march.scattering.LightSpaceVolume`` for the duration of a ``with`` block; if torchvol's
    internals have moved, it records nothing (``built`` stays None).
    """

    def __enter__(self):
        self.built, self.shapes, self.seconds = None, [], 0.0
        try:
            import torchvol.march.scattering as scattering

            original = scattering.LightSpaceVolume
        except (ImportError, AttributeError):
            return self
        spy = self
        self._module, self._original, self.built = scattering, original, 0

        class Spied(original):
            def build(self, *args, **kwargs):  # the march (construction only plans the lattice)
                t0 = time.perf_counter()
                out = super().build(*args, **kwargs)
                spy.seconds += time.perf_counter() - t0
                spy.built += 1
                spy.shapes.append(tuple(getattr(self, "shape", ())))
                return out

        scattering.LightSpaceVolume = Spied
        return self

    def __exit__(self, *exc):
        if self.built is not None:
            self._module.LightSpaceVolume = self._original
        return False


# --------------------------------------------------------------------------- helpers


def fmt_s(t) -> str:
    if t is None or not math.isfinite(t):
        return "—"
    return f"{t:.3g}"


def fmt_x(x) -> str:
    return "—" if x is None or not math.isfinite(x) else (f"{x:.0f}×" if x >= 99.5 else f"{x:.2g}×")


def time_to_target(rows: list, target: float = TARGET) -> tuple:
    """(time, how) to reach ``target`` along one method's sweep (rows coarse → fine, with t and err).

    Log-log interpolation between the first pair of consecutive steps whose errors bracket the
    target; "≤" if the coarsest step is already below it; (nan, "not reached") otherwise.
    """
    if not rows:
        return math.nan, "not run"
    for a, b in zip(rows, rows[1:]):
        if a["err"] > target >= b["err"]:
            f = (math.log(target) - math.log(a["err"])) / (math.log(b["err"]) - math.log(a["err"]))
            return math.exp(math.log(a["t"]) + f * (math.log(b["t"]) - math.log(a["t"]))), (
                f"interp. {step_label(a['step'])}–{step_label(b['step'])}")
    if rows[0]["err"] <= target:
        return rows[0]["t"], f"≤ (coarsest step {step_label(rows[0]['step'])} already below)"
    return math.nan, "not reached"


def best_method(res):
    """The torchvol method (not the plain march) with the shortest finite time to the target, or None."""
    to = res["to_target"]
    finite = [k for k, _ in res["methods"] if k not in ("plain", "peer") and math.isfinite(to[k]["t"])]
    return min(finite, key=lambda k: to[k]["t"]) if finite else None


def fastest_below(rows: list, target: float = TARGET):
    below = [r for r in rows if r["err"] <= target]
    return min(below, key=lambda r: r["t"]) if below else None


# --------------------------------------------------------------------------- torchvol


def methods_for(scene: str, spacings: list) -> list:
    """[(key, label, kwargs(step) -> dict)] of the swept methods."""
    methods = [
        ("plain", "plain march (exact, no skipping, no early termination)", lambda h: dict(PLAIN)),
        ("exact", "exact shadows, skipping + early termination", lambda h: dict(shadow="exact")),
    ]
    methods.append(("auto", "auto (default light_volume_spacing)", lambda h: dict(shadow="auto")))
    methods.append(("vol=h", "light volume, spacing = step", lambda h: dict(shadow="volume", light_volume_spacing=h)))
    for m in spacings:
        methods.append((f"vol 2/{m}", f"light volume, spacing 2/{m}",
                        lambda h, s=BOX / m: dict(shadow="volume", light_volume_spacing=s)))
    return methods


def bench_torchvol(scene, density, light_spec, rays_np, args, device, steps):
    """One image: reference, then the sweep of every method. Returns a dict of results."""
    origins, directions = rays_np
    n_rays = origins.shape[0] * origins.shape[1] * origins.shape[2]
    phase = tv.HenyeyGreenstein(G)
    bounds64 = torch.tensor(SCATTERING_BOUNDS, dtype=torch.float64, device=device)
    rays64 = tv.Rays(torch.from_numpy(origins).to(device), torch.from_numpy(directions).to(device))
    rays32 = tv.Rays(rays64.origins.float(), rays64.directions.float())
    density64 = torch.from_numpy(density).to(device)
    grid64 = tv.DenseGrid(density64, bounds64, albedo=torch.tensor(ALBEDO, dtype=torch.float64, device=device))
    density32 = density64.float()
    bounds32 = bounds64.float()
    albedo32 = torch.tensor(ALBEDO, dtype=torch.float32, device=device)
    grid32 = tv.DenseGrid(density32, bounds32, albedo=albedo32)
    light64, light32 = tv_light(light_spec, torch.float64, device), tv_light(light_spec, torch.float32, device)

    ref_step = BOX / args.ref_steps
    ref, t_ref = scattering_reference(grid64, rays64, ref_step, light64, phase, args.ref_max_samples, device, "")
    ref_coarse, t_ref2 = scattering_reference(grid64, rays64, 2 * ref_step, light64, phase, args.ref_max_samples, device,
                                   "check")
    ref_diff = rel_rmse(ref_coarse, ref)
    result = dict(ref=ref, ref_coarse=ref_coarse, ref_step=ref_step, ref_diff=ref_diff, ref_err=ref_diff / 3,
                  t_ref=t_ref + t_ref2, n_rays=n_rays, rows=[], methods=[])
    print(f"  reference error estimate |R(2h) − R(h)| / 3 = {ref_diff / 3:.1e}", flush=True)

    # ---- errors, lookups and what auto chose: one counted (untimed, warm-up) run per config
    jobs = {}
    for key, label, make_kwargs in methods_for(scene, args.spacings):
        result["methods"].append((key, label))
        previous = None
        for n in steps:
            h = BOX / n
            kwargs = make_kwargs(h)
            counting = CountingGrid(density32, bounds32, albedo=albedo32, validate=False)
            counting.lookups = 0
            with VolumeSpy() as spy:
                sync(device)
                t0 = time.perf_counter()
                image = to_numpy(render_image(counting, rays32, h, light32, phase, **kwargs))
                sync(device)
                t_first = time.perf_counter() - t0
            err = rel_rmse(image, ref)
            if spy.built is None:
                shadow = kwargs["shadow"]
            else:
                shadow = ("volume " + "×".join(map(str, spy.shapes[0]))) if spy.built else "exact"
            row = dict(method=key, step=h, err=err, lookups=counting.lookups / n_rays, shadow=shadow,
                       t_first=t_first, t_volume=spy.seconds if spy.built else math.nan, kwargs=kwargs)
            result["rows"].append(row)
            jobs[(key, n)] = (lambda h=h, kwargs=kwargs: render_image(grid32, rays32, h, light32, phase, **kwargs))
            print(f"  {key:10s} {step_label(h):>6s}  shadow {shadow:20s} lookups/ray {row['lookups']:8.0f}  "
                  f"first run {t_first:7.3f} s  rel RMSE {err:.2e}", flush=True)
            if err <= args.stop_error:
                break
            if previous is not None and err < 0.03 and err > 0.85 * previous:
                print(f"  {key}: error stopped falling ({previous:.2e} -> {err:.2e}): sweep ends here", flush=True)
                break
            if t_first > args.max_config_s:
                print(f"  {key}: a run took {t_first:.0f} s > --max-config-s {args.max_config_s:g}: sweep ends here",
                      flush=True)
                break
            previous = err
    # ---- the frozen peer (benchmarks/peer.py: pure torch, one marched shadow ray per camera sample; the
    # plain march's answer to rounding) on the same rays, swept as the methods are.
    result["methods"].append(("peer", "frozen peer (pure torch, one shadow ray per camera sample)"))
    flat_o, flat_d = rays32.origins.reshape(-1, 3), rays32.directions.reshape(-1, 3)

    def peer_image(h):
        with torch.no_grad():
            radiance, _ = in_chunks(peer_single_scattering, flat_o, flat_d, PEER_SCATTER_CHUNK, density32, ALBEDO,
                                    bounds32, h, light_spec, G)
        return radiance[:, 0].reshape(rays32.shape).mean(dim=2)

    previous = None
    for n in steps:
        h = BOX / n
        sync(device)
        t0 = time.perf_counter()
        image = to_numpy(peer_image(h))
        sync(device)
        t_first = time.perf_counter() - t0
        err = rel_rmse(image, ref)
        result["rows"].append(dict(method="peer", step=h, err=err, lookups=math.nan, shadow="exact (per sample)",
                                   t_first=t_first, t_volume=math.nan, kwargs={}))
        jobs[("peer", n)] = lambda h=h: peer_image(h)
        print(f"  {'peer':10s} {step_label(h):>6s}  first run {t_first:7.3f} s  rel RMSE {err:.2e}", flush=True)
        if err <= args.stop_error or t_first > args.max_config_s or (
                previous is not None and err < 0.03 and err > 0.85 * previous):
            break
        previous = err
    # ---- the camera pass alone, a floor for any shadow strategy: the same march (skipping + early
    # termination) with no lights, through an emitting copy of the medium (emission = σ_t: one more channel),
    # at the steps of the exact-shadow sweep; it is paired with exact shadows' error at each step.
    emitting = CountingGrid(density32, bounds32, emission=density32[None], validate=False)
    for row in [r for r in result["rows"] if r["method"] == "exact"]:
        h = row["step"]
        emitting.lookups = 0
        camera_only(emitting, rays32, h)  # warm-up, and its lookups
        result["rows"].append(dict(method="camera only", step=h, err=row["err"], lookups=emitting.lookups / n_rays,
                                   shadow="none (no lights)", t_volume=math.nan, kwargs={}))
        jobs[("camera only", round(BOX / h))] = lambda h=h: camera_only(emitting, rays32, h)
    timings = time_rounds(jobs, device, args.repeats, f"{scene} {rays_np[0].shape[1]}×{rays_np[0].shape[0]}",
                          warmup=False)  # (each config ran once for its error)
    for row in result["rows"]:
        t, t_min = timings[(row["method"], round(BOX / row["step"]))]
        row["t"], row["t_min"] = t, t_min
    for key in [k for k, _ in result["methods"]] + ["camera only"]:
        rows = [r for r in result["rows"] if r["method"] == key]
        t1, how = time_to_target(rows)
        best = fastest_below(rows)
        result.setdefault("to_target", {})[key] = dict(t=t1, how=how, best=best)
    return result


def camera_only(grid, rays, step):
    with torch.no_grad():
        return tv.render(grid, rays, step).radiance


def pixel_reference(density, light_spec, width, samples_per_axis, step, use_mitsuba, args, device):
    """Pixel-integral reference: float64 exact shadows, ``samples_per_axis``² stratified rays per pixel."""
    origins, directions = make_rays(width, samples_per_axis, use_mitsuba)
    rays64 = tv.Rays(torch.from_numpy(origins).to(device), torch.from_numpy(directions).to(device))
    bounds64 = torch.tensor(SCATTERING_BOUNDS, dtype=torch.float64, device=device)
    grid64 = tv.DenseGrid(torch.from_numpy(density).to(device), bounds64,
                          albedo=torch.tensor(ALBEDO, dtype=torch.float64, device=device))
    return scattering_reference(grid64, rays64, step, tv_light(light_spec, torch.float64, device), tv.HenyeyGreenstein(G),
                     args.ref_max_samples, device, f"pixel integral ({samples_per_axis}×{samples_per_axis} rays/pixel)")


# --------------------------------------------------------------------------- Mitsuba


# --------------------------------------------------------------------------- output


def image_section(title, res, mit, pix, n_spp_axis):
    """Markdown lines of one image: summary, sweep table, time-to-1 % table, Mitsuba table."""
    to = res["to_target"]
    plain_t = to["plain"]["t"]
    best = best_method(res)
    lines = [f"### {title}", ""]
    summary = f"**time to 1 % RMSE: plain {fmt_s(plain_t)} s"
    if best is not None:
        summary += f", torchvol {fmt_s(to[best]['t'])} s ({best}: speed-up {fmt_x(plain_t / to[best]['t'])})"
    else:
        summary += ", torchvol: not reached"
    floor_t = to["camera only"]["t"]
    summary += f"; camera pass alone {fmt_s(floor_t)} s (speed-up ceiling {fmt_x(plain_t / floor_t)})"
    if mit is not None:
        summary += (f", Mitsuba {fmt_s(mit['t_target'])} s"
                    f"{' (extrapolated)' if mit['extrapolated'] else ''}"
                    f" ({fmt_x(mit['t_target'] / plain_t)} the plain march's)")
    lines += [summary + "**", ""]
    lines += [
        f"Reference: the same {res['n_rays']} rays, float64 exact shadows at step {step_label(res['ref_step'])}, no "
        f"early termination ({res['t_ref']:.0f} s with its check at {step_label(2 * res['ref_step'])}); "
        f"|R(2h) − R(h)| = {res['ref_diff']:.1e}, estimated own error {res['ref_err']:.1e}.",
        "",
    ]
    keys = [k for k, _ in res["methods"]] + ["camera only"]
    lines += markdown_table(
        ["method", "step", "shadows", "lookups/ray", "fwd ms median (min)", "light volume build ms (1st run)",
         "rel RMSE"],
        [[key, step_label(r["step"]), r["shadow"], (f"{r['lookups']:.0f}" if math.isfinite(r["lookups"]) else "—"), fmt_ms_min(r["t"], r["t_min"]),
          fmt_ms(r["t_volume"]), "(n/a)" if key == "camera only" else f"{r['err']:.2e}"]
         for key in keys for r in res["rows"] if r["method"] == key],
        "lllrrrr")
    cells = []
    for key in keys:
        b = to[key]["best"]
        fastest = "—" if b is None else f"{step_label(b['step'])}: {fmt_ms(b['t'])} ms, {b['err']:.1e}"
        speedup = plain_t / to[key]["t"] if math.isfinite(to[key]["t"]) and math.isfinite(plain_t) else math.nan
        label = "camera pass alone (floor)" if key == "camera only" else key
        cells.append([label, fmt_s(to[key]["t"]), to[key]["how"], fastest, "1×" if key == "plain" else fmt_x(speedup)])
    lines += [""] + markdown_table(["method", "time to 1 % (s)", "how", "fastest config ≤ 1 %",
                                    "speed-up vs plain at 1 %"], cells, "lrllr")
    lines += ["", "*camera pass alone*: the same camera march (skipping + early termination) with no lights through "
              "an emitting copy of the medium, timed at the steps of *exact* and paired with exact shadows' error "
              "there: the time any shadow strategy would need at the camera step where exact shadows reach 1 % if "
              "its shadows were free and exact (its speed-up is the most any shadow method can gain at this "
              "camera cost)."]
    if mit is not None:
        lines += [""]
        if pix is not None:
            lines += [
                f"Mitsuba against the pixel-integral reference (torchvol float64, exact shadows, {n_spp_axis}×"
                f"{n_spp_axis} stratified rays per pixel at step {step_label(pix['step'])}, {pix['t']:.0f} s; "
                f"estimated pixel-quadrature error {pix['quad_err']:.1e}; step error ≈ {pix['step_err']:.1e}, the change of "
                f"the {pix['base']}-ray image from step {step_label(pix['step'])} to {step_label(pix['step'] / 2)}). "
                f"torchvol's {pix['base']}-ray converged image differs from it by {pix['tv_vs_pixel']:.1e} "
                "(the pixel quadrature of its rays: a floor for its error against Mitsuba's pixel values, not "
                "counted above).",
                "",
            ]
        lines += markdown_table(
            ["Mitsuba spp", "time s (median of 2 seeds)", f"rel RMSE vs {mit['ref_label']}", "noise (2 seeds)"],
            [[r["spp"], f"{r['t']:.3g}", f"{r['err']:.2e}", f"{r['noise']:.2e}"] for r in mit["rows"]], "rrrr")
        lines += [
            "",
            f"Fits: noise = {mit['c_noise']:.3f} / √spp (RMSE vs reference: {mit['c_err']:.3f} / √spp); time = "
            f"{mit['intercept']:.3f} s + {mit['slope'] * 1e3:.3f} ms × spp. 1 % noise at spp ≈ "
            f"{mit['spp_target']:.0f} → {fmt_s(mit['t_target'])} s"
            f"{' (extrapolated beyond spp ' + str(mit['rows'][-1]['spp']) + ')' if mit['extrapolated'] else ''}. "
            f"RMSE against the reference not explained by the noise at spp {mit['rows'][-1]['spp']}: "
            f"{mit['beyond_noise']:.1e}.",
        ]
    lines.append("")
    return lines


def plot(path, panels, title):
    plt = pyplot()
    n_cols = 2 if len(panels) > 1 else 1
    n_rows = -(-len(panels) // n_cols)
    fig, axes = plt.subplots(n_rows, n_cols, figsize=(6.2 * n_cols, 4.8 * n_rows), squeeze=False)
    for ax in axes.flat[len(panels):]:
        ax.set_visible(False)
    for ax, (name, res, mit) in zip(axes.flat, panels):
        for i, (key, _) in enumerate(res["methods"]):
            rows = [r for r in res["rows"] if r["method"] == key]
            style = dict(color="k", lw=2) if key == "plain" else dict(color=f"C{i}")
            ax.loglog([r["t"] for r in rows], [r["err"] for r in rows], "o-", ms=4, label=key, **style)
            for r in rows:
                ax.annotate(f"{round(BOX / r['step'])}", (r["t"], r["err"]), textcoords="offset points",
                            xytext=(3, 3), fontsize=6, color=style["color"])
        floor = [r for r in res["rows"] if r["method"] == "camera only"]
        ax.loglog([r["t"] for r in floor], [r["err"] for r in floor], "^:", color="k", ms=3, lw=1,
                  label="camera pass alone (at exact's error)")
        if mit is not None:
            t = [r["t"] for r in mit["rows"]]
            ax.loglog(t, [r["noise"] for r in mit["rows"]], "s--", color="gray", ms=4, label="Mitsuba (noise)")
            ax.loglog(t, [r["err"] for r in mit["rows"]], "x", color="gray", label=f"Mitsuba vs {mit['ref_label']}")
            spp = np.geomspace(mit["rows"][0]["spp"], max(mit["spp_target"], mit["rows"][-1]["spp"]), 50)
            ax.loglog(mit["intercept"] + mit["slope"] * spp, mit["c_noise"] / np.sqrt(spp), ":", color="gray",
                      lw=1, label="Mitsuba fit c/√spp")
        ax.axhline(TARGET, color="r", lw=0.8, ls="--", label="1 %")
        ax.axhline(res["ref_err"], color="gray", lw=0.8, ls=":", label="reference error (est.)")
        ax.set_xlabel("time [s] (torchvol: forward; Mitsuba: render)")
        ax.set_ylabel("relative RMSE")
        ax.set_title(name, fontsize=9)
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=6, loc="upper right")
    save_figure(fig, path, title + "  (labels: step = 2/n)", fontsize=9)


# --------------------------------------------------------------------------- main


PARTS = {f"{light}-{size}": f"{light} light, {what}" for light in LIGHTS for size, what in (
    ("small", "small image (40×40 × 3×3 rays; quick 20×20 × 2×2)"),
    ("large", "large image (256×256 × 1 ray; quick 64×64)"))}


def bench_image(scene, size, density, sizes, cfg, args, device, steps):
    """One part: torchvol's sweep of one image, and Mitsuba's (with its pixel-integral reference on the
    small image). Returns (res, mit, pix); mit and pix None without Mitsuba."""
    light_spec = LIGHTS[scene]
    width, per_axis = sizes[size]
    print(f"\n== {scene}: {width}×{width} pixels × {per_axis}×{per_axis} rays", flush=True)
    t0 = time.perf_counter()
    rays_np = make_rays(width, per_axis, cfg.use_mitsuba)
    res = bench_torchvol(scene, density, light_spec, rays_np, args, device, steps)
    mit = pix = None
    if cfg.use_mitsuba:
        if size == "small":
            pix_step = 2 * res["ref_step"]
            pixel_ref, t_pix = pixel_reference(density, light_spec, width, cfg.pixel_axis, pix_step, cfg.use_mitsuba,
                                               args, device)
            # The 3×3 (2×2) image at the same step: pixel quadrature O(1/n²) -> error of the finer one.
            base, fine = per_axis**2, cfg.pixel_axis**2
            quad_err = rel_rmse(res["ref_coarse"], pixel_ref) * base / (fine - base)
            pix = dict(step=pix_step, t=t_pix, quad_err=quad_err, step_err=res["ref_diff"], base=base,
                       tv_vs_pixel=rel_rmse(res["ref"], pixel_ref))
            mit = bench_mitsuba(density, light_spec, width, cfg.spps, pixel_ref, "pixel-integral ref")
        else:
            mit = bench_mitsuba(density, light_spec, width, cfg.spps_large, res["ref"],
                                "1-ray ref (not a pixel integral)")
    print(f"  ({scene} {size}: {time.perf_counter() - t0:.0f} s)", flush=True)
    return res, mit, pix


def main():
    parser = benchmark_parser(
        __doc__, "32³ grid, 20×20 × 2×2 and 64×64 × 1 images, coarse reference: a smoke run (< 2 minutes)", PARTS,
        device_help="torch device of the torchvol renders (Mitsuba: CPU)",
        threads_help="torch.set_num_threads, also drjit's thread count for Mitsuba (default: torch's choice)")
    parser.add_argument("--skip-mitsuba", action="store_true", help="leave Mitsuba out")
    parser.add_argument("--scenes", nargs="+", choices=list(LIGHTS), default=list(LIGHTS),
                        help="lights (with --sizes: the parts, in this order)")
    parser.add_argument("--sizes", nargs="+", choices=["small", "large"], default=["small", "large"],
                        help="small: 40×40 × 3×3 rays (quick 20×20 × 2×2); large: 256×256 × 1 ray (quick 64×64)")
    parser.add_argument("--grid", type=int, help="density grid resolution (default 64, quick 32)")
    parser.add_argument("--steps", type=int, nargs="+",
                        help="steps swept, as divisions of the box side 2 (default 8 12 16 24 32 48 64 96 128 192 256; "
                             "quick 8 12 16 24 32 48 64)")
    parser.add_argument("--spacings", type=int, nargs="+", default=[32, 64],
                        help="fixed light-volume spacings 2/m (default 32 64)")
    parser.add_argument("--ref-steps", type=int, help="reference step 2/n (default 256, quick 128)")
    parser.add_argument("--stop-error", type=float, help="a method's sweep ends at the first step with an error at "
                                                         "most this (default 0.004, quick 0.005)")
    parser.add_argument("--max-config-s", type=float, default=30.0,
                        help="a method's sweep ends after a step whose first run takes longer (default 30)")
    parser.add_argument("--spp", type=int, nargs="+", help="Mitsuba spp, small image (default 4 16 64 256 1024; "
                                                           "quick 4 16 64)")
    parser.add_argument("--spp-large", type=int, nargs="+", help="Mitsuba spp, large image (default 1 4 16; quick 1 4)")
    parser.add_argument("--repeats", type=int, help="timed rounds after the untimed first run (default 3, quick 2)")
    parser.add_argument("--ref-max-samples", type=int, default=1 << 20, help="max_samples of the float64 references")
    parser.add_argument("--out-dir", default=None,
                        help="where to write scattering.md / .png (default benchmarks/results; quick: a temp dir)")
    args = parser.parse_args()

    t_start = time.perf_counter()
    quick = args.quick
    device, threads = apply_machine_options(args)
    n_grid = args.grid or (32 if quick else 64)
    steps = args.steps or ([8, 12, 16, 24, 32, 48, 64] if quick else [8, 12, 16, 24, 32, 48, 64, 96, 128, 192, 256])
    steps = sorted(set(steps))
    args.ref_steps = args.ref_steps or (128 if quick else 256)
    args.stop_error = args.stop_error or (0.005 if quick else 0.004)
    args.repeats = args.repeats or (2 if quick else 3)
    sizes = {"small": (20, 2) if quick else (40, 3), "large": (64, 1) if quick else (256, 1)}
    images = [(scene, size) for scene in args.scenes for size in args.sizes if f"{scene}-{size}" in args.parts]
    out_dir = output_dir(args.out_dir, quick, "torchvol_bench_scattering_quick")

    use_mitsuba = (not args.skip_mitsuba) and mitsuba_reference is not None and mitsuba_reference.available()
    cfg = argparse.Namespace(
        use_mitsuba=use_mitsuba,
        spps=args.spp or ([4, 16, 64] if quick else [4, 16, 64, 256, 1024]),
        spps_large=args.spp_large or ([1, 4] if quick else [1, 4, 16]),
        pixel_axis=4 if quick else 6,  # rays per pixel axis of the pixel-integral reference (small image)
    )
    if use_mitsuba:
        import drjit
        import mitsuba

        mitsuba_reference._mitsuba()
        drjit.set_thread_count(threads)
        mitsuba_line = (f"mitsuba {mitsuba.__version__} (drjit {drjit.__version__}), variant "
                        f"{mitsuba.variant()}, drjit threads {drjit.thread_count()}")
    else:
        why = "--skip-mitsuba" if args.skip_mitsuba else "not installed"
        mitsuba_line = f"mitsuba: not used ({why}); camera rays from the numpy twin of Mitsuba's sensor"
    info = machine_info(device, threads) + [mitsuba_line]
    print("\n".join(info), flush=True)

    density = scattering_density(n_grid)
    empty = float((density == 0).mean())
    print(f"density {n_grid}³: max {density.max():.2f}, mean {density.mean():.3f}, {100 * empty:.0f} % of cells "
          "exactly 0", flush=True)

    results = {}  # (scene, size) -> (res, mit, pix)
    for scene, size in images:
        results[(scene, size)] = bench_image(scene, size, density, sizes, cfg, args, device, steps)

    total = time.perf_counter() - t_start
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    md = markdown_header("Single scattering: time against error", info)
    md += [
        f"- reproduce: `{command_line()}` (from the repository root); total wall time {total:.0f} s, peak RSS "
        f"{peak_mb:.0f} MB",
        f"- scene: {n_grid}³ lumpy σ_t (peak {PEAK_DENSITY:g}, mean {density.mean():.2f}, {100 * empty:.0f} % of "
        f"cells exactly 0) in the box {SCATTERING_BOUNDS}, albedo {ALBEDO}, Henyey–Greenstein g = {G}; camera "
        f"{SCATTERING_CAMERA['origin']} → {SCATTERING_CAMERA['target']}, horizontal fov {SCATTERING_CAMERA['fov']:g}°; lights: "
        + "; ".join(f"{k} {v}" for k, v in LIGHTS.items() if k in {scene for scene, _ in images}),
        "- camera rays: " + ("Mitsuba's sensor (`mitsuba_reference.camera_rays`)" if use_mitsuba else
                             "numpy twin of Mitsuba's sensor (Mitsuba not used)")
        + "; a pixel's value is the mean of its rays (stratified film positions)",
        "- torchvol: float32, forward under torch.no_grad, default max_samples; step h = camera step = shadow "
        "step, 2/n of the box's longest side; methods: plain = `shadow='exact', skip_empty=False, "
        "stop_transmittance=0`; exact = `shadow='exact'` (skipping + early termination 1e-5); auto = "
        "`shadow='auto'` (default spacing); vol=h = `shadow='volume', light_volume_spacing=h`; vol 2/m = fixed "
        "spacing. 'shadows' is what the render used (for volumes: the lattice, nodes along u × v × depth); "
        "lookups/ray = density lookups (camera + shadow + light volume) per camera ray",
        f"- a method's sweep runs from coarse to fine and ends at the first step with rel RMSE ≤ {args.stop_error:g}, "
        f"when its error stops falling (< 15 % drop below 3 %), or after a first run > {args.max_config_s:g} s",
        f"- times: median (min) of {args.repeats} timed rounds over all configs of an image, after an untimed "
        "first run of each (which gives its error and lookups); speed-ups are ratios within one run",
        "- rel RMSE = RMS(image − ref) / RMS(ref) over all pixels; torchvol is measured against its own converged "
        "render of the same rays (see each image), Mitsuba against a pixel-integral reference (small image) or "
        "its two-seed noise (Mitsuba is unbiased: its error against the exact pixel values is its noise)",
        "- time to 1 %: log-log interpolation between the two steps that bracket 1 % (torchvol), "
        "t0 + a·(c/0.01)² from the fits noise = c/√spp and time = t0 + a·spp (Mitsuba)",
        "",
    ]
    md += ["## Summary", ""]
    for (scene, size), (res, mit, pix) in results.items():
        width, per_axis = sizes[size]
        to = res["to_target"]
        plain_t = to["plain"]["t"]
        best = best_method(res)
        rpp = per_axis * per_axis
        line = (f"- {scene}, {width}×{width} × {rpp} ray{'s' if rpp > 1 else ''}/pixel: time to 1 % RMSE: plain "
                f"{fmt_s(plain_t)} s")
        if best:
            line += f", torchvol {fmt_s(to[best]['t'])} s ({best}: speed-up {fmt_x(plain_t / to[best]['t'])})"
        floor_t = to["camera only"]["t"]
        line += f" [camera pass alone: {fmt_s(floor_t)} s, speed-up ceiling {fmt_x(plain_t / floor_t)}]"
        if mit is not None:
            line += (f", Mitsuba {fmt_s(mit['t_target'])} s{' (extrapolated)' if mit['extrapolated'] else ''}")
        md.append(line)
    md.append("")
    md += ["## Results", ""]
    for (scene, size), (res, mit, pix) in results.items():
        width, per_axis = sizes[size]
        md += image_section(f"{scene} light, {width}×{width} pixels × {per_axis}×{per_axis} rays", res, mit, pix,
                            cfg.pixel_axis)
    md_path = out_dir / "scattering.md"
    write_markdown(md_path, md)
    try:
        panels = [(f"{scene}, {sizes[size][0]}² × {sizes[size][1] ** 2} rays", res, mit)
                  for (scene, size), (res, mit, _) in results.items()]
        plot(out_dir / "scattering.png", panels,
             f"torchvol single scattering vs Mitsuba 3: {n_grid}³ grid, float32, {device}, "
             f"{threads} thread{'s' if threads > 1 else ''}")
        print(f"wrote {md_path} and {out_dir / 'scattering.png'}")
    except ImportError:
        print(f"wrote {md_path} (matplotlib not installed: no plot)")
    print(f"total wall time {time.perf_counter() - t_start:.0f} s")


if __name__ == "__main__":
    main()
