"""The GPU check: CUDA against CPU, a fit on CUDA and the peer comparison, as one printed table.

Runs, on a machine with one CUDA device, in about 8 minutes or less:

1. ``pytest tests/test_cuda.py``: every op, a render of each kind (absorption, emission, single
   scattering; defaults and the full march) and its gradients, the transmittance estimators and
   the tolerance pilot on CUDA against the CPU, float64, to rounding;
2. ``torchvol fit --device cuda --steps 200`` on the built-in demo (held-out PSNR, seconds), and
   the same fit on the CPU for comparison;
3. ``benchmarks/bench_peer.py --device cuda --quick --skip-mitsuba`` (torchvol against the frozen
   peer on the same GPU, in one run).

Each part has a time limit; a part that fails or runs out of time is a row that says so, and the
script exits non-zero. Writes nothing but a temporary folder (the fits' outputs) and
``benchmarks/results/peer_quick.md`` (the peer comparison's table).

Usage::

    python benchmarks/device_check.py            # on the GPU machine, from the repository root
    python benchmarks/device_check.py --skip-peer
"""
import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def run(command, timeout: float) -> tuple:
    """(return code, seconds, output tail) of ``command`` run from the repository root."""
    started = time.perf_counter()
    try:
        done = subprocess.run(command, cwd=ROOT, capture_output=True, text=True, timeout=timeout)
        code, output = done.returncode, done.stdout + done.stderr
    except subprocess.TimeoutExpired as expired:  # (its output may come back as bytes even with text=True)
        output = expired.stdout or ""
        code, output = "timeout", output.decode(errors="replace") if isinstance(output, bytes) else output
    return code, time.perf_counter() - started, output[-4000:]


def fit_row(device: str, out: Path, steps: int, timeout: float) -> list:
    code, seconds, output = run([sys.executable, "-m", "torchvol.fit.cli", "fit", "--out", str(out), "--steps",
                                 str(steps), "--device", device], timeout)
    if code != 0:
        return [f"fit {steps} steps, {device}", "FAILED" if code != "timeout" else "TIMEOUT", f"{seconds:.0f} s",
                output.strip().splitlines()[-1] if output.strip() else ""]
    metrics = json.loads((out / "metrics.json").read_text())
    final = metrics["final"]
    return [f"fit {steps} steps, {device}", "ok", f"{seconds:.0f} s ({metrics['fitting_seconds']:.0f} s fitting)",
            f"held-out PSNR {final['psnr']:.2f} dB"]


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--steps", type=int, default=200, help="fit steps (default 200)")
    parser.add_argument("--skip-peer", action="store_true", help="leave out the peer comparison")
    args = parser.parse_args(argv)

    import torch

    rows = []
    if not torch.cuda.is_available():
        print("no CUDA device: nothing to check", flush=True)
        return 1
    rows.append(["device", torch.cuda.get_device_name(0), f"torch {torch.__version__}", ""])
    code, seconds, output = run([sys.executable, "-m", "pytest", "-q", "tests/test_cuda.py", "-p", "no:cacheprovider"],
                                timeout=180)
    summary = next((line for line in reversed(output.splitlines()) if "passed" in line or "failed" in line), "")
    rows.append(["tests/test_cuda.py", "ok" if code == 0 else ("TIMEOUT" if code == "timeout" else "FAILED"),
                 f"{seconds:.0f} s", summary.strip("= ")])
    with tempfile.TemporaryDirectory() as folder:
        rows.append(fit_row("cuda", Path(folder) / "cuda", args.steps, timeout=150))
        rows.append(fit_row("cpu", Path(folder) / "cpu", args.steps, timeout=120))
    if not args.skip_peer:
        code, seconds, output = run([sys.executable, "benchmarks/bench_peer.py", "--device", "cuda", "--quick",
                                     "--skip-mitsuba"], timeout=150)
        table = [line for line in output.splitlines() if line.startswith("|")]
        rows.append(["bench_peer.py --quick (cuda)", "ok" if code == 0 else ("TIMEOUT" if code == "timeout"
                                                                            else "FAILED"),
                     f"{seconds:.0f} s", "benchmarks/results/peer_quick.md"])
        print("\n".join(table), flush=True)
    width = [max(len(str(r[i])) for r in rows) for i in range(4)]
    print("\n| part | result | time | detail |\n|---|---|---:|---|")
    for row in rows:
        print("| " + " | ".join(str(c).ljust(w) for c, w in zip(row, width)) + " |")
    failed = [r for r in rows[1:] if r[1] != "ok"]
    if failed:
        print("\n".join(f"\n{r[0]}: {r[1]}" for r in failed), flush=True)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
