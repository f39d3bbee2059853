// torchvol._C: the operator schemas and an (empty) Python module so that
// `import torchvol._C` loads the shared library and runs the registrations.
// Python wrappers call the ops through torch.ops.torchvol.<op> (torchvol/ops/),
// where their fake (meta) kernels, autograd formulas and torch twins live too.
#include <Python.h>
#include <torch/library.h>

extern "C" {
PyObject* PyInit__C(void) {
  static struct PyModuleDef module_def = {
      PyModuleDef_HEAD_INIT, "_C", /*doc=*/nullptr, /*size=*/-1, /*methods=*/nullptr};
  return PyModule_Create(&module_def);
}
}

#ifdef _OPENMP
constexpr bool kCompiledWithOpenMP = true;
#else
constexpr bool kCompiledWithOpenMP = false;
#endif

TORCH_LIBRARY(torchvol, m) {
  // Whether the extension was compiled with OpenMP: at::parallel_for is a header
  // template, so without it every op here runs on one thread (setup.py's flags).
  m.def("compiled_with_openmp() -> bool", []() { return kCompiledWithOpenMP; });
  // Slab test of rays against one axis-aligned box. Returns the parametric
  // interval [t_near, t_far] of each ray inside the box, t_near clamped to 0
  // (rays starting inside), both 0 for rays that miss.
  m.def("ray_box_intersect(Tensor origins, Tensor directions, Tensor bounds) -> (Tensor, Tensor)");
  // Sort keys (R,) int64 of rays by where they cross the box: the 6-D Morton code of their
  // entry and exit points, `bits` bits per coordinate; misses last (ray_order.cpp).
  m.def(
      "ray_order_keys(Tensor origins, Tensor directions, Tensor t_near, Tensor path_length, Tensor bounds, "
      "int bits) -> Tensor");
  // Empty-space skipping and early termination: which of each ray's fixed-step
  // intervals touch an occupied coarse cell, up to where a lower bound of the
  // optical depth passes stop_optical_depth (with lookup_every = G > 1 and every cell
  // occupied: a bound per group of G intervals). Packed result: (ray_index,
  // interval_index, offsets) with offsets (R + 1,) per-ray starts. With group_occupancy
  // (the occupancy pooled over the windows of G = lookup_every intervals) on a sparse
  // grid, empty groups are passed with one lookup: the same result, faster (lookup_every
  // then sizes those groups; the bound stays per interval). ray_index=False leaves the
  // first output empty (its ray of each interval follows from the offsets);
  // interval_index=False, with an occupancy true everywhere, the second: each ray keeps
  // its first intervals then, k = 0 .. offsets[r + 1] - offsets[r] - 1.
  m.def(
      "occupied_intervals(Tensor origins, Tensor directions, Tensor t_near, Tensor path_length, "
      "Tensor occupancy, Tensor minorant, Tensor grid_lo, Tensor inv_cell, float step, float margin, "
      "float stop_optical_depth, int lookup_every=1, Tensor? group_occupancy=None, bool ray_index=True, "
      "bool interval_index=True) "
      "-> (Tensor, Tensor, Tensor)");
  // Exclusive cumulative sum within each segment [offsets[r], offsets[r + 1])
  // of a packed array, accumulated in double; reverse=True sums from the end
  // (that is the backward of the forward scan).
  m.def("segmented_cumsum(Tensor values, Tensor offsets, bool reverse=False) -> Tensor");
  // Sum of each segment of a packed (M, C) array -> (R, C), accumulated in double.
  m.def("segmented_sum(Tensor values, Tensor offsets) -> Tensor");
  // Each segment's value repeated over the segment: (R, C) -> (M, C) with M = offsets[R]
  // (the transpose of segmented_sum, and its backward); total, where the caller knows M
  // (segmented_sum's backward), lets the fake kernel give the output a static size.
  m.def("segment_broadcast(Tensor values, Tensor offsets, SymInt? total=None) -> Tensor");
  // Points along rays: out[m, k] = base[r] + distances[m, k] * directions[r] for the rows m
  // of segment r: base, directions (R, 3), distances (M, K) -> (M, K, 3); and its backward,
  // (grad_base, grad_directions, grad_distances).
  m.def("ray_points(Tensor base, Tensor directions, Tensor offsets, Tensor distances) -> Tensor");
  m.def(
      "ray_points_backward(Tensor grad, Tensor directions, Tensor offsets, Tensor distances) "
      "-> (Tensor, Tensor, Tensor)");
  // Geometry of packed intervals: interval_index (M,) (None: each ray's first intervals,
  // k = m - offsets[r]) with per-ray offsets (R + 1,), path
  // lengths (R,), optional box entries t_near (R,), step and the rule's K node fractions in
  // [0, 1] (torchvol/ops/rules.py) -> (length (M,), nodes (M, K) distances from the entry, midpoint
  // (M,) distances from the origin, or (0,) without t_near). Not differentiable (placement).
  m.def(
      "interval_nodes(Tensor? interval_index, Tensor offsets, Tensor path_length, Tensor? t_near, float step, "
      "float[] fractions) -> (Tensor, Tensor, Tensor)");
  // Compositing of packed intervals along rays (torchvol/march/quadrature.py's composite and the
  // depth sum in one pass): density (M,), length (M,), midpoint (M,), offsets (R + 1,),
  // emission (M, C) or None; color: emission is a colour (source = density * colour), else
  // a source per unit length -> (emitted (R, C), optical_depth (R,), depth (R,)).
  m.def(
      "composite_rays(Tensor density, Tensor length, Tensor midpoint, Tensor offsets, Tensor? emission, "
      "bool color) -> (Tensor, Tensor, Tensor)");
  // Its backward: gradients of density, length, midpoint and emission ((M, 0) without);
  // length's and midpoint's are (0,) unless length_grad / midpoint_grad.
  m.def(
      "composite_rays_backward(Tensor grad_emitted, Tensor grad_optical_depth, Tensor grad_depth, Tensor density, "
      "Tensor length, Tensor midpoint, Tensor offsets, Tensor? emission, bool color, bool length_grad=True, "
      "bool midpoint_grad=True) -> (Tensor, Tensor, Tensor, Tensor)");
  // A march with nothing to differentiate, fused per ray (march.cpp): the intervals
  // occupied_intervals keeps for the same arguments (origins .. group_occupancy), the rule's
  // nodes (fractions, as interval_nodes takes them) looked up in a channels-last volume
  // (D, H, W, 1 + C) as trilinear does (volume_origin, volume_scale), weighted into each
  // interval's constants (weights) and composited as composite_rays does (color: the
  // emission is a colour) -> (emitted (R, C), optical_depth (R,), depth (R,)); C = 0 without
  // emission; optical_depth_only: the optical depth alone (emitted (R, 0), depth (0,)).
  // Not differentiable.
  m.def(
      "march_rays(Tensor origins, Tensor directions, Tensor t_near, Tensor path_length, Tensor occupancy, "
      "Tensor minorant, Tensor grid_lo, Tensor inv_cell, float step, float margin, float stop_optical_depth, "
      "int lookup_every, Tensor? group_occupancy, Tensor volume, Tensor volume_origin, Tensor volume_scale, "
      "float[] fractions, float[] weights, bool emission, bool color, bool optical_depth_only) "
      "-> (Tensor, Tensor, Tensor)");
  // The gradient volume (D, H, W, density + C) that the intervals dropped by empty-space
  // skipping send to the grid (skipped.cpp): slot s holds intervals start[s] .. start[s] +
  // size[s] - 1 of ray slot_ray[s], placed as interval_nodes places them (step, fractions);
  // node j of interval k carries w_j (along[s] + slope[s] m_k) δ_k for the density (if
  // density) and w_j grad_emitted[r, c] transmittance[s] δ_k per emission channel c, scattered
  // as trilinear_backward scatters (volume_origin, volume_scale). Not differentiable.
  m.def(
      "skipped_splat(Tensor origins, Tensor directions, Tensor t_near, Tensor path_length, Tensor start, "
      "Tensor size, Tensor slot_ray, Tensor along, Tensor? slope, Tensor? transmittance, Tensor? grad_emitted, "
      "float step, float[] fractions, float[] weights, int[] volume_shape, Tensor volume_origin, "
      "Tensor volume_scale, bool density) -> Tensor");
  // The slots skipped_splat takes, from a chunk's kept intervals (skipped.cpp): per ray r, the
  // stretch of skipped intervals before each kept one and after the last (slots offsets[r] + r
  // ... offsets[r + 1] + r), and their coefficients from the kept intervals' scans and the
  // incoming gradients -> (start, size, slot_ray, along, slope, transmittance), S = M + R
  // slots; slope and transmittance (0,) where optical_depth_only. Not differentiable.
  m.def(
      "skipped_coefficients(Tensor density, Tensor length, Tensor? midpoint, Tensor? source, "
      "Tensor optical_depth, Tensor interval_index, Tensor offsets, Tensor path_length, Tensor grad_tau, "
      "Tensor? grad_depth, Tensor? grad_emitted, float step, float stop_optical_depth, bool color, "
      "bool optical_depth_only) -> (Tensor, Tensor, Tensor, Tensor, Tensor, Tensor)");
  // Density (D, H, W) and emission (C, D, H, W) as one channels-last volume (D, H, W, 1 + C)
  // (stack.cpp): torch.cat([density[..., None], emission.permute(1, 2, 3, 0)], -1), in one
  // pass. Not differentiable (torchvol.ops.stack_channels is).
  m.def("stack_channels(Tensor density, Tensor emission) -> Tensor");
  // The same volume written into out (D, H, W, 1 + C), contiguous: a buffer reused from render
  // to render (torchvol.core.grid.stacked_scratch).
  m.def("stack_channels_into(Tensor density, Tensor emission, Tensor(a!) out) -> ()");
  // The 3-D total variation of a volume (..., D, H, W) (total_variation.cpp): the sum over the
  // last three axes of the mean |difference| of neighbouring cells, accumulated in double; and
  // its gradient times grad (a one-element tensor), in one pass each.
  m.def("total_variation_3d(Tensor volume) -> Tensor");
  m.def("total_variation_3d_backward(Tensor grad, Tensor volume) -> Tensor");
  // out += the gradient of weight * total_variation_3d(volume), in one pass (a fit's prior,
  // added to the gradient of its data term).
  m.def("total_variation_3d_accumulate_(Tensor(a!) out, Tensor volume, float weight) -> ()");
  // Light-space coordinates of points (P, 3) (light_space.cpp): with frame (3, 3) = rows u, v, w,
  // (p·u, p·v, p·w) for a directional light (no origin), (q·u / q·w, q·v / q·w, |q|) with
  // q = p - origin for a point light. Not differentiable (the torch twin is).
  m.def("light_coordinates(Tensor points, Tensor frame, Tensor? origin) -> Tensor");
  // Whether the integral of a piecewise-constant (D, H, W) field (corner grid_lo, cell size
  // cell) along each ray over [t_near, t_near + path_length] reaches threshold -> bool (R,);
  // each walk ends as soon as its answer is known.
  m.def(
      "optical_depth_reaches(Tensor origins, Tensor directions, Tensor t_near, Tensor path_length, "
      "Tensor bound, Tensor grid_lo, Tensor cell, float threshold) -> Tensor");
  // Max and min of a cell-centred trilinear (D, H, W) field over each coarse
  // cell of cell_size^3 fine cells (its footprint: the cell's fine values and
  // one neighbour on each side, clamped) -> (majorant, minorant), ceil(n / s) per axis.
  // Bool volumes too (any, all).
  m.def("footprint_bounds(Tensor volume, int cell_size) -> (Tensor, Tensor)");
  // Where density (D, H, W) > threshold or any channel of emission (C, D, H, W) is
  // non-zero -> bool (D, H, W), in one pass (the fine cells an occupancy grid keeps).
  m.def("occupied_voxels(Tensor density, Tensor emission, float threshold) -> Tensor");
  // out[i] = max (take_max) or min of volume[i .. i + span] per axis of a (D, H, W) grid,
  // truncated at the end; bool grids take the max (any).
  m.def("window_reduce(Tensor volume, int span, bool take_max) -> Tensor");
  // Trilinear lookup of a channels-last (D, H, W, C) grid at points (P, 3):
  // continuous index (p - origin) * scale per axis (x -> W, y -> H, z -> D),
  // clamped to the grid (border) -> (P, C). The backward returns the gradients
  // of the volume and of the points that are asked for (the others empty).
  m.def("trilinear(Tensor volume, Tensor points, Tensor origin, Tensor scale) -> Tensor");
  m.def(
      "trilinear_backward(Tensor grad, Tensor volume, Tensor points, Tensor origin, Tensor scale, "
      "bool volume_grad, bool points_grad) -> (Tensor, Tensor)");
  // Tentative collisions of a Poisson process with piecewise-constant rate
  // (the majorant, per coarse cell) along each ray, by a DDA walk over the
  // coarse grid and exponential free flights inside each cell (Woodcock /
  // delta tracking's proposal). Counter-based random numbers keyed by
  // (seed, ray, draw): reproducible whatever the thread count. Also integrates
  // a piecewise-constant control density along each ray (residual ratio
  // tracking). Returns (ray_index, t, rate_at, control_at, offsets,
  // control_optical_depth).
  m.def(
      "sample_collisions(Tensor origins, Tensor directions, Tensor t_near, Tensor t_far, Tensor rate, "
      "Tensor control, Tensor grid_lo, Tensor cell, int seed) -> (Tensor, Tensor, Tensor, Tensor, Tensor, Tensor)");
}
