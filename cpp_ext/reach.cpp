// Whether the integral of a piecewise-constant coarse field (a majorant of the
// density) along each ray reaches a threshold: render's check that no ray's
// optical depth can reach the early-termination stop, before it searches for
// stops (torchvol/march/render.py). A DDA walk per ray (dda.h) that ends as soon as
// the answer is known: once the sum reaches the threshold, or once the sum plus
// the field's maximum times the rest of the path stays below it.
#include <ATen/ATen.h>
#include <ATen/Dispatch.h>
#include <ATen/Parallel.h>
#include <torch/library.h>

#include <algorithm>

#include "dda.h"
#include "segments.h"

namespace torchvol {
namespace {

at::Tensor optical_depth_reaches_cpu(const at::Tensor& origins, const at::Tensor& directions,
                                     const at::Tensor& t_near, const at::Tensor& path_length,
                                     const at::Tensor& bound, const at::Tensor& grid_lo, const at::Tensor& cell,
                                     double threshold) {
  TORCH_CHECK(origins.dim() == 2 && origins.size(1) == 3,
              "optical_depth_reaches: origins must have shape (R, 3), got ", origins.sizes());
  TORCH_CHECK(directions.sizes() == origins.sizes(), "optical_depth_reaches: directions must have shape ",
              origins.sizes(), ", got ", directions.sizes());
  const int64_t n_rays = origins.size(0);
  TORCH_CHECK(t_near.dim() == 1 && t_near.size(0) == n_rays && path_length.sizes() == t_near.sizes(),
              "optical_depth_reaches: t_near and path_length must have shape (", n_rays, "), got ",
              t_near.sizes(), " and ", path_length.sizes());
  TORCH_CHECK(bound.dim() == 3 && bound.numel() > 0,
              "optical_depth_reaches: bound must be a non-empty (D, H, W) grid, got ", bound.sizes());
  TORCH_CHECK(grid_lo.numel() == 3 && cell.numel() == 3, "optical_depth_reaches: grid_lo and cell need 3 entries");
  const auto dtype = origins.scalar_type();
  for (const auto* t : {&directions, &t_near, &path_length, &bound, &grid_lo, &cell}) {
    TORCH_CHECK(t->scalar_type() == dtype, "optical_depth_reaches: all float inputs must have dtype ", dtype,
                ", got ", t->scalar_type());
  }
  const auto o = origins.contiguous(), d = directions.contiguous(), tn = t_near.contiguous(),
             len = path_length.contiguous(), b = bound.contiguous(), glo = grid_lo.contiguous(),
             c = cell.contiguous();
  auto out = at::empty({n_rays}, o.options().dtype(at::kBool));
  AT_DISPATCH_FLOATING_TYPES(dtype, "optical_depth_reaches", [&] {
    const scalar_t* op = o.const_data_ptr<scalar_t>();
    const scalar_t* dp = d.const_data_ptr<scalar_t>();
    const scalar_t* tp = tn.const_data_ptr<scalar_t>();
    const scalar_t* lp = len.const_data_ptr<scalar_t>();
    const scalar_t* field = b.const_data_ptr<scalar_t>();
    bool* reaches = out.mutable_data_ptr<bool>();
    scalar_t lo[3], size[3];
    for (int a = 0; a < 3; ++a) {
      lo[a] = glo.const_data_ptr<scalar_t>()[a];
      size[a] = c.const_data_ptr<scalar_t>()[a];
    }
    const int64_t dims[3] = {b.size(2), b.size(1), b.size(0)};
    const double top = static_cast<double>(*std::max_element(field, field + b.numel()));
    // Rays in blocks dealt to the threads in turn (segments.h): a sorted batch has its
    // misses, which cost nothing, at the end.
    constexpr int64_t block = 256;
    parallel_for_dealt_blocks((n_rays + block - 1) / block, [&](int64_t blk) {
      for (int64_t r = blk * block; r < std::min(n_rays, (blk + 1) * block); ++r) {
        const scalar_t length = lp[r];
        if (!(length > scalar_t(0))) {  // an empty path: the integral is 0
          reaches[r] = threshold <= 0.0;
          continue;
        }
        if (top * static_cast<double>(length) < threshold) {  // not even at the maximum everywhere
          reaches[r] = false;
          continue;
        }
        scalar_t entry[3], dir[3];
        for (int a = 0; a < 3; ++a) {
          dir[a] = dp[3 * r + a];
          entry[a] = op[3 * r + a] + tp[r] * dir[a];
        }
        CellWalk<scalar_t> cells(entry, dir, lo, size, dims);
        double sum = 0.0;
        bool known = false, answer = false;
        scalar_t s = 0;
        while (s < length) {
          const int axis = cells.axis();
          const scalar_t s_exit = std::min(cells.s_next[axis], length);
          if (s_exit > s) sum += static_cast<double>(field[cells.flat()]) * static_cast<double>(s_exit - s);
          s = s_exit;
          if (sum >= threshold) {
            known = answer = true;
            break;
          }
          if (sum + top * static_cast<double>(length - s) < threshold) {
            known = true;
            break;
          }
          if (!cells.advance(axis)) break;
        }
        reaches[r] = known ? answer : sum >= threshold;
      }
    });
  });
  return out;
}

}  // namespace

TORCH_LIBRARY_IMPL(torchvol, CPU, m) { m.impl("optical_depth_reaches", &optical_depth_reaches_cpu); }

}  // namespace torchvol
