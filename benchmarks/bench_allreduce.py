"""What the gradient all-reduce of a multi-process fit costs per step (gloo, this machine).

``torchrun -m torchvol fit`` sums every fitted value's gradient over the processes once per
step, in one flat ``all_reduce`` of float32 (``torchvol.fit.distributed``). This times that
all-reduce for grids of 64³ … 256³ cells, one channel (density) and four (density + 3
emission channels), with 2 processes on this machine (gloo over loopback): median of
``--repeats`` after a warm-up. Usage::

    python benchmarks/bench_allreduce.py [--processes 2] [--repeats 10]
"""
import argparse
import os
import statistics
import sys
import time
from pathlib import Path

import torch
import torch.distributed as dist
import torch.multiprocessing as mp

sys.path.insert(0, str(Path(__file__).resolve().parent))
from harness import RESULTS, machine_info, markdown_header, markdown_table, write_markdown  # noqa: E402

SIZES = (64, 128, 256)
CHANNELS = (1, 4)


def worker(rank: int, world: int, repeats: int, port: int, queue) -> None:
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))
    torch.set_num_threads(1)
    dist.init_process_group("gloo", rank=rank, world_size=world)
    results = {}
    for size in SIZES:
        for channels in CHANNELS:
            flat = torch.ones(channels * size**3)
            dist.all_reduce(flat)  # warm-up
            times = []
            for _ in range(repeats):
                dist.barrier()
                started = time.perf_counter()
                dist.all_reduce(flat)
                times.append(time.perf_counter() - started)
            results[(size, channels)] = statistics.median(times)
    if rank == 0:
        queue.put(results)
    dist.destroy_process_group()


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--processes", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument("--port", type=int, default=29533)
    args = parser.parse_args()
    context = mp.get_context("spawn")
    queue = context.SimpleQueue()
    mp.start_processes(worker, args=(args.processes, args.repeats, args.port, queue), nprocs=args.processes,
                       join=True, start_method="spawn")
    results = queue.get()
    lines = markdown_header("Gradient all-reduce per step of a multi-process fit (gloo)",
                            machine_info(torch.device("cpu"), 1))
    lines += [f"- {args.processes} processes on this machine, loopback; float32, one flat all_reduce; "
              f"median of {args.repeats}", ""]
    lines += markdown_table(["grid", "channels", "MiB", "all-reduce ms"],
                            [[f"{size}³", channels, f"{4 * channels * size**3 / 2**20:.0f}", f"{1e3 * seconds:.1f}"]
                             for (size, channels), seconds in results.items()], "lrrr")
    write_markdown(RESULTS / "allreduce.md", lines)


if __name__ == "__main__":
    main()
