// Empty-space skipping and early termination over a coarse occupancy grid.
//
// A ray's path through the box is cut into the same fixed-step intervals as a
// full march ([k h, min((k + 1) h, L)] from the box entry), so skipping changes
// nothing but the work: an interval is dropped only when every coarse cell it
// can touch is empty, where the field is exactly 0. "Can touch" is the
// per-axis index box of its (margin-widened) end points, looked up in grids
// pooled over that box (torchvol/march/tracking.py), so one lookup per interval.
// Early termination: a lower bound of the optical depth (the minorant of the
// same box times the interval length, summed over kept intervals) is carried
// along; the ray stops after the interval where it passes stop_optical_depth,
// so everything dropped is weighted by T <= exp(-stop_optical_depth).
// Fast paths: with every cell occupied the kept intervals are a prefix of the
// march (counted first, then written in place); without a stop, all of it. In
// sparse grids, an occupancy pooled over groups of intervals lets the walk pass
// empty groups with one lookup.
#include <ATen/ATen.h>
#include <ATen/Dispatch.h>
#include <ATen/Parallel.h>
#include <torch/library.h>

#include <algorithm>
#include <cmath>
#include <limits>
#include <numeric>
#include <optional>
#include <tuple>
#include <vector>

#include "intervals.h"
#include "segments.h"

namespace torchvol {
namespace {

std::tuple<at::Tensor, at::Tensor, at::Tensor> occupied_intervals_cpu(
    const at::Tensor& origins, const at::Tensor& directions, const at::Tensor& t_near,
    const at::Tensor& path_length, const at::Tensor& occupancy, const at::Tensor& minorant,
    const at::Tensor& grid_lo, const at::Tensor& inv_cell, double step, double margin,
    double stop_optical_depth, int64_t lookup_every, const std::optional<at::Tensor>& group_occupancy,
    bool want_ray_index, bool want_interval_index) {
  const WalkTensors in = check_walk_inputs("occupied_intervals", origins, directions, t_near, path_length, occupancy,
                                          minorant, grid_lo, inv_cell, step, lookup_every, group_occupancy);
  const int64_t n_rays = in.rays;
  auto counts = at::zeros({n_rays + 1}, in.origins.options().dtype(at::kLong));
  at::Tensor ray_index, interval_index;
  AT_DISPATCH_FLOATING_TYPES(in.origins.scalar_type(), "occupied_intervals", [&] {
    const KeptIntervals<scalar_t> kept("occupied_intervals", in, step, margin, stop_optical_depth, lookup_every,
                                       !want_interval_index);
    const IntervalWalk<scalar_t>& walk = kept.walk;
    // One walk per ray. Kept intervals come in runs of consecutive indices, so each
    // block of rays keeps its runs [first, last) in a small local buffer (dense walks
    // keep one prefix run per ray, known from the count); after a scan of the
    // counts, the runs are written into place. Memory traffic is that of the output.
    int64_t* count_ptr = counts.mutable_data_ptr<int64_t>();
    constexpr int64_t block = 256;
    const int64_t n_blocks = (n_rays + block - 1) / block;
    struct Run {
      int64_t first, last;
    };
    std::vector<std::vector<Run>> runs(walk.dense ? 0 : n_blocks);
    // Blocks are dealt to the threads in turn (segments.h): a batch sorted by where rays
    // cross the box has all its misses at the end, and contiguous ranges of blocks gave
    // one thread every hit (2x slower).
    parallel_for_dealt_blocks(n_blocks, [&](int64_t b) {
      const int64_t r_end = std::min(n_rays, (b + 1) * block);
      if (walk.dense) {
        for (int64_t r = b * block; r < r_end; ++r) count_ptr[r + 1] = kept.prefix_count(r);
        return;
      }
      auto& buffer = runs[b];
      for (int64_t r = b * block; r < r_end; ++r) {
        const size_t ray_start = buffer.size();
        count_ptr[r + 1] = walk.walk(r, [&](int64_t k, int64_t) {
          if (buffer.size() > ray_start && buffer.back().last == k) {
            ++buffer.back().last;
          } else {
            buffer.push_back({k, k + 1});
          }
        });
      }
    });
    for (int64_t r = 0; r < n_rays; ++r) count_ptr[r + 1] += count_ptr[r];
    const int64_t total = count_ptr[n_rays];
    ray_index = at::empty({want_ray_index ? total : 0}, counts.options());
    interval_index = at::empty({want_interval_index ? total : 0}, counts.options());
    int64_t* ray_ptr = want_ray_index ? ray_index.mutable_data_ptr<int64_t>() : nullptr;
    int64_t* interval_ptr = interval_index.mutable_data_ptr<int64_t>();
    parallel_for_dealt_blocks(n_blocks, [&](int64_t b) {
      const int64_t r_end = std::min(n_rays, (b + 1) * block);
      if (want_ray_index) {
        for (int64_t r = b * block; r < r_end; ++r) std::fill(ray_ptr + count_ptr[r], ray_ptr + count_ptr[r + 1], r);
      }
      if (walk.dense) {
        if (!want_interval_index) return;
        for (int64_t r = b * block; r < r_end; ++r)
          std::iota(interval_ptr + count_ptr[r], interval_ptr + count_ptr[r + 1], int64_t(0));
        return;
      }
      int64_t* out = interval_ptr + count_ptr[b * block];  // the block's intervals are contiguous
      for (const Run& run : runs[b]) {
        std::iota(out, out + (run.last - run.first), run.first);
        out += run.last - run.first;
      }
    });
  });
  return {ray_index, interval_index, counts};
}

}  // namespace

TORCH_LIBRARY_IMPL(torchvol, CPU, m) { m.impl("occupied_intervals", &occupied_intervals_cpu); }

}  // namespace torchvol
