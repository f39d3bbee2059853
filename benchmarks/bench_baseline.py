"""torchvol against a frozen commit of itself, timed in the same run: a baseline that stands still.

Speed goals stated as "N× today's" need "today" frozen: this script checks out a commit
(``--baseline``, default ``b7eaf4c``: torchvol before the frozen peer, the fused no-grad
march and error-controlled steps were added) into a git worktree, builds its extension there,
and times the same renders with it and with the working tree, in alternating subprocesses
(each imports one torchvol; the order alternates every round), on the same machine at the same
time. Work: the dense 128³ scene of ``bench_quadrature.py`` (``scenes.make_fields``), 256×256
camera rays (``scenes.make_rays``), step 2/256, background 1, torchvol's defaults:

* ``fwd``: ``tv.render`` under ``torch.no_grad`` (an evaluation render);
* ``fwd+bwd``: density and emission leaves, ``radiance.sum().backward()``.

Each worker runs one warm-up and ``--renders`` timed renders per job and reports their median;
the table gives, per job and version, the median over ``--rounds`` rounds of those medians
(and their min), and the ratio baseline / working tree. Values: the working tree's radiance,
transmittance and gradients against the baseline's (max abs difference, and whether bitwise).

Writes ``benchmarks/results/baseline.md``.

    python benchmarks/bench_baseline.py                      # b7eaf4c, 5 rounds (~4 min + a build)
    python benchmarks/bench_baseline.py --baseline <commit> --rounds 3
"""
import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
JOBS = ("fwd", "fwd+bwd")


def worker(source: str, renders: int, threads: int, out: str) -> None:
    """In a subprocess: import torchvol from ``source``, time the jobs, save outputs and times."""
    sys.path.insert(0, source)
    sys.path.insert(1, str(HERE))
    import torch

    torch.set_num_threads(threads)
    import torchvol as tv
    from scenes import BACKGROUND, BOUNDS, make_fields, make_rays

    assert Path(tv.__file__).resolve().is_relative_to(Path(source).resolve()), (tv.__file__, source)
    density, emission = make_fields(128, "cpu")
    rays = make_rays(256, "cpu")
    step = 2.0 / 256
    grid = tv.DenseGrid(density, BOUNDS, emission=emission)
    d, e = density.clone().requires_grad_(True), emission.clone().requires_grad_(True)

    def fwd():
        with torch.no_grad():
            o = tv.render(grid, rays, step, background=BACKGROUND)
        return {"radiance": o.radiance, "transmittance": o.transmittance}

    def fwd_bwd():
        d.grad = e.grad = None
        o = tv.render(tv.DenseGrid(d, BOUNDS, emission=e), rays, step, background=BACKGROUND)
        o.radiance.sum().backward()
        return {"grad_density": d.grad, "grad_emission": e.grad}

    result = {"times": {}, "outputs": {}}
    for name, job in zip(JOBS, (fwd, fwd_bwd)):
        result["outputs"].update({k: v.detach().clone() for k, v in job().items()})  # (also the warm-up)
        times = []
        for _ in range(renders):
            t0 = time.perf_counter()
            job()
            times.append(time.perf_counter() - t0)
        result["times"][name] = statistics.median(times)
    torch.save(result, out)


def build(commit: str, where: Path) -> Path:
    """A worktree of ``commit`` at ``where`` with its extension built in place (reused if present)."""
    if not (where / "torchvol").is_dir():
        subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", "-f", str(where), commit], check=True)
    if not list((where / "torchvol").glob("_C*.so")):
        print(f"building the extension of {commit} in {where} ...", flush=True)
        subprocess.run([sys.executable, "setup.py", "build_ext", "--inplace"], cwd=where, check=True,
                       stdout=subprocess.DEVNULL)
    return where


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--baseline", default="b7eaf4c", help="the frozen commit (default b7eaf4c)")
    parser.add_argument("--worktree", type=Path, default=None, help="where to check it out (default /tmp/torchvol-<commit>)")
    parser.add_argument("--rounds", type=int, default=5, help="rounds of one worker per version (default 5)")
    parser.add_argument("--renders", type=int, default=5, help="timed renders per job in a worker (default 5)")
    parser.add_argument("--threads", type=int, default=2, help="torch threads (default 2)")
    parser.add_argument("--out", type=Path, default=HERE / "results" / "baseline.md")
    parser.add_argument("--worker", nargs=2, metavar=("SOURCE", "OUT"), help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker:
        return worker(args.worker[0], args.renders, args.threads, args.worker[1])

    import torch

    from harness import command_line, machine_info, markdown_header, markdown_table, write_markdown

    t_start = time.perf_counter()
    commit = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", args.baseline], capture_output=True,
                            text=True, check=True).stdout.strip()
    base = build(commit, args.worktree or Path(tempfile.gettempdir()) / f"torchvol-{commit}")
    versions = {"baseline": str(base), "working tree": str(ROOT)}
    info = machine_info(torch.device("cpu"), args.threads)
    print("\n".join(info), flush=True)
    times = {v: {j: [] for j in JOBS} for v in versions}
    outputs = {}
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(args.rounds):
            order = list(versions) if r % 2 == 0 else list(reversed(versions))
            for v in order:
                out = os.path.join(tmp, f"{v.replace(' ', '_')}.pt")
                subprocess.run([sys.executable, __file__, "--worker", versions[v], out, "--renders", str(args.renders),
                                "--threads", str(args.threads)], check=True)
                result = torch.load(out)
                for j in JOBS:
                    times[v][j].append(result["times"][j])
                outputs.setdefault(v, result["outputs"])
                print(f"round {r + 1}: {v:12s} " + ", ".join(f"{j} {1e3 * result['times'][j]:.1f} ms" for j in JOBS),
                      flush=True)
    rows = []
    for j in JOBS:
        b, w = statistics.median(times["baseline"][j]), statistics.median(times["working tree"][j])
        rows.append([j, f"{1e3 * b:.1f} ({1e3 * min(times['baseline'][j]):.1f})",
                     f"{1e3 * w:.1f} ({1e3 * min(times['working tree'][j]):.1f})", f"{b / w:.2f}×"])
    diffs = []
    for k, ref in outputs["baseline"].items():
        new = outputs["working tree"][k]
        diffs.append([k, f"{float((new.double() - ref.double()).abs().max()):.1e}",
                      f"{float(ref.double().abs().max()):.2e}", "yes" if torch.equal(new, ref) else "no"])
    total = time.perf_counter() - t_start
    md = markdown_header(f"torchvol against its frozen commit {commit}", info) + [
        f"- reproduce: `{command_line()}`; total wall time {total:.0f} s (builds excluded)",
        f"- baseline: git {commit} built in {base}; working tree: {ROOT}",
        "- work: dense 128³ scene (`scenes.make_fields`), 256×256 rays (`scenes.make_rays`), step 2/256, "
        "background 1, defaults; fwd under torch.no_grad, fwd+bwd = density and emission leaves + "
        "radiance.sum().backward()",
        f"- times: per version and job, median (min) in ms over {args.rounds} rounds (alternating order) of each "
        f"worker's median of {args.renders} renders after a warm-up; speed-up = baseline / working tree",
        "",
    ]
    md += markdown_table(["job", "baseline ms", "working tree ms", "speed-up"], rows, "lrrr")
    md += ["", "Values, working tree against the baseline:", ""]
    md += markdown_table(["output", "max abs Δ", "max abs value", "bitwise equal"], diffs, "lrrl")
    md.append("")
    write_markdown(args.out, md)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
