"""What the benchmarks share: the machine header, the timing protocol, memory measurement, tables.

* **Header**: :func:`machine_info` (torch / torchvol versions, where torchvol came from and its
  git commit, device, threads, load average; a warning when the machine is too busy for
  multi-threaded timings), :func:`command_line` (the command that reproduces a run).
* **Timing**: :func:`time_rounds` (a warm-up round over all jobs, then timed rounds, the order
  alternating; median and min of each job), :func:`paired` (back-to-back pairs of two jobs,
  which one goes first alternating) and :func:`median_ci` (the median of the pairs' ratios with
  a distribution-free ~95 % interval).
* **Memory** (CPU): peak RSS (VmHWM) and its reset, :func:`measured` (time and peak of one
  call), :func:`run_worker` (a configuration in a fresh subprocess of the benchmark).
* **Work**: :class:`CountingGrid` counts field lookups.
* **Output**: :func:`step_label`, :func:`fmt_ms`, :func:`markdown_header`, :func:`markdown_table`,
  :func:`write_markdown`, :func:`output_dir`; plots: :func:`pyplot`, :func:`save_figure`.
* **Options**: :func:`benchmark_parser` (``--quick``, ``--parts``: the tables a script can
  make, ``--device``, ``--threads``), :func:`apply_machine_options`.

The benchmarks run as scripts from the repository root (``python benchmarks/bench_*.py``),
which puts this folder on ``sys.path``.
"""
import argparse
import ctypes
import gc
import json
import math
import os
import platform
import resource
import shlex
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import NamedTuple

import torch

import torchvol as tv

RESULTS = Path(__file__).resolve().parent / "results"


# --------------------------------------------------------------------------- header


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


def machine_info(device, threads) -> list:
    """Header lines: versions, device, threads, extension, load average, and a warning when the
    machine is too busy for multi-threaded timings (printed to stderr too)."""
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
        f"load average at start {load_average()}",
    ]
    load = os.getloadavg()[0]
    if device.type == "cpu" and threads > 1 and load > (os.cpu_count() or 1) - 0.5:
        warning = (f"WARNING: load average {load:.1f} with {os.cpu_count()} cores and {threads} torch threads: "
                   "multi-threaded timings on a busy machine stall at every parallel region; use --threads 1 or a "
                   "quiet machine")
        print(warning, file=sys.stderr)
        info.append(warning)
    return info


def load_average() -> str:
    return " ".join(f"{x:.2f}" for x in os.getloadavg())


def command_line() -> str:
    """The command of this run, as run from the repository root: ``python benchmarks/<script> <args>``."""
    return f"python benchmarks/{Path(sys.argv[0]).name}" + "".join(" " + shlex.quote(a) for a in sys.argv[1:])


# --------------------------------------------------------------------------- options


def benchmark_parser(doc: str, quick: str = None, parts: dict = None, device: bool = True, device_help: str = None,
                     threads_help: str = "torch.set_num_threads (default: torch's choice)", threads_default=None):
    """An argparse parser described by the first paragraph of ``doc`` (the script's docstring), with
    ``--quick`` (its help ``quick``) where given, ``--parts`` where ``parts`` ({name: what it
    measures}) is, ``--device`` (default cpu) unless ``device`` is False, and ``--threads``
    (default ``threads_default``, None: torch's choice)."""
    parser = argparse.ArgumentParser(description=doc.split("\n\n")[0])
    if quick:
        parser.add_argument("--quick", action="store_true", help=quick)
    if parts:
        add_parts_option(parser, parts)
    if device:
        parser.add_argument("--device", default="cpu", help=device_help)
    parser.add_argument("--threads", type=int, default=threads_default, help=threads_help)
    return parser


def apply_machine_options(args) -> tuple:
    """Set torch's threads from ``args.threads`` (if given): (device, threads)."""
    if args.threads:
        torch.set_num_threads(args.threads)
    return torch.device(getattr(args, "device", "cpu")), torch.get_num_threads()


def add_parts_option(parser, parts: dict):
    """``--parts`` (default all of ``parts``, {name: what it measures}), the help listing them."""
    listing = "; ".join(f"{name}: {what}" for name, what in parts.items())
    parser.add_argument("--parts", nargs="+", choices=list(parts), default=list(parts), metavar="PART",
                        help=f"parts to run (default all, in this order): {listing}".replace("%", "%%"))


# --------------------------------------------------------------------------- timing


def sync(device):
    if device is not None and device.type == "cuda":
        torch.cuda.synchronize(device)


def time_rounds(jobs: dict, device, repeats: int, label: str, warmup: bool = True) -> dict:
    """{key: (median, min)} wall times (s) of the callables in ``jobs``.

    One warm-up round over all jobs (unless ``warmup`` is False: the caller ran them), then
    ``repeats`` timed rounds, the order alternating, so that a slow spell of a shared machine
    spreads over every job instead of skewing a few.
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


class Pairs(NamedTuple):
    ratios: list  #: base time / other time, per pair
    differences: list  #: other time - base time (s), per pair
    base_times: list
    other_times: list


def paired(base, other, n: int, device) -> Pairs:
    """Times of n pairs of ``base`` and ``other`` run back to back, which of the two goes first
    alternating, after one untimed run of each: a slow spell of the machine then hits both sides
    of a pair, which the rounds of :func:`time_rounds` (minutes apart) cannot promise."""
    base(), other()
    pairs = Pairs([], [], [], [])
    for i in range(n):
        t = {}
        for key, f in (((0, base), (1, other)) if i % 2 == 0 else ((1, other), (0, base))):
            sync(device)
            t0 = time.perf_counter()
            f()
            sync(device)
            t[key] = time.perf_counter() - t0
        pairs.ratios.append(t[0] / t[1])
        pairs.differences.append(t[1] - t[0])
        pairs.base_times.append(t[0])
        pairs.other_times.append(t[1])
    return pairs


def median_ci(values) -> tuple:
    """Median of ``values`` and a distribution-free ~95 % confidence interval for it (order
    statistics j and n + 1 - j with j the largest rank where P(Binomial(n, 1/2) < j) <= 2.5 %;
    n >= 6 for that: below, the range of the values, which covers less): (median, lo, hi)."""
    v = sorted(values)
    n = len(v)
    below, j = 0, 0  # 2^n P(Binomial(n, 1/2) < j), in integers
    while j < n and 40 * (below + math.comb(n, j)) <= 2 ** n:
        below += math.comb(n, j)
        j += 1
    lo, hi = (v[j - 1], v[n - j]) if j >= 1 else (v[0], v[-1])
    return statistics.median(v), lo, hi


# --------------------------------------------------------------------------- memory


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
    pre-exec address space's high-water mark at execve), so a subprocess of a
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


def settled_rss_kb() -> int:
    """The RSS after a garbage collection and :func:`malloc_trim`: a baseline for peaks."""
    gc.collect()
    malloc_trim()
    return current_rss_kb()


def measured(run, device=None, base_kb=None) -> tuple:
    """(result, seconds, peak MB) of one call of ``run``: the peak RSS during the call (VmHWM, reset
    before it) above ``base_kb``, by default the RSS before the call (:func:`settled_rss_kb`)."""
    if base_kb is None:
        base = settled_rss_kb()
    else:
        base = base_kb
        gc.collect()
        malloc_trim()
    reset_peak_rss()
    sync(device)
    t0 = time.perf_counter()
    out = run()
    sync(device)
    seconds = time.perf_counter() - t0
    return out, seconds, max(0, peak_rss_kb() - base) / 1024


def run_worker(script, flag: str, cfg: dict, failed: dict, what: str = "worker") -> dict:
    """Run ``script flag <cfg as JSON>`` in a fresh Python process; the JSON of its last stdout line,
    or ``failed`` (with the error on stderr) if it fails."""
    proc = subprocess.run([sys.executable, str(Path(script).resolve()), flag, json.dumps(cfg)],
                          capture_output=True, text=True, check=False)
    if proc.returncode != 0:
        print(f"  {what} failed ({proc.returncode}): {proc.stderr.strip()[-400:]}", file=sys.stderr)
        return dict(failed)
    return json.loads(proc.stdout.strip().splitlines()[-1])


# --------------------------------------------------------------------------- work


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


# --------------------------------------------------------------------------- output


def step_label(step: float, box: float = 2.0) -> str:
    """``2/n`` where the step divides the box side ``box`` into a whole number n, else the step."""
    n = box / step
    return f"2/{round(n)}" if abs(n - round(n)) < 1e-9 else f"{step:.4g}"


def fmt_ms(t) -> str:
    """Seconds as ms: whole ms from 0.1 s, one decimal below; "—" for None or not finite."""
    return "—" if t is None or not math.isfinite(t) else (f"{t * 1e3:.0f}" if t >= 0.0995 else f"{t * 1e3:.1f}")


def fmt_ms_min(t, t_min) -> str:
    """``median (min)`` in ms, as :func:`fmt_ms`."""
    return f"{fmt_ms(t)} ({fmt_ms(t_min)})"


def markdown_table(header, rows, align) -> list:
    """Lines of a markdown table: ``header`` cells, ``rows`` of cells (str() of each), ``align`` one
    letter a column, "l" (left) or "r" (right)."""
    assert len(align) == len(header), (align, header)
    lines = ["| " + " | ".join(header) + " |", "|" + "".join("---:|" if a == "r" else "---|" for a in align)]
    return lines + ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]


def markdown_header(title: str, info: list) -> list:
    """The first lines of a report: ``# title`` and the machine header ``info`` as a list."""
    return [f"# {title}", ""] + [f"- {line}" for line in info]


def output_dir(out_dir, quick: bool, name: str) -> Path:
    """``out_dir`` if given, else a temporary folder for a ``--quick`` run (so that a smoke run leaves
    the results alone), else ``RESULTS``; created."""
    path = Path(out_dir) if out_dir else (Path(tempfile.gettempdir()) / name if quick else RESULTS)
    path.mkdir(parents=True, exist_ok=True)
    return path


def pyplot():
    """matplotlib.pyplot on the Agg backend (ImportError without matplotlib)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save_figure(fig, path, title=None, fontsize=10, dpi=120):
    """Title, lay out, save and close a figure."""
    if title is not None:
        fig.suptitle(title, fontsize=fontsize)
    fig.tight_layout()
    fig.savefig(path, dpi=dpi)
    pyplot().close(fig)


def write_markdown(path, lines) -> str:
    """Join ``lines`` into one text ending in a single newline, print it and write it to ``path``."""
    text = "\n".join(lines).rstrip("\n") + "\n"
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)
    print()
    print(text)
    return text
