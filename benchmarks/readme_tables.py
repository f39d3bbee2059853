"""Copy the benchmark tables from benchmarks/results/*.md into README.md's Benchmarks section.

Run from the repository root after the three benchmarks (all at one git commit, which it checks):
``python benchmarks/readme_tables.py``. The prose around the tables is written here.
"""
import re


def table_after(text, marker):
    lines = text[text.index(marker):].splitlines()
    out, started = [], False
    for line in lines[1:]:
        if line.startswith('|'):
            out.append(line); started = True
        elif started:
            break
    return "\n".join(out)


def main():
    readme = open('README.md').read()
    q = open('benchmarks/results/quadrature.md').read()
    t = open('benchmarks/results/tracking.md').read()
    s = open('benchmarks/results/scattering.md').read()
    commit = re.search(r"git ([0-9a-f]{7})", t).group(1)
    assert commit == re.search(r"git ([0-9a-f]{7})", q).group(1) == re.search(r"git ([0-9a-f]{7})", s).group(1)
    quad_table = table_after(q, '- total benchmark wall time')
    order_table = table_after(q, 'Observed convergence order')
    ray_order_table = table_after(q, 'Ray order (midpoint')
    sparse = table_after(t, '### sparse')
    dense = table_after(t, '### dense')
    m = open('benchmarks/results/memory.md').read()
    memory_commit = re.search(r"git ([0-9a-f]{7})", m).group(1)
    memory_table = table_after(m, 'Peak RSS')
    memory_pairs = m[m.index('Time of recomputing'):].split('\n')[0]
    f = open('benchmarks/results/fit.md').read()
    fit_commit = re.search(r"git ([0-9a-f]{7})", f).group(1)
    fit_table = table_after(f, '- plain loop (frozen)')
    fit_reach = f[f.index('torchvol fit reaches'):].split('\n')[0]
    a = open('benchmarks/results/allreduce.md').read()
    allreduce_table = table_after(a, '- 2 processes')
    summary = s[s.index('## Summary'):].split('\n## ')[0].replace('## Summary', '').strip()
    est = table_after(t, '## 3. Transmittance estimators')
    dense_build = re.findall(r"build: ([0-9.]+) \(", t)[1]
    pairs = table_after(t, '### dense: each configuration')
    pair_lines = [line for line in pairs.splitlines() if line.startswith('| skipping')]
    extra = {line.split(' | ')[0][2:]: (line.split(' | ')[3].split(' ')[0], line.split(' | ')[4].rstrip(' |'))
             for line in pair_lines}
    extra_skip, extra_et = extra['skipping'], extra['skipping + early termination']
    start = readme.index('## Benchmarks')
    end = readme.index('## Layout')
    new = f'''## Benchmarks

Run on this project's 2-core CPU machine (torch 2.13 CPU, 2 threads, C++ extension built), the
renderer's tables all at git {commit}; each script prints its table and writes it, with plots, to `benchmarks/results/`
(where the scene, the reference and the timing protocol are spelled out). Times are medians of
rounds over all configurations; speed-ups are ratios within one run (the dense tracking scene's
also in back-to-back pairs, which this shared machine's noise calls for). Reproduce with
`.venv/bin/python benchmarks/bench_quadrature.py` (or `bench_tracking.py`, `bench_scattering.py`,
`bench_memory.py`, `bench_fit.py`, `bench_allreduce.py`; a few minutes each).

**Fitting the built-in demo** (`bench_fit.py`, git {fit_commit}, one thread: `torchvol fit`'s
defaults from an all-zero grid against a frozen plain loop — a softplus grid at the final 64³,
Adam at lr 0.3 decaying 10×, TV 1e-4, as `examples/fit_density.py` writes it — on the same data,
batch of 4096 rays and 1000-step schedule; held-out PSNR on the 4 test views):

{fit_table}

{fit_reach}

![Held-out PSNR against fitting time](benchmarks/results/fit.png)

**Gradient all-reduce of a multi-process fit** (`bench_allreduce.py`: gloo, 2 processes on
this machine, one flat float32 `all_reduce` per step):

{allreduce_table}

**Quadrature: time against error** (`bench_quadrature.py`; 128³ heterogeneous density + 3-channel
emission, 256×256 rays, float32, error against a float64 reference at step 2/4096; early
termination off):

{quad_table}

Measured convergence order (radiance, transmittance in brackets):

{order_table}

Ray order (midpoint, step 2/256; the same rays shuffled, as a random training batch is; render
reorders incoherent batches and puts the results back, bitwise the same radiance):

{ray_order_table}

**Memory: forward and forward+backward against image size** (`bench_memory.py`, git {memory_commit};
the quadrature scene at step 2/256, early termination off; peak RSS over the built scene, a fresh
process each). With more than one chunk of `max_samples` lookups, the backward marches each chunk
again instead of keeping every chunk's intermediates (*recompute*, the default); *keep* is the
old behaviour, run up to 512² only:

{memory_table}

{memory_pairs} What still grows with the image is per-ray state (a few hundred bytes a ray),
not samples. The first recomputing backward in a process also imports torch's compiler stack
(about 3 s, once).

**Empty-space skipping and early termination** (`bench_tracking.py`; 128³ grids, 256×256 rays,
step 2/256; differences against the full march; *walk* is the interval placement alone):

Sparse scene (2.3 % of coarse cells occupied; forward+backward restores every skipped node's
gradient, which costs a scatter per skipped node, as a kept one's does):

{sparse}

Forward: several times faster than the full march. Forward + backward: about the full march's
time, since the backward of a skipped node costs a scatter, as a kept one's does (the gradients
are the full march's). Training-time skipping that is fast in the backward too is the
`tv.OccupancyGrid` opt-in (its empty cells get no gradient).

Dense scene (every cell occupied, no ray dark enough to stop):

{dense}

The same dense configurations in back-to-back pairs with the full march (median ratio of the
pairs, ~95 % interval; *extra placement* is the only work that differs, timed alone):

{pairs}


On the dense scene nothing can be skipped and no ray can stop, and render finds that out before
it builds a MajorantGrid ({dense_build} ms, not paid here) or searches for stops (~3 ms): skipping
alone from the density's minimum (one pass over the grid: {extra_skip[0]} ms, {extra_skip[1]} of the
forward pass), early termination from a bound of each ray's optical depth on an 8³ grid of
footprint maxima (a pass over the grid and a short walk per ray: {extra_et[0]} ms with the
defaults, {extra_et[1]}); then it marches every step, which is the full march's work. Whole renders
of the same work vary by more than that from run to run here, so the pairs' intervals reach 1×,
but the check is not free. (Each benchmark's goals and whether they are met are listed in
`benchmarks/results/`.)

Transmittance estimators on a 64³ medium, 4096 rays (RMSE against float64 quadrature at step 2/8192):

{est}

**Single scattering: time to 1 % RMSE** (`bench_scattering.py`; 64³ lumpy medium, albedo 0.8,
HG g = 0.5; rays from Mitsuba's sensor; *plain* = one marched shadow ray per camera sample, no
skipping, no early termination, no caching; Mitsuba 3 `scalar_rgb` `volpath` max_depth=2, its time
to 1 % extrapolated from its measured noise ∝ 1/√spp):

{summary}

The camera march alone, which any shadow method must pay, is already a large part of torchvol's
time at 1 % (the "ceiling" above is the plain march's time over it).

'''
    open('README.md', 'w').write(readme[:start] + new + readme[end:])
    print("README benchmarks from", commit)


if __name__ == "__main__":
    main()
