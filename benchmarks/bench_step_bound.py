"""What steps chosen per segment of a ray could gain over one step, at most: an oracle bound.

``render(..., tolerance=ε)`` chooses one step per batch. Choosing steps per coarse cell (finer
where the field curves, coarser where the ray is dark) is the lever the tolerance goal counts on;
this script measures how far it can reach on the benchmark scenes before anyone builds it, by
giving the choice an *oracle*: the error each segment actually makes.

Each ray inside the box is cut into segments of ``--segment`` voxels (from its entry; the last
one shorter). For each segment k the oracle measures, in float64, the change of the ray's radiance
when that segment alone is marched as one midpoint interval instead of finely (64 intervals):

    c_k = T_k (S_k' − S_k) + (t_k' / t_k − 1) B_k

(T_k: transmittance at the segment's entry, S_k / S_k': its own emitted radiance fine / coarse, t_k
/ t_k': its transmittance fine / coarse, B_k: the radiance from behind it, background included).
With m_k equal intervals in the segment its error is ≈ c_k / m_k², and the allocation that
minimises the intervals for a given sum of |errors| is m_k ∝ |c_k|^(1/3): m_k = max(1, ⌈λ |c_k|^(1/3)⌉),
swept over λ. The marches that result are measured against the reference like any other (the signs
of the c_k may cancel or not: the table gives the achieved error, not the model's).
``transmittance`` does the same with what a march knows before it looks at the field's
curvature, w_k = T_k (1 − t_k) (a segment's share of the light that reaches the camera).

The table compares the intervals each needs (with empty-space skipping, intervals whose midpoint
density is 0 are not counted: an ideal skip) for the same error, interpolated log-log over the
sweeps, and turns that into the least time any per-segment choice could take: the 'floor' (a render
at the largest step a tolerance can choose, bench_tolerance.py: what every render pays) plus the
fixed step's time above the floor times the ratio of intervals, with no pilot at all. Times are
torchvol's float32 renders of the same 128² rays in this run (median of ``--repeats``).

Error: relative RMS radiance over all the rays (those that miss count with their background)
against float64 midpoint at step 2/4096, as in bench_tolerance.py.

    python benchmarks/bench_step_bound.py            # dense and sparse 128³, 128² rays
    python benchmarks/bench_step_bound.py --quick    # 64² rays, one segment length
"""
import math
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_tolerance import SETTINGS, fixed_time_at, timed  # noqa: E402
from harness import benchmark_parser, command_line, machine_info, markdown_header, markdown_table, output_dir, write_markdown  # noqa: E402
from scenes import BACKGROUND, BOUNDS, make_fields, make_rays, sparse_fields  # noqa: E402

import torchvol as tv  # noqa: E402
from torchvol.march.functional import clip_rays  # noqa: E402
from torchvol.march.quadrature import composite_rays  # noqa: E402
from torchvol.ops import segmented_cumsum, segmented_sum  # noqa: E402
from torchvol.march.tolerance import pilot_step, relative_rms  # noqa: E402

PARTS = {"dense": "the dense 128³ scene", "sparse": "the sparse 128³ scene"}
#: Intervals per segment of the fine march the oracle compares against.
FINE = 64
#: Rays per chunk of the float64 marches (the reference has ~4000 intervals a ray).
CHUNK = 1024
ERRORS = (1e-3, 1e-4, 1e-5)
UNIFORM = (8, 12, 16, 24, 32, 48, 64, 96, 128, 192, 256, 384, 512, 768, 1024)
LAMBDAS = tuple(round(1.5 ** i, 2) for i in range(21))  # 1 ... 3325


class Rays64:
    """The rays that meet the box, in float64: entry point, unit direction, length inside."""

    def __init__(self, rays: tv.Rays):
        origins, directions = rays.origins.reshape(-1, 3).double(), rays.directions.reshape(-1, 3).double()
        directions = directions / directions.norm(dim=1, keepdim=True)
        t_near, length = clip_rays(origins, directions, torch.tensor(BOUNDS, dtype=torch.float64))
        self.total = origins.shape[0]
        hit = self.hit = length > 0
        self.entry = (origins + t_near[:, None] * directions)[hit]
        self.direction, self.length = directions[hit], length[hit]


def segments_per_ray(length: torch.Tensor, segment: float) -> torch.Tensor:
    """`(R,)` segments of ``segment`` from each ray's entry (the last shorter; at least one)."""
    return torch.ceil(length / segment).long().clamp_min(1)


def intervals(length: torch.Tensor, segment: float, pieces=None):
    """Packed intervals of rays of ``length`` `(R,)`: segments of ``segment`` from the entry (the last
    shorter), segment k cut into ``pieces[k]`` equal intervals (None: 1). Returns (start, length,
    ray of each, offsets `(R + 1,)`, segments per ray)."""
    n_seg = segments_per_ray(length, segment)
    ray = torch.repeat_interleave(torch.arange(length.numel()), n_seg)
    first = torch.cumsum(n_seg, 0) - n_seg
    k = torch.arange(ray.numel()) - first[ray]
    seg_start = k * segment
    seg_len = torch.minimum(length[ray] - seg_start, torch.tensor(segment, dtype=torch.float64)).clamp_min(0)
    if pieces is not None:
        seg = torch.repeat_interleave(torch.arange(ray.numel()), pieces)
        j = torch.arange(seg.numel()) - (torch.cumsum(pieces, 0) - pieces)[seg]
        width = seg_len[seg] / pieces[seg]
        seg_start, seg_len, ray = seg_start[seg] + j * width, width, ray[seg]
    counts = torch.bincount(ray, minlength=length.numel())
    offsets = torch.cat([counts.new_zeros(1), torch.cumsum(counts, 0)])
    return seg_start, seg_len, ray, offsets, n_seg


def march(grid, entry, direction, start, length, ray, offsets):
    """Midpoint march of packed intervals of rays from ``entry`` along ``direction`` `(R, 3)`: (own
    emitted radiance `(R, C)`, optical depth `(R,)`, intervals with density > 0)."""
    mid = start + 0.5 * length
    fields = grid.sample(entry[ray] + mid[:, None] * direction[ray], None)
    density = fields.density.reshape(-1)
    emitted, depth, _ = composite_rays(density, length, mid, offsets, fields.emission)
    return emitted, depth, int((density > 0).sum())


def chunks(rays: Rays64):
    for i in range(0, rays.length.numel(), CHUNK):
        yield torch.arange(i, min(i + CHUNK, rays.length.numel()))


def radiance(grid, rays: Rays64, plan):
    """Radiance `(R, C)` of every ray and the intervals counted; ``plan(rows) -> intervals(...)``."""
    out, counted = [], 0
    for rows in chunks(rays):
        start, length, ray, offsets, _ = plan(rows)
        emitted, depth, n = march(grid, rays.entry[rows], rays.direction[rows], start, length, ray, offsets)
        out.append(emitted + torch.exp(-depth)[:, None] * BACKGROUND)
        counted += n
    return torch.cat(out), counted


def segment_weights(grid, rays: Rays64, segment: float):
    """Per segment of every ray: the oracle's |c_k| and the transmittance share T_k (1 − t_k), in the
    order of ``intervals(rays.length, segment)``."""
    oracle, light = [], []
    for rows in chunks(rays):
        start, length, ray, seg_off, _ = intervals(rays.length[rows], segment)
        # Each segment marched as a ray of its own: one interval, then FINE.
        entry = rays.entry[rows][ray] + start[:, None] * rays.direction[rows][ray]
        direction = rays.direction[rows][ray]
        each = torch.arange(start.numel())
        coarse, tau_c, _ = march(grid, entry, direction, start * 0, length, each, torch.arange(start.numel() + 1))
        j = torch.arange(FINE, dtype=torch.float64)
        fine, tau_f, _ = march(grid, entry, direction, (j[None, :] * (length / FINE)[:, None]).reshape(-1),
                               (length / FINE).repeat_interleave(FINE), each.repeat_interleave(FINE),
                               torch.arange(start.numel() + 1) * FINE)
        entry_t = torch.exp(-segmented_cumsum(tau_f, seg_off))  # T_k
        mine = entry_t[:, None] * fine
        exit_t = torch.exp(-segmented_sum(tau_f, seg_off))[ray]  # the ray's transmittance through the box
        behind = torch.stack([segmented_cumsum(mine[:, c].contiguous(), seg_off, reverse=True)
                              for c in range(mine.shape[1])], 1) + (exit_t * BACKGROUND)[:, None]
        c = entry_t[:, None] * (coarse - fine) + torch.expm1(tau_f - tau_c)[:, None] * behind
        oracle.append(c.norm(dim=1))
        light.append(entry_t * -torch.expm1(-tau_f))
    return torch.cat(oracle), torch.cat(light)


def samples_at(sweep, error):
    """Intervals a sweep [(intervals, error)] needs for ``error``: where it first gets there, from its
    fewest intervals on (log-log between the two runs around it; None if it never does)."""
    points = sorted(sweep)
    for (n0, e0), (n1, e1) in zip(points, points[1:]):
        if e0 >= error >= e1 > 0:
            w = math.log(error / e0) / math.log(e1 / e0)
            return math.exp(math.log(n0) + w * (math.log(n1) - math.log(n0)))
    return None


def scene_rows(name, density, emission, width, segments, repeats):
    grid64 = tv.DenseGrid(density.double(), BOUNDS, emission=emission.double())
    rays32 = make_rays(width, "cpu")
    rays = Rays64(rays32)
    share = rays.length.numel() / rays.total

    def image(value):  # every ray, in the rays' order: those that miss see the background exactly
        full = torch.full((rays.total, value.shape[1]), BACKGROUND, dtype=torch.float64)
        full[rays.hit] = value.double()
        return full

    def error(value):
        return relative_rms(image(value), image(reference))

    t0 = time.perf_counter()
    reference, _ = radiance(grid64, rays, lambda rows: intervals(rays.length[rows], 2.0 / 4096))
    print(f"{name}: {rays.length.numel()} rays meet the box ({share:.0%}); reference {time.perf_counter() - t0:.1f} s",
          flush=True)
    uniform = []
    for n in UNIFORM:
        value, count = radiance(grid64, rays, lambda rows: intervals(rays.length[rows], 2.0 / n))
        uniform.append((count, error(value)))
    # torchvol's float32 renders of the same rays: the fixed sweep's times and the floor.
    grid = tv.DenseGrid(density, BOUNDS, emission=emission)
    with torch.no_grad():
        fixed = []
        for n in UNIFORM:
            out, t = timed(lambda: tv.render(grid, rays32, 2.0 / n, **SETTINGS), repeats)
            fixed.append({"error": relative_rms(out.radiance.reshape(-1, 3), image(reference)), "t": t})
        _, floor = timed(lambda: tv.render(grid, rays32, pilot_step(grid, largest=True), **SETTINGS), repeats)
    rows = []
    for cells in segments:
        segment = cells * 2.0 / density.shape[-1]
        oracle, light = segment_weights(grid64, rays, segment)
        sweeps = {"uniform": uniform}
        # Pieces are in segment order over all rays; each chunk of rays takes its own.
        seg_first = torch.cat([torch.zeros(1, dtype=torch.long), torch.cumsum(segments_per_ray(rays.length, segment), 0)])
        for what, w in (("oracle", oracle), ("transmittance", light)):
            w = (w / w.max()).pow(1.0 / 3.0)
            sweeps[what] = []
            for lam in LAMBDAS:
                pieces = torch.clamp(torch.ceil(lam * w), min=1).long()

                def plan(rows, pieces=pieces):
                    return intervals(rays.length[rows], segment, pieces[seg_first[rows[0]]:seg_first[rows[-1] + 1]])

                value, count = radiance(grid64, rays, plan)
                sweeps[what].append((count, error(value)))
                if sweeps[what][-1][1] < min(ERRORS) / 2:
                    break
        for target in ERRORS:
            n_u = samples_at(uniform, target)
            t_fixed = fixed_time_at(fixed, target)
            for what in ("oracle", "transmittance"):
                n_a = samples_at(sweeps[what], target)
                ratio = None if n_u is None or n_a is None else n_a / n_u
                least = None if ratio is None or t_fixed is None else floor + (t_fixed - floor) * ratio
                rows.append([name, f"{cells}", what, f"{target:g}", "" if n_u is None else f"{n_u:.0f}",
                             "" if n_a is None else f"{n_a:.0f}", "" if ratio is None else f"{ratio:.2f}",
                             "" if t_fixed is None else f"{1e3 * t_fixed:.1f}", f"{1e3 * floor:.1f}",
                             "" if least is None else f"{1e3 * least:.1f}",
                             "" if least is None else f"{least / t_fixed:.2f}×"])
        print(f"{name}, segments of {cells} voxels done", flush=True)
    return rows


def main(argv=None):
    parser = benchmark_parser(__doc__, quick="64² rays, segments of 4 voxels, 1 repeat", parts=PARTS, device=False)
    parser.add_argument("--width", type=int, default=None, help="rays per image side (default 128; quick 64)")
    parser.add_argument("--segment", type=int, nargs="+", default=None,
                        help="segment lengths in voxels (default 4 8 16; quick 4)")
    parser.add_argument("--repeats", type=int, default=None, help="timed renders per step (default 5; quick 1)")
    parser.add_argument("--out-dir", type=Path, default=None, help="where the table goes")
    args = parser.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    width = args.width or (64 if args.quick else 128)
    segments = args.segment or ([4] if args.quick else [4, 8, 16])
    repeats = args.repeats or (1 if args.quick else 5)
    info = machine_info(torch.device("cpu"), torch.get_num_threads())
    rows = []
    if "dense" in args.parts:
        rows += scene_rows("dense", *make_fields(128, "cpu"), width, segments, repeats)
    if "sparse" in args.parts:
        rows += scene_rows("sparse", *sparse_fields(128, "cpu"), width, segments, repeats)
    header = ["scene", "segment (voxels)", "steps from", "error", "intervals, one step", "intervals, per segment",
              "ratio", "fixed ms", "floor ms", "least ms", "least / fixed"]
    lines = markdown_header("Steps per segment: an oracle bound", info) + [
        f"{width}² rays, 128³ grids with 3 emission channels, midpoint, no early termination; error = relative RMS "
        "radiance against float64 at step 2/4096. 'intervals': of the float64 marches, those with density > 0 at "
        "the midpoint, for that error (log-log over each sweep). 'least ms' = floor + (fixed − floor) × ratio: "
        f"no pilot, every interval as cheap as a fixed step's; times are torchvol's float32 renders (median of "
        f"{repeats}). 'oracle' knows each segment's error; 'transmittance' knows only where light is lost. A blank: "
        "the sweep never gets to that error between its runs (a segment has at least one interval, so short "
        "segments cannot reach the largest errors).", "",
    ]
    lines += markdown_table(header, rows, ["l", "r", "l", "r", "r", "r", "r", "r", "r", "r", "r"])
    lines += ["", f"`{command_line()}`"]
    out = output_dir(args.out_dir, args.quick, "step_bound")
    write_markdown(out / ("step_bound_quick.md" if args.quick else "step_bound.md"), lines)


if __name__ == "__main__":
    main()
