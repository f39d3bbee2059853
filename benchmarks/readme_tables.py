"""Copy the renderer's benchmark tables from benchmarks/results/*.md into benchmarks/README.md.

Run from the repository root after the renderer's benchmarks (bench_quadrature, bench_tracking,
bench_scattering, bench_peer and bench_memory, all at one git commit, which it checks):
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
    readme = open('benchmarks/README.md').read()
    q = open('benchmarks/results/quadrature.md').read()
    t = open('benchmarks/results/tracking.md').read()
    s = open('benchmarks/results/scattering.md').read()
    p = open('benchmarks/results/peer.md').read()
    commit = re.search(r"git ([0-9a-f]{7})", t).group(1)
    assert commit == re.search(r"git ([0-9a-f]{7})", q).group(1) == re.search(r"git ([0-9a-f]{7})", s).group(1) \
        == re.search(r"git ([0-9a-f]{7})", p).group(1), "run the renderer's benchmarks at one commit"
    peer_emission = table_after(p, 'Differences: max abs over all rays')
    peer_scattering = table_after(p, 'The peer against torchvol')
    peer_mitsuba = table_after(p, 'Mitsuba 3 (`volpath`') if 'Mitsuba 3 (`volpath`' in p else ''
    quad_peer = [line for line in q.splitlines() if line.startswith('peer (frozen):')]
    quad_peer = quad_peer[0] if quad_peer else ''
    quad_table = table_after(q, '- total benchmark wall time')
    order_table = table_after(q, 'Observed convergence order')
    ray_order_table = table_after(q, 'Ray order (midpoint')
    sparse = table_after(t, '### sparse')
    dense = table_after(t, '### dense')
    m = open('benchmarks/results/memory.md').read()
    memory_commit = re.search(r"git ([0-9a-f]{7})", m).group(1)
    assert memory_commit == commit, "run bench_memory.py at the renderer's commit too"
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
    # (the fitting sections after the renderer's tables are written by hand, from their results)
    start = readme.index("Run on this project's")
    end = readme.index('**Fitting data it was not tuned on**')
    new = f'''Run on this project's 2-core CPU machine (torch 2.13 CPU, 2 threads, C++ extension built), the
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
this machine, one flat float32 `all_reduce` of the whole gradient: what a dense gradient costs; a
step's gradient that its rays leave mostly zero travels as (index, value) pairs instead,
docs/fitting.md §5):

{allreduce_table}

**torchvol against a frozen pure-torch peer** (`bench_peer.py`; `benchmarks/peer.py` is volume
rendering as a PyTorch3D / NeRF-style user writes it — `(N, S)` batches of uniform steps,
`grid_sample`, log-space transmittance, one marched shadow ray per camera sample — kept as it is so
that ratios against it stand still; it solves torchvol's midpoint discretisation, so at one step
both agree to rounding). Absorption–emission on the quadrature scene (dense) and the tracking
scene (sparse), 256×256 rays, step 2/256, torchvol's defaults:

{peer_emission}

Single scattering to 1 % RMSE on the scattering scene (256×256 rays; each method at its coarsest
step of 2/24 … 2/64 at ≤ 1 %), and Mitsuba 3 to 1 % from its noise law:

{peer_scattering}

{peer_mitsuba}

**Quadrature: time against error** (`bench_quadrature.py`; 128³ heterogeneous density + 3-channel
emission, 256×256 rays, float32, error against a float64 reference at step 2/4096; early
termination off; *peer (frozen)* rows: the peer above at the same steps):

{quad_table}

{quad_peer}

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

Memory is kept in two places, both described in docs/design.md §6: the fused march's
channels-last copy (per density tensor), and a pool of large gradient volumes (3 per size, 256 MB
at most), which a training process holds once it has stepped (a 256² fwd+bwd step on 128³ faulted
in ~200 MB of fresh pages each time before the pool, ~9 MB with it); the table includes both.

{memory_pairs} What still grows with the image is per-ray state (a few hundred bytes a ray),
not samples. The first recomputing backward in a process also imports torch's compiler stack
(about 3 s, once).

**Empty-space skipping and early termination** (`bench_tracking.py`; 128³ grids, 256×256 rays,
step 2/256; differences against the full march; *walk* is the interval placement alone; the
frozen peer's row on the same work):

Sparse scene (2.3 % of coarse cells occupied; forward+backward restores every skipped node's
gradient: one C++ pass places, weights and scatters the skipped nodes, holding none of them):

{sparse}

Forward: several times faster than the full march. Forward + backward: the gradients are the
full march's, so every skipped node still costs a scatter (without lookups or per-node memory).
Training-time skipping that drops those gradients is the `tv.OccupancyGrid` opt-in (its empty
cells get no gradient).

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
skipping, no early termination, no caching (the peer's answer: `benchmarks/results/scattering.md`
has the peer's own sweep beside it); Mitsuba 3 `scalar_rgb` `volpath` max_depth=2, its time
to 1 % extrapolated from its measured noise ∝ 1/√spp):

{summary}

The camera march alone, which any shadow method must pay, is already a large part of torchvol's
time at 1 % (the "ceiling" above is the plain march's time over it).

'''
    open('benchmarks/README.md', 'w').write(readme[:start] + new + readme[end:])
    print("README benchmarks from", commit)


if __name__ == "__main__":
    main()
