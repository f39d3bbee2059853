// The walk of occupied_intervals (intervals.cpp): which of a ray's fixed-step intervals a
// march keeps (empty-space skipping over a pooled occupancy, early termination on a pooled
// minorant; the method is described there), set up from the op's arguments. Shared with the
// fused march (march.cpp), so that it keeps exactly the intervals occupied_intervals keeps
// for the same arguments.
#pragma once

#include <ATen/ATen.h>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <limits>
#include <optional>

#include "clones.h"

namespace torchvol {

// Intervals whose cells IntervalWalk::walk computes at once (see cells_of).
constexpr int kWalkChunk = 32;

template <typename scalar_t>
struct IntervalWalk {
  const scalar_t* origins;
  const scalar_t* directions;
  const scalar_t* t_near;
  const scalar_t* path_length;
  const bool* occupancy;
  const scalar_t* minorant;
  scalar_t lo[3];
  scalar_t inv_cell[3];
  int64_t dims[3];  // (W, H, D) of the pooled grids: x, y, z
  scalar_t step;
  scalar_t margin;
  double stop_optical_depth;
  const bool* group_occupancy = nullptr;  // pooled over groups of group_every intervals (or null)
  int64_t group_every = 1;
  bool trivial;  // a single occupied cell and no stop: every interval is kept
  bool dense;    // every cell occupied: the kept intervals are a prefix 0 .. K - 1 of the march
  double max_minorant;  // over the grid: a ray whose length times it is below the stop never stops

  int64_t cell_index(scalar_t u, int axis) const {
    // u is the continuous coarse-cell coordinate. Clamped to [0, dims - 1] first
    // (u may be far outside int64 for huge inputs), truncation is floor; this is
    // floor-then-clamp, without a libm floor call per end point.
    const scalar_t clamped = std::min(std::max(u, scalar_t(0)), scalar_t(dims[axis] - 1));
    return static_cast<int64_t>(clamped);
  }

  // Calls emit(k, i) for each kept interval k of ray r (i counts them), in
  // order; returns the count.
  int64_t n_intervals(int64_t r) const {  // of the full march: ceil(L / step), 0 for a miss
    const scalar_t length = path_length[r];
    return length > scalar_t(0) ? static_cast<int64_t>(std::ceil(length / step)) : 0;
  }

  template <typename Emit>
  int64_t walk(int64_t r, Emit&& emit) const {
    const scalar_t length = path_length[r];
    if (!(length > scalar_t(0))) return 0;
    const int64_t n_intervals = this->n_intervals(r);
    if (dense && static_cast<double>(length) * max_minorant < stop_optical_depth) {
      for (int64_t k = 0; k < n_intervals; ++k) emit(k, k);
      return n_intervals;
    }
    // Cell coordinate along the ray, linear in the distance s from the box entry:
    // u(s) = (entry - lo) / cell + s * direction / cell. Per axis, the smaller of the
    // two end points' cell indices is that of the end the ray comes from (rounding is
    // monotone), so one index per axis and interval: no floor, no division, no
    // branch on the cell geometry. This per-interval loop is cheaper than walking
    // runs of intervals per coarse cell, whose exit computations cost more than they
    // save when a cell holds only a few steps (the default: 2 fine cells).
    // Locals, not members, in the loop: emit's stores could alias the members.
    Axes axes;
    for (int a = 0; a < 3; ++a) {
      const scalar_t d = directions[3 * r + a];
      const scalar_t entry = origins[3 * r + a] + t_near[r] * d;
      axes.u0[a] = (entry - lo[a]) * inv_cell[a];
      axes.du[a] = d * inv_cell[a];
      axes.top[a] = static_cast<scalar_t>(dims[a] - 1);
    }
    axes.back[0] = axes.du[0] < 0, axes.back[1] = axes.du[1] < 0, axes.back[2] = axes.du[2] < 0;
    axes.stride_y = dims[0], axes.stride_z = dims[0] * dims[1];
    const bool* const occ = occupancy;
    const scalar_t* const lower = minorant;
    const scalar_t h = step, m = margin;
    const double stop = stop_optical_depth;
    // The pooled cell of [a, b] along the ray: the index of the end the ray comes from.
    const auto cell_of = [&axes](scalar_t a, scalar_t b) { return axes.cell_of(a, b); };
    double optical_depth = 0.0;
    int64_t count = 0;
    // Groups of G intervals whose (pooled) window is empty are passed with one lookup;
    // that window covers every window of its intervals, so the same intervals are kept.
    const int64_t G = group_occupancy ? group_every : n_intervals;
    const auto group_is_empty = [&](int64_t k0, int64_t k1) {
      const scalar_t start = static_cast<scalar_t>(k0) * h;
      const scalar_t end = std::min(static_cast<scalar_t>(k1) * h, length);
      return !group_occupancy[cell_of(start - m, end + m)];
    };
    TORCH_CHECK(n_intervals < std::numeric_limits<int32_t>::max() - kWalkChunk, "a ray of ", n_intervals,
                " intervals (path length ", length, ", step ", h, "): at most 2^31 - ", kWalkChunk + 1,
                " intervals a ray can be walked");
    // The walk, kWalkChunk intervals at a time: their cells and lengths first (cells_of:
    // the same arithmetic over arrays, vectorised), then the lookups, with the optical depth
    // and the kept intervals in locals (no call in that loop), then emit for each kept one.
    int32_t cells[kWalkChunk], kept[kWalkChunk];
    scalar_t lengths[kWalkChunk];
    int64_t k = 0, group_end = 0;  // group_end: the end of the last group checked occupied
    while (k < n_intervals) {
      while (k == group_end && k < n_intervals) {  // a group starts at k: pass it if empty
        const int64_t k1 = std::min(n_intervals, k + G);
        if (group_occupancy && group_is_empty(k, k1)) k = k1;
        group_end = k1;
      }
      if (k >= n_intervals) break;
      const int64_t chunk_start = k, chunk_end = std::min(n_intervals, k + kWalkChunk);
      cells_of(static_cast<int32_t>(k), static_cast<int>(chunk_end - k), h, m, length, axes, cells, lengths);
      double depth = optical_depth;
      int n_kept = 0;
      bool stopped = false;
      for (; k < chunk_end; ++k) {
        if (k == group_end) {  // the next group, within the chunk
          const int64_t k1 = std::min(n_intervals, k + G);
          const bool empty = group_occupancy && group_is_empty(k, k1);
          group_end = k1;
          if (empty) {
            k = k1 - 1;
            continue;
          }
        }
        const int64_t j = k - chunk_start;
        const int32_t flat = cells[j];
        if (!occ[flat]) continue;
        kept[n_kept++] = static_cast<int32_t>(k);
        depth += static_cast<double>(lower[flat]) * static_cast<double>(lengths[j]);
        if (depth >= stop) {
          stopped = true;
          break;
        }
      }
      optical_depth = depth;
      for (int i = 0; i < n_kept; ++i) emit(static_cast<int64_t>(kept[i]), count++);
      if (stopped) return count;
    }
    return count;
  }

  // One ray's cell geometry: u(s) = u0 + s du per axis (cell coordinates), the last cell
  // index top, whether the ray runs backwards, the flat strides.
  struct Axes {
    scalar_t u0[3], du[3], top[3];
    bool back[3];
    int64_t stride_y, stride_z;

    static int64_t index(scalar_t u, scalar_t top_a) {  // clamp, then truncate = floor (see cell_index)
      return static_cast<int64_t>(std::min(std::max(u, scalar_t(0)), top_a));
    }
    int64_t cell_of(scalar_t a, scalar_t b) const {
      return index(u0[0] + (back[0] ? b : a) * du[0], top[0]) + index(u0[1] + (back[1] ? b : a) * du[1], top[1]) * stride_y +
             index(u0[2] + (back[2] ? b : a) * du[2], top[2]) * stride_z;
    }
  };

  // The cells (as Axes::cell_of of its margin-widened ends) and lengths of intervals k0 .. k0 +
  // n - 1, in loops over arrays that vectorise (clones.h): the same arithmetic as the walk one
  // interval at a time, so the same bits (indices are clamped before the int32 conversion).
  TORCHVOL_AVX512_CLONES static void cells_of(int32_t k0, int n, scalar_t h, scalar_t m, scalar_t length,
                                             const Axes& axes, int32_t* __restrict__ cells,
                                             scalar_t* __restrict__ lengths) {
    const scalar_t u0x = axes.u0[0], u0y = axes.u0[1], u0z = axes.u0[2];
    const scalar_t dux = axes.du[0], duy = axes.du[1], duz = axes.du[2];
    const scalar_t tx = axes.top[0], ty = axes.top[1], tz = axes.top[2];
    const bool bx = axes.back[0], by = axes.back[1], bz = axes.back[2];
    const int32_t sy = static_cast<int32_t>(axes.stride_y), sz = static_cast<int32_t>(axes.stride_z);
    const scalar_t zero = 0;
    for (int i = 0; i < n; ++i) {
      const scalar_t start = static_cast<scalar_t>(k0 + i) * h;
      const scalar_t rest = length - start;
      const scalar_t delta = std::min(std::max(rest, zero), h);
      const scalar_t a = start - m, b = start + delta + m;
      const int32_t ix = static_cast<int32_t>(std::min(std::max(u0x + (bx ? b : a) * dux, zero), tx));
      const int32_t iy = static_cast<int32_t>(std::min(std::max(u0y + (by ? b : a) * duy, zero), ty));
      const int32_t iz = static_cast<int32_t>(std::min(std::max(u0z + (bz ? b : a) * duz, zero), tz));
      cells[i] = ix + iy * sy + iz * sz;
      lengths[i] = delta;
    }
  }
};

// occupied_intervals' tensor arguments, checked (`op` names the op in the messages) and
// contiguous.
struct WalkTensors {
  at::Tensor origins, directions, t_near, path_length, occupancy, minorant, grid_lo, inv_cell;
  std::optional<at::Tensor> group_occupancy;
  int64_t rays;
};

inline WalkTensors check_walk_inputs(const char* op, const at::Tensor& origins, const at::Tensor& directions,
                                     const at::Tensor& t_near, const at::Tensor& path_length,
                                     const at::Tensor& occupancy, const at::Tensor& minorant,
                                     const at::Tensor& grid_lo, const at::Tensor& inv_cell, double step,
                                     int64_t lookup_every, const std::optional<at::Tensor>& group_occupancy) {
  TORCH_CHECK(origins.dim() == 2 && origins.size(1) == 3, op, ": origins must have shape (R, 3), got ",
              origins.sizes());
  TORCH_CHECK(directions.sizes() == origins.sizes(), op, ": directions must have shape ", origins.sizes(), ", got ",
              directions.sizes());
  const int64_t n_rays = origins.size(0);
  TORCH_CHECK(t_near.dim() == 1 && t_near.size(0) == n_rays && path_length.sizes() == t_near.sizes(), op,
              ": t_near and path_length must have shape (", n_rays, "), got ", t_near.sizes(), " and ",
              path_length.sizes());
  TORCH_CHECK(occupancy.dim() == 3 && occupancy.scalar_type() == at::kBool, op,
              ": occupancy must be a bool tensor (D, H, W), got ", occupancy.scalar_type(), " ", occupancy.sizes());
  TORCH_CHECK(minorant.sizes() == occupancy.sizes(), op, ": minorant must have the shape of occupancy ",
              occupancy.sizes(), ", got ", minorant.sizes());
  TORCH_CHECK(grid_lo.numel() == 3 && inv_cell.numel() == 3, op, ": grid_lo and inv_cell must have 3 entries");
  const auto dtype = origins.scalar_type();
  for (const auto* t : {&directions, &t_near, &path_length, &minorant, &grid_lo, &inv_cell}) {
    TORCH_CHECK(t->scalar_type() == dtype, op, ": all float inputs must have dtype ", dtype, ", got ",
                t->scalar_type());
  }
  TORCH_CHECK(step > 0, op, ": step must be > 0, got ", step);
  TORCH_CHECK(lookup_every >= 1, op, ": lookup_every must be >= 1, got ", lookup_every);
  return {origins.contiguous(), directions.contiguous(), t_near.contiguous(), path_length.contiguous(),
          occupancy.contiguous(), minorant.contiguous(), grid_lo.contiguous(), inv_cell.contiguous(),
          group_occupancy, n_rays};
}

// The walk of every ray from checked arguments: `walk` per interval and, where every cell is
// occupied and lookup_every = G > 1 without group_occupancy, `groups`, the same walk at step
// G * step that bounds each group of G intervals. prefixes_only (occupied_intervals'
// interval_index=False) needs an occupancy true everywhere.
template <typename scalar_t>
struct KeptIntervals {
  IntervalWalk<scalar_t> walk, groups;
  int64_t bound_every;
  at::Tensor group_occupancy;  // (kept alive: walk.group_occupancy points into it)

  KeptIntervals(const char* op, const WalkTensors& in, double step, double margin, double stop_optical_depth,
                int64_t lookup_every, bool prefixes_only) {
    walk = IntervalWalk<scalar_t>{in.origins.const_data_ptr<scalar_t>(),     in.directions.const_data_ptr<scalar_t>(),
                                  in.t_near.const_data_ptr<scalar_t>(),      in.path_length.const_data_ptr<scalar_t>(),
                                  in.occupancy.const_data_ptr<bool>(),       in.minorant.const_data_ptr<scalar_t>()};
    for (int a = 0; a < 3; ++a) {
      walk.lo[a] = in.grid_lo.const_data_ptr<scalar_t>()[a];
      walk.inv_cell[a] = in.inv_cell.const_data_ptr<scalar_t>()[a];
    }
    const at::Tensor& occ = in.occupancy;
    const at::Tensor& mn = in.minorant;
    walk.dims[0] = occ.size(2);
    walk.dims[1] = occ.size(1);
    walk.dims[2] = occ.size(0);
    TORCH_CHECK(occ.numel() <= std::numeric_limits<int32_t>::max(), op, ": at most 2^31 - 1 coarse cells, got ",
                occ.sizes(), " (the walk's cell indices are int32)");
    walk.step = static_cast<scalar_t>(step);
    walk.margin = static_cast<scalar_t>(margin);
    walk.stop_optical_depth = stop_optical_depth;
    const bool* occ_ptr = occ.const_data_ptr<bool>();
    const scalar_t* mn_ptr = mn.const_data_ptr<scalar_t>();
    walk.dense = std::all_of(occ_ptr, occ_ptr + occ.numel(), [](bool o) { return o; });
    TORCH_CHECK(!prefixes_only || walk.dense, op,
                ": interval_index=False needs an occupancy that is true everywhere (the kept "
                "intervals are then each ray's first ones, which the offsets tell)");
    walk.trivial = walk.dense && std::isinf(stop_optical_depth);
    walk.max_minorant = mn.numel() ? static_cast<double>(*std::max_element(mn_ptr, mn_ptr + mn.numel())) : 0.0;
    // lookup_every = G > 1 (every cell occupied): the bound is taken per group of G
    // intervals, by the walk at step G * step (the minorant must be pooled for it);
    // a ray keeps its intervals up to the end of the group where the bound passes the stop.
    // With group_occupancy (occupancy pooled once more, over the windows of G intervals),
    // lookup_every = G > 1 skips empty groups of G intervals at once: the same intervals.
    const bool grouped = in.group_occupancy.has_value() && in.group_occupancy->defined();
    bound_every = grouped ? 1 : lookup_every;  // with groups G is theirs, not the bound's
    TORCH_CHECK(lookup_every == 1 || walk.dense || grouped, op,
                ": lookup_every > 1 needs an occupancy that is true everywhere, or a group_occupancy");
    if (grouped && !walk.dense && lookup_every > 1) {
      const at::Tensor& given = *in.group_occupancy;
      TORCH_CHECK(given.sizes() == occ.sizes() && given.scalar_type() == at::kBool, op,
                  ": group_occupancy must be a bool tensor of shape ", occ.sizes(), ", got ", given.scalar_type(),
                  " ", given.sizes());
      group_occupancy = given.contiguous();
      walk.group_occupancy = group_occupancy.const_data_ptr<bool>();
      walk.group_every = lookup_every;
    }
    groups = walk;
    groups.step = static_cast<scalar_t>(step * static_cast<double>(bound_every));
  }

  // How many intervals ray r keeps where every cell is occupied (walk.dense): its first ones.
  int64_t prefix_count(int64_t r) const {
    if (walk.trivial) return walk.n_intervals(r);
    if (bound_every > 1) return std::min(walk.n_intervals(r), groups.walk(r, [](int64_t, int64_t) {}) * bound_every);
    return walk.walk(r, [](int64_t, int64_t) {});
  }
};

}  // namespace torchvol
