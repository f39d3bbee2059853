"""``torch.compile`` of a training step with ``tv.render`` inside (docs/compile.md).

A compiled step gives the eager step's loss and gradients: bitwise with ``backend="aot_eager"``
(the same ATen kernels and C++ ops run, only traced), to float32 rounding with the default
inductor backend (which generates its own kernels for the elementwise and reduction glue). The
graph and graph-break counts of every row of docs/compile.md's table are asserted, so that page
cannot go stale silently.

Tracing is slow (3-10 s per configuration on the project's 2-core machine): without the inductor
test the file takes ~46 s; that test adds ~9 s with a warm inductor cache and ~23 s with a cold
one (it compiles C++ kernels). Deselect it with ``-k "not inductor"``.
"""
from pathlib import Path

import pytest
import torch
import torch._dynamo
from torch._dynamo.testing import CompileCounterWithBackend

import torchvol as tv

DOC = Path(__file__).resolve().parents[2] / "docs" / "compile.md"

# Dynamo warns that it traces through render's lru_cache'd signature check (docs/compile.md).
pytestmark = pytest.mark.filterwarnings("ignore:Dynamo detected a call to a `functools.lru_cache`:UserWarning")

needs_extension = pytest.mark.skipif(not tv.has_extension(), reason="torchvol._C not built")

BOUNDS = [[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]]
STEP_SIZE = 0.05

#: The render settings of docs/compile.md's table: the defaults (empty-space skipping, early
#: termination at T < 1e-5), and every step marched.
SETTINGS = {
    "defaults": {},
    "skip_empty=False, stop_transmittance=0": {"skip_empty": False, "stop_transmittance": 0.0},
}

#: Every step skips as a forward would (the sparse scene's pooled cells are ~70 % occupied: with
#: the default skip_min_empty_fraction_with_gradient, 0.8, its training step marches in full).
SKIPPING = tv.PlacementPolicy(skip_min_empty_fraction_with_gradient=0.1)

#: The scenes of docs/compile.md's table (16³ grid, 3 emission channels, 256 rays from one point).
SCENES = ("dense", "sparse", "dense + sun", "sparse + sun")


def make_scene(scene: str, n: int = 16, n_rays: int = 256, seed: int = 0):
    """(density (n, n, n), emission (3, n, n, n), origins, directions (R, 3), lights, albedo, target (R, 3)).

    ``dense``: a Gaussian blob, > 0 everywhere (nothing to skip); ``sparse``: the same cut to exact
    zeros (density and emission) outside a ball of radius 0.7, so that skipping drops intervals and
    their gradients are restored; ``+ sun``: a directional light and albedo 0.8 (single scattering).
    """
    g = torch.Generator().manual_seed(seed)
    z = torch.linspace(-1, 1, n)
    zz, yy, xx = torch.meshgrid(z, z, z, indexing="ij")
    r = (xx**2 + yy**2 + zz**2).sqrt()
    density = 2.0 * torch.exp(-3 * r**2)
    emission = torch.rand(3, n, n, n, generator=g) * 0.5
    if scene.startswith("sparse"):
        inside = r < 0.7
        density, emission = density * inside, emission * inside
    origins = torch.tensor([0.0, 0.0, -3.0]).expand(n_rays, 3).clone()
    directions = torch.cat([torch.rand(n_rays, 2, generator=g) * 1.4 - 0.7, torch.full((n_rays, 1), 3.0)], dim=1)
    lights, albedo = [], None
    if scene.endswith("+ sun"):
        lights, albedo = [tv.DirectionalLight(direction=[0.3, 0.2, -1.0], irradiance=[1.0, 0.9, 0.8])], 0.8
    target = torch.full((n_rays, 3), 0.5)
    return density, emission, origins, directions, lights, albedo, target


def make_step(lights, albedo, target, settings):
    """The training step of the issue: grid and rays built inside, render, squared error."""

    def step(density, emission, rays_o, rays_d):
        grid = tv.DenseGrid(density, BOUNDS, emission=emission, albedo=albedo, validate=False)
        rays = tv.Rays(rays_o, rays_d, validate=False)
        out = tv.render(grid, rays, STEP_SIZE, lights=lights, background=1.0, validate=False, policy=SKIPPING,
                        **settings)
        return ((out.radiance - target) ** 2).mean()

    return step


def loss_and_grads(step, density, emission, origins, directions):
    density = density.clone().requires_grad_()
    emission = emission.clone().requires_grad_()
    loss = step(density, emission, origins, directions)
    loss.backward()
    return loss.detach(), density.grad, emission.grad


def captured_ops(counter: CompileCounterWithBackend) -> set:
    """Names of the torchvol ops traced into the compiled graphs (through their fake kernels)."""
    return {str(node.target) for graph in counter.graphs for node in graph.graph.nodes
            if node.op == "call_function" and "torchvol" in str(node.target)}


@pytest.fixture(autouse=True)
def fresh_dynamo():
    # Each test compiles from scratch: no cache entries (or recompile limits) carried over.
    torch._dynamo.reset()
    yield
    torch._dynamo.reset()


def documented_counts() -> dict:
    """{(scene, settings): (graphs, graph breaks)} from the table of docs/compile.md."""
    counts = {}
    for line in DOC.read_text().splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) >= 4 and cells[0] in SCENES and cells[1].strip("`") in SETTINGS:
            counts[(cells[0], cells[1].strip("`"))] = (int(cells[2]), int(cells[3]))
    return counts


#: The rows of docs/compile.md's table (plain marches of sparse scenes trace as the dense ones do).
ROWS = [
    ("dense", "defaults"),
    ("sparse", "defaults"),
    ("dense + sun", "defaults"),
    ("sparse + sun", "defaults"),
    ("dense", "skip_empty=False, stop_transmittance=0"),
    ("dense + sun", "skip_empty=False, stop_transmittance=0"),
]

#: Each row's count is checked once: by the compiled runs below for some (the graphs a counting
#: aot_eager backend receives are the graphs ``torch._dynamo.explain`` counts: checked equal on
#: every row when this was written), by ``explain`` itself for the others. Tracing costs 3-9 s a
#: row on the project's machine, so no row is traced twice.
COMPILED_ROWS = [ROWS[0], ROWS[5]]
TRAINED_ROW = ROWS[3]
EXPLAINED_ROWS = [ROWS[1], ROWS[2], ROWS[4]]


def ids(rows):
    return [f"{scene}|{settings}" for scene, settings in rows]


def test_doc_table_has_every_row():
    assert set(documented_counts()) == set(ROWS)
    assert sorted(COMPILED_ROWS + [TRAINED_ROW] + EXPLAINED_ROWS) == sorted(ROWS)


def check_graph_count(compiled_graphs: int, scene: str, settings: str) -> None:
    graphs, breaks = documented_counts()[(scene, settings)]
    assert compiled_graphs == graphs == breaks + 1, (
        f"docs/compile.md says {graphs} graphs ({breaks} breaks) for {scene} with {settings}; "
        f"torch.compile made {compiled_graphs}: update the table and the reasons in docs/compile.md"
    )


@pytest.mark.slow
@pytest.mark.parametrize("scene, settings", COMPILED_ROWS, ids=ids(COMPILED_ROWS))
def test_compiled_step_is_bitwise_eager_with_aot_eager(scene, settings):
    density, emission, origins, directions, lights, albedo, target = make_scene(scene)
    step = make_step(lights, albedo, target, SETTINGS[settings])
    expected = loss_and_grads(step, density, emission, origins, directions)
    counter = CompileCounterWithBackend("aot_eager")
    got = loss_and_grads(torch.compile(step, backend=counter), density, emission, origins, directions)
    # aot_eager traces the same ATen kernels and C++ ops and runs them in the same order: the
    # numbers are the eager ones to the bit (a wrong branch or a lost gradient term would not be).
    for name, a, b in zip(("loss", "density.grad", "emission.grad"), expected, got):
        assert torch.equal(a, b), f"{name}: max abs diff {(a - b).abs().max().item():.3e}"
    if tv.has_extension():
        # The C++ ops are traced into the graphs (their fake kernels), not run around them.
        ops = captured_ops(counter)
        assert any("trilinear" in op for op in ops) and any("composite_rays" in op for op in ops), ops
        check_graph_count(counter.frame_count, scene, settings)


@pytest.mark.slow
def test_compiled_training_loop_with_fresh_rays_is_bitwise_eager():
    """Three SGD steps on a sparse grid with a sun (skipping, early termination, single
    scattering), a new ray batch each: the sample counts change from step to step, so dynamo
    recompiles with dynamic shapes (symbolic sizes through the fake kernels). The losses and the
    trained grids stay those of the eager loop, bitwise (aot_eager)."""
    scene, settings = TRAINED_ROW
    density0, emission0, origins, _, lights, albedo, target = make_scene(scene)
    step = make_step(lights, albedo, target, SETTINGS[settings])
    graphs_of_first_step = []

    def train(fn, counter=None, steps=3):
        density, emission = density0.clone().requires_grad_(), emission0.clone().requires_grad_()
        optimizer = torch.optim.SGD([density, emission], lr=1.0)
        losses = []
        for i in range(steps):
            g = torch.Generator().manual_seed(100 + i)
            directions = torch.cat([torch.rand(origins.shape[0], 2, generator=g) * 1.4 - 0.7,
                                    torch.full((origins.shape[0], 1), 3.0)], dim=1)
            optimizer.zero_grad()
            loss = fn(density, emission, origins, directions)
            loss.backward()
            optimizer.step()
            with torch.no_grad():
                density.clamp_(min=0)
            losses.append(loss.detach())
            if counter is not None and i == 0:
                graphs_of_first_step.append(counter.frame_count)
        return torch.stack(losses), density.detach(), emission.detach()

    expected = train(step)
    counter = CompileCounterWithBackend("aot_eager")
    got = train(torch.compile(step, backend=counter), counter)
    for name, a, b in zip(("losses", "density", "emission"), expected, got):
        assert torch.equal(a, b), f"{name}: max abs diff {(a - b).abs().max().item():.3e}"
    assert counter.frame_count > graphs_of_first_step[0]  # the later batches did recompile
    if tv.has_extension():
        check_graph_count(graphs_of_first_step[0], scene, settings)


@pytest.mark.slow
@needs_extension
@pytest.mark.parametrize("scene, settings", EXPLAINED_ROWS, ids=ids(EXPLAINED_ROWS))
def test_graph_break_count_is_documented(scene, settings):
    graphs, breaks = documented_counts()[(scene, settings)]
    density, emission, origins, directions, lights, albedo, target = make_scene(scene)
    step = make_step(lights, albedo, target, SETTINGS[settings])
    explanation = torch._dynamo.explain(step)(
        density.clone().requires_grad_(), emission.clone().requires_grad_(), origins, directions
    )
    sites = sorted({f"{Path(b.user_stack[-1].filename).name}:{b.user_stack[-1].lineno}"
                    for b in explanation.break_reasons if b.user_stack})
    assert (explanation.graph_count, explanation.graph_break_count) == (graphs, breaks), (
        f"docs/compile.md says {graphs} graphs / {breaks} breaks for {scene} with {settings}; "
        f"torch._dynamo.explain counts {explanation.graph_count} / {explanation.graph_break_count} "
        f"(break sites: {', '.join(sites)}): update the table and the reasons in docs/compile.md"
    )


@pytest.mark.slow
@pytest.mark.filterwarnings("ignore:`torch.jit.script_method` is deprecated:DeprecationWarning")  # inductor's import
def test_compiled_step_matches_eager_with_inductor():
    """The default backend. Inductor generates C++ kernels for the glue between the torchvol ops
    (the loss, the background term, their backward) with its own evaluation order, vectorised
    reductions and contractions, so float32 results differ from eager by about an ulp (measured:
    < 1e-7 of the largest value, loss and gradients). rtol 1e-5 (and atol 1e-5 of the largest
    value, for entries near 0) is ~100 ulps: far above that rounding, far below any real error (a
    wrong placement branch or a dropped gradient term is > 1e-3 relative)."""
    density, emission, origins, directions, lights, albedo, target = make_scene("dense")
    step = make_step(lights, albedo, target, SETTINGS["skip_empty=False, stop_transmittance=0"])
    expected = loss_and_grads(step, density, emission, origins, directions)
    got = loss_and_grads(torch.compile(step), density, emission, origins, directions)
    for name, a, b in zip(("loss", "density.grad", "emission.grad"), expected, got):
        torch.testing.assert_close(b, a, rtol=1e-5, atol=1e-5 * a.abs().max().item(), msg=name)


@pytest.mark.slow
@pytest.mark.parametrize("settings", ["defaults", "skip_empty=False, stop_transmittance=0"])
def test_dense_step_compiles_with_dynamic_output_shapes_captured(settings):
    """With dynamo told to capture data-dependent output sizes (fewer graph breaks), the dense step
    still compiles and stays bitwise eager. It failed while the fake kernel of occupied_intervals
    asked for a dynamic size that none of its outputs used (PendingUnbackedSymbolNotFound)."""
    density, emission, origins, directions, lights, albedo, target = make_scene("dense")
    step = make_step(lights, albedo, target, SETTINGS[settings])
    expected = loss_and_grads(step, density, emission, origins, directions)
    torch._dynamo.reset()
    with torch._dynamo.config.patch(capture_dynamic_output_shape_ops=True, capture_scalar_outputs=True):
        got = loss_and_grads(torch.compile(step, backend="aot_eager"), density, emission, origins, directions)
    for name, a, b in zip(("loss", "density.grad", "emission.grad"), expected, got):
        assert torch.equal(a, b), f"{name}: max abs diff {(a - b).abs().max().item():.3e}"


@pytest.mark.slow
def test_exact_shadows_compile_bitwise():
    # Exact shadow rays: segmented_sum's backward passes segment_broadcast its output size
    # (total=), so AOTAutograd can trace that backward (docs/compile.md); eager's numbers, bit for bit.
    density, emission, origins, directions, lights, albedo, target = make_scene("sparse + sun")
    step = make_step(lights, albedo, target, dict(shadow="exact"))
    expected = loss_and_grads(step, density, emission, origins, directions)
    torch._dynamo.reset()  # (the eager run above traced nothing; compile from scratch)
    got = loss_and_grads(torch.compile(step, backend="aot_eager"), density, emission, origins, directions)
    for a, b in zip(expected, got):
        assert torch.equal(a, b)
