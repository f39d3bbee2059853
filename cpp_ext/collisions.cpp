// Tentative collisions for delta / ratio / residual ratio tracking over a
// coarse majorant grid (Woodcock et al. 1965; Novák et al. 2014, "Residual
// ratio tracking"; pbrt-v4's DDAMajorantIterator for the walk).
//
// Along each ray the rate mu is constant per coarse cell, so the collisions
// of a Poisson process with rate mu are exponential free flights inside a
// cell; crossing a cell face restarts the flight (memorylessness). Only the
// positions are produced here; densities are looked up in torch at these
// positions, so estimators stay differentiable with respect to density.
#include <ATen/ATen.h>
#include <ATen/Dispatch.h>
#include <ATen/Parallel.h>
#include <torch/library.h>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <limits>
#include <tuple>
#include <vector>

#include "dda.h"
#include "segments.h"
#include "random.h"

namespace torchvol {
namespace {

template <typename scalar_t>
struct CollisionWalk {
  const scalar_t* origins;
  const scalar_t* directions;
  const scalar_t* t_near;
  const scalar_t* t_far;
  const scalar_t* rate;
  const scalar_t* control;
  scalar_t lo[3];
  scalar_t cell[3];
  int64_t dims[3];  // x, y, z
  uint32_t seed;

  // Walks ray r; calls emit(t, rate, control) per collision; returns the
  // control optical depth.
  template <typename Emit>
  double walk(int64_t r, Emit&& emit) const {
    const scalar_t t0 = t_near[r];
    const scalar_t length = t_far[r] - t0;
    if (!(length > scalar_t(0))) return 0.0;
    scalar_t entry[3], dir[3];
    for (int a = 0; a < 3; ++a) {
      dir[a] = directions[3 * r + a];
      entry[a] = origins[3 * r + a] + t0 * dir[a];
    }
    CellWalk<scalar_t> cells(entry, dir, lo, cell, dims);
    const uint32_t key = ray_key(seed, static_cast<uint32_t>(r));
    uint32_t draw = 0;
    double control_depth = 0.0;
    // Optical distance left to the next collision, an Exp(1) sample consumed
    // across cells (< 0: none drawn yet). Equivalent to restarting the flight at
    // every face (memorylessness), with one random number per collision only.
    double budget = -1.0;
    scalar_t s = 0;
    while (s < length) {
      const int axis = cells.axis();
      const scalar_t s_exit = std::min(cells.s_next[axis], length);
      const int64_t flat = cells.flat();
      const scalar_t mu = rate[flat];
      scalar_t x = s;
      if (mu > scalar_t(0)) {
        while (true) {
          if (budget < 0.0) budget = -std::log1p(-uniform53(key, draw++));
          const double need = static_cast<double>(mu) * static_cast<double>(s_exit - x);
          if (!(budget < need)) {
            budget -= need;
            break;
          }
          x = x + static_cast<scalar_t>(budget / static_cast<double>(mu));
          budget = -1.0;
          emit(t0 + x, mu, control[flat]);
        }
      }
      if (s_exit > s) control_depth += static_cast<double>(control[flat]) * static_cast<double>(s_exit - s);
      s = s_exit;
      // Next cell; leaving the grid ends the walk (the box is inside the grid).
      if (!cells.advance(axis)) break;
    }
    return control_depth;
  }
};

std::tuple<at::Tensor, at::Tensor, at::Tensor, at::Tensor, at::Tensor, at::Tensor> sample_collisions_cpu(
    const at::Tensor& origins, const at::Tensor& directions, const at::Tensor& t_near, const at::Tensor& t_far,
    const at::Tensor& rate, const at::Tensor& control, const at::Tensor& grid_lo, const at::Tensor& cell,
    int64_t seed) {
  TORCH_CHECK(origins.dim() == 2 && origins.size(1) == 3,
              "sample_collisions: origins must have shape (R, 3), got ", origins.sizes());
  TORCH_CHECK(directions.sizes() == origins.sizes(), "sample_collisions: directions must have shape ",
              origins.sizes(), ", got ", directions.sizes());
  const int64_t n_rays = origins.size(0);
  TORCH_CHECK(t_near.dim() == 1 && t_near.size(0) == n_rays && t_far.sizes() == t_near.sizes(),
              "sample_collisions: t_near and t_far must have shape (", n_rays, "), got ", t_near.sizes(),
              " and ", t_far.sizes());
  TORCH_CHECK(rate.dim() == 3 && control.sizes() == rate.sizes(),
              "sample_collisions: rate and control must be (D, H, W) grids of one shape, got ", rate.sizes(),
              " and ", control.sizes());
  TORCH_CHECK(grid_lo.numel() == 3 && cell.numel() == 3, "sample_collisions: grid_lo and cell need 3 entries");
  const auto dtype = origins.scalar_type();
  for (const auto* t : {&directions, &t_near, &t_far, &rate, &control, &grid_lo, &cell}) {
    TORCH_CHECK(t->scalar_type() == dtype, "sample_collisions: all float inputs must have dtype ", dtype,
                ", got ", t->scalar_type());
  }
  const auto o = origins.contiguous(), d = directions.contiguous(), tn = t_near.contiguous(),
             tf = t_far.contiguous(), mu = rate.contiguous(), sc = control.contiguous(),
             glo = grid_lo.contiguous(), c = cell.contiguous();
  auto offsets = at::zeros({n_rays + 1}, o.options().dtype(at::kLong));
  auto control_depth = at::empty({n_rays}, o.options());
  at::Tensor ray_index, t, rate_at, control_at;
  AT_DISPATCH_FLOATING_TYPES(dtype, "sample_collisions", [&] {
    CollisionWalk<scalar_t> walk{o.const_data_ptr<scalar_t>(),  d.const_data_ptr<scalar_t>(),
                                 tn.const_data_ptr<scalar_t>(), tf.const_data_ptr<scalar_t>(),
                                 mu.const_data_ptr<scalar_t>(), sc.const_data_ptr<scalar_t>()};
    for (int a = 0; a < 3; ++a) {
      walk.lo[a] = glo.const_data_ptr<scalar_t>()[a];
      walk.cell[a] = c.const_data_ptr<scalar_t>()[a];
    }
    walk.dims[0] = mu.size(2);
    walk.dims[1] = mu.size(1);
    walk.dims[2] = mu.size(0);
    walk.seed = static_cast<uint32_t>(seed);
    int64_t* off = offsets.mutable_data_ptr<int64_t>();
    scalar_t* depth = control_depth.mutable_data_ptr<scalar_t>();
    // One walk per ray: each block of rays keeps its collisions in local
    // buffers, copied into place after a scan of the counts.
    constexpr int64_t block = 256;
    const int64_t n_blocks = (n_rays + block - 1) / block;
    std::vector<std::vector<scalar_t>> buffers(n_blocks);  // (t, rate, control) triples
    parallel_for_dealt_blocks(n_blocks, [&](int64_t b) {  // in turn: rays' walks differ (segments.h)
      auto& buffer = buffers[b];
      for (int64_t r = b * block; r < std::min(n_rays, (b + 1) * block); ++r) {
        const size_t before = buffer.size();
        depth[r] = static_cast<scalar_t>(walk.walk(r, [&](scalar_t tc, scalar_t m, scalar_t ctl) {
          buffer.push_back(tc);
          buffer.push_back(m);
          buffer.push_back(ctl);
        }));
        off[r + 1] = static_cast<int64_t>((buffer.size() - before) / 3);
      }
    });
    for (int64_t r = 0; r < n_rays; ++r) off[r + 1] += off[r];
    const int64_t total = off[n_rays];
    ray_index = at::empty({total}, offsets.options());
    t = at::empty({total}, o.options());
    rate_at = at::empty({total}, o.options());
    control_at = at::empty({total}, o.options());
    int64_t* ray_ptr = ray_index.mutable_data_ptr<int64_t>();
    scalar_t* t_ptr = t.mutable_data_ptr<scalar_t>();
    scalar_t* rate_ptr = rate_at.mutable_data_ptr<scalar_t>();
    scalar_t* control_ptr = control_at.mutable_data_ptr<scalar_t>();
    parallel_for_dealt_blocks(n_blocks, [&](int64_t b) {
      const auto& buffer = buffers[b];
      const int64_t first = off[std::min(n_rays, b * block)];
      for (size_t i = 0; i < buffer.size() / 3; ++i) {
        t_ptr[first + i] = buffer[3 * i];
        rate_ptr[first + i] = buffer[3 * i + 1];
        control_ptr[first + i] = buffer[3 * i + 2];
      }
      for (int64_t r = b * block; r < std::min(n_rays, (b + 1) * block); ++r)
        std::fill(ray_ptr + off[r], ray_ptr + off[r + 1], r);
    });
  });
  return {ray_index, t, rate_at, control_at, offsets, control_depth};
}

}  // namespace

TORCH_LIBRARY_IMPL(torchvol, CPU, m) { m.impl("sample_collisions", &sample_collisions_cpu); }

}  // namespace torchvol
