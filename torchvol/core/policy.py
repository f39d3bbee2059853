"""``PlacementPolicy``: every tuning constant of a march, in one object.

A march's answer is fixed by its arguments (step, rule, skipping, stop, tolerance); the policy
decides how it is computed: which walk, whether rays are reordered, fused or recomputed, how a
tolerance's pilot samples. Each field says in one line why it exists and names the benchmark
that measured it (``benchmarks/results/special_cases.md`` for the special cases, which each gain
at least 10 % on the workload named there; ``benchmarks/results/placement_policy.md`` for the
measurements behind the values).
"""
import dataclasses

__all__ = ["PlacementPolicy", "DEFAULT_POLICY"]


@dataclasses.dataclass(frozen=True)
class PlacementPolicy:
    """The tuning constants of a march. Pass one as ``render(..., policy=...)`` (or to
    ``transmittance``) to change them; the defaults are :data:`DEFAULT_POLICY`. Except for the
    ``tolerance_*`` fields, which shape the pilot of ``tolerance=`` (its answer stays within the
    tolerance asked for), none changes a value beyond early termination's bound: they change the
    time an answer takes.

    Attributes:
        skip_min_empty_fraction: skip empty space only where at least this fraction of the
            (pooled) coarse cells is empty; below it the walk costs more than it saves
            (special_cases: ``skip_threshold``, ``holes``).
        skip_min_empty_fraction_with_gradient: the same where the skipped intervals' gradients
            are restored in the backward, which still visits each skipped node
            (``skip_threshold_grad``, ``half_bwd``).
        skip_group_cells: the skipping walk passes empty stretches of about this many coarse
            cells with one lookup (``groups``, ``sparse``).
        stop_check_cells: before searching where rays stop, each ray's optical depth is bounded
            on a grid of about this many cells along the longest axis; if no ray can reach the
            stop, every step is marched without a majorant grid or the search (``stop_check``,
            ``image256``).
        small_march_samples_per_cell: without a given ``majorant``, a march of fewer samples than
            this fraction of a voxel grid's cells builds no majorant grid and marches every step
            (exact): the build would cost more than skipping could save (``small_march``, ``preview``).
        sort_rays_mean_gap: rays are reordered (their results put back) when consecutive rays'
            entry and exit points are on average farther apart than this fraction of the box, so
            that consecutive lookups share cached cells (``sort``, ``fit256``).
        sort_rays_min_grid_bytes: ... and only for voxel grids of at least this many bytes:
            smaller ones stay in the cache in any order (placement_policy.md).
        sort_rays_min_rays: ... and only for batches of at least this many rays: a sort costs
            more than a few rays' lookups save (a tolerance's pilot: ``sort_small``, ``tolerance``).
        sort_key_bits: bits per coordinate of the sort key (six coordinates: entry and exit points).
        sort_check_rays: how many leading rays judge whether a batch is already coherent.
        recompute_chunks_in_backward: a march of several chunks recomputes each chunk in the
            backward (torch.utils.checkpoint) instead of keeping every chunk's intermediates:
            the memory of a few chunks whatever the number of rays (bench_memory.py).
        fuse_without_grad: a march without an autograd graph on a voxel grid without lights runs
            as one C++ pass per ray (:func:`torchvol.ops.march_rays`, the same values)
            (``fused``, ``image``).
        fuse_min_lookups_per_voxel: the fused pass reads a channels-last copy of the fields,
            refilled per render; a render of fewer lookups per voxel marches unfused, looking
            the fields up in place (the same bits; renders within
            :func:`torchvol.reuse_prepared_fields`, and renders without emission, always fuse)
            (``fuse_small``, ``preview``).
        stack_min_points_per_cell: the unfused march of a voxel grid with emission looks density
            and emission up together in a channels-last copy when it looks up at least this many
            points per cell, and in place otherwise (``stack_never``, ``rgb64``; ``stack_always``,
            ``rgb256``). :class:`~torchvol.DenseGrid` reads it from :data:`DEFAULT_POLICY` (the
            medium protocol's ``sampler`` takes no policy).
        tolerance_pilot_rays: rays of the pilot marches of ``tolerance=`` (spread evenly over
            the rays that meet the box) (bench_tolerance.py).
        tolerance_start_cells: the pilot's first step, in voxels of a voxel medium (else in 1/32
            of the box's longest side) (bench_tolerance.py).
        tolerance_safety: the chosen step aims at this fraction of ε: the pilot's estimate
            scatters a little (tests/march/test_tolerance.py: within 2x of ε).
        tolerance_max_step_fraction: the largest step, as a fraction of the box's longest side
            (a homogeneous medium is exact at any step).
        tolerance_min_shadow_scale: the finest shadow resolution the pilot chooses, as a
            fraction of its finest (light volumes grow with the cube of their resolution).
        tolerance_pilot_volume_nodes: the most nodes a light volume of the pilot has (coarser
            beyond: a point light's perspective lattice at one voxel's spacing of a 64³ grid has
            4.3 M; bench_tolerance.py).
    """

    skip_min_empty_fraction: float = 0.1
    skip_min_empty_fraction_with_gradient: float = 0.8
    skip_group_cells: int = 4
    stop_check_cells: int = 8
    small_march_samples_per_cell: float = 1.0 / 8
    sort_rays_mean_gap: float = 1.0 / 16
    sort_rays_min_grid_bytes: int = 1 << 20
    sort_rays_min_rays: int = 1024
    sort_key_bits: int = 5
    sort_check_rays: int = 4096
    recompute_chunks_in_backward: bool = True
    fuse_without_grad: bool = True
    fuse_min_lookups_per_voxel: float = 0.03
    stack_min_points_per_cell: float = 0.3
    tolerance_pilot_rays: int = 512
    tolerance_start_cells: int = 4
    tolerance_safety: float = 0.8
    tolerance_max_step_fraction: float = 0.25
    tolerance_min_shadow_scale: float = 0.5
    tolerance_pilot_volume_nodes: int = 1 << 20


#: The policy a march uses unless told otherwise.
DEFAULT_POLICY = PlacementPolicy()
