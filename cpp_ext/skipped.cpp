// The gradient that the intervals dropped by empty-space skipping send to the grid
// (torchvol/skipped.py), in one pass: each skipped interval's quadrature nodes are placed as
// interval_nodes places them, given their derivative coefficients and scattered to the
// gradient volume as trilinear_backward scatters (the adjoint of the lookup), with nothing
// per node kept in memory. The torch twin (torchvol/ops/skipped.py) materialises the nodes
// and splats them; the values are the same.
//
// The skipped intervals come as stretches ("slots"): slot s holds intervals
// k = start[s] .. start[s] + size[s] - 1 of ray slot_ray[s]. Interval k of ray r (box entry
// t_r, length L_r in the box) is [k h, k h + δ_k] from the entry, δ_k = min(max(L_r - k h, 0), h),
// midpoint distance m_k = (t_r + k h) + δ_k / 2, node j at k h + f_j δ_k (point
// o_r + t_r d_r + (k h + f_j δ_k) d_r). Its values at node j, times the rule's weight w_j:
//   density column:  (along[s] + slope[s] m_k) δ_k      (slope absent: along[s] δ_k)
//   emission column c: grad_emitted[r, c] (transmittance[s] δ_k)
// Parallel over slabs of z as trilinear_backward: every task walks all slots (passing those
// whose nodes lie outside its slab) and adds only the corners in its slab, so each cell
// sums its nodes in order, whatever the thread count.
#include <ATen/ATen.h>
#include <ATen/Dispatch.h>
#include <ATen/Parallel.h>
#include <torch/library.h>

#include <algorithm>
#include <cmath>
#include <optional>
#include <vector>

#include "recycled.h"
#include "trilinear.h"

namespace torchvol {
namespace {

at::Tensor skipped_splat_cpu(const at::Tensor& origins, const at::Tensor& directions, const at::Tensor& t_near,
                             const at::Tensor& path_length, const at::Tensor& start, const at::Tensor& size,
                             const at::Tensor& slot_ray, const at::Tensor& along, const std::optional<at::Tensor>& slope,
                             const std::optional<at::Tensor>& transmittance,
                             const std::optional<at::Tensor>& grad_emitted, double step,
                             c10::ArrayRef<double> fractions, c10::ArrayRef<double> weights,
                             c10::IntArrayRef volume_shape, const at::Tensor& volume_origin,
                             const at::Tensor& volume_scale, bool density) {
  TORCH_CHECK(origins.dim() == 2 && origins.size(1) == 3 && directions.sizes() == origins.sizes(),
              "skipped_splat: origins and directions must have shape (R, 3), got ", origins.sizes(), " and ",
              directions.sizes());
  const int64_t R = origins.size(0);
  TORCH_CHECK(t_near.dim() == 1 && t_near.size(0) == R && path_length.sizes() == t_near.sizes(),
              "skipped_splat: t_near and path_length must have shape (", R, "), got ", t_near.sizes(), " and ",
              path_length.sizes());
  TORCH_CHECK(start.dim() == 1, "skipped_splat: start must have shape (S,), got ", start.sizes());
  const int64_t S = start.size(0);
  for (const auto* t : {&start, &size, &slot_ray}) {
    TORCH_CHECK(t->dim() == 1 && t->size(0) == S && t->scalar_type() == at::kLong,
                "skipped_splat: start, size and slot_ray must be int64 tensors (S,) = (", S, ",), got ",
                t->scalar_type(), " ", t->sizes());
  }
  TORCH_CHECK(along.dim() == 1 && along.size(0) == S, "skipped_splat: along must have shape (", S, ",), got ",
              along.sizes());
  const bool with_slope = slope.has_value() && slope->defined();
  const bool with_emission = grad_emitted.has_value() && grad_emitted->defined();
  if (with_slope) {
    TORCH_CHECK(slope->sizes() == along.sizes(), "skipped_splat: slope must have shape (", S, ",), got ",
                slope->sizes());
  }
  if (with_emission) {
    TORCH_CHECK(grad_emitted->dim() == 2 && grad_emitted->size(0) == R, "skipped_splat: grad_emitted must have shape (",
                R, ", C), got ", grad_emitted->sizes());
    TORCH_CHECK(transmittance.has_value() && transmittance->defined() && transmittance->sizes() == along.sizes(),
                "skipped_splat: grad_emitted needs transmittance of shape (", S, ",)");
  }
  const auto dtype = origins.scalar_type();
  for (const auto* t : {&directions, &t_near, &path_length, &along, &volume_origin, &volume_scale}) {
    TORCH_CHECK(t->scalar_type() == dtype, "skipped_splat: all float inputs must have dtype ", dtype, ", got ",
                t->scalar_type());
  }
  for (const auto* t : {&slope, &transmittance, &grad_emitted}) {
    if (t->has_value() && (*t)->defined()) {
      TORCH_CHECK((*t)->scalar_type() == dtype, "skipped_splat: all float inputs must have dtype ", dtype, ", got ",
                  (*t)->scalar_type());
    }
  }
  TORCH_CHECK(volume_shape.size() == 3 && volume_shape[0] > 0 && volume_shape[1] > 0 && volume_shape[2] > 0,
              "skipped_splat: volume_shape must be (D, H, W) > 0, got ", volume_shape);
  TORCH_CHECK(volume_origin.numel() == 3 && volume_scale.numel() == 3,
              "skipped_splat: volume_origin and volume_scale must have 3 entries");
  TORCH_CHECK(step > 0, "skipped_splat: step must be > 0, got ", step);
  const int64_t K = static_cast<int64_t>(fractions.size());
  TORCH_CHECK(K >= 1 && static_cast<int64_t>(weights.size()) == K,
              "skipped_splat: a rule needs as many weights as node fractions (>= 1), got ", weights.size(), " and ",
              K);
  const int64_t C = with_emission ? grad_emitted->size(1) : 0;
  const int64_t NC = (density ? 1 : 0) + C;
  TORCH_CHECK(NC >= 1, "skipped_splat: nothing to scatter (density=False and no grad_emitted)");
  const int64_t D = volume_shape[0], H = volume_shape[1], W = volume_shape[2];
  if (S == 0) return at::zeros({D, H, W, NC}, origins.options());
  // Zeroed by the tasks, each its own slab (first touch in parallel: a fresh 33 MB volume
  // costs ~20 ms of page faults on one thread), in memory recycled where large (recycled.h).
  auto out = recycled::empty({D, H, W, NC}, origins.options());

  const auto o = origins.contiguous(), d = directions.contiguous(), tn = t_near.contiguous(),
             len = path_length.contiguous(), st0 = start.contiguous(), sz = size.contiguous(),
             ray = slot_ray.contiguous(), a = along.contiguous(), vo = volume_origin.contiguous(),
             vs = volume_scale.contiguous();
  const at::Tensor b = with_slope ? slope->contiguous() : at::Tensor();
  const at::Tensor tr = with_emission ? transmittance->contiguous() : at::Tensor();
  const at::Tensor ge = with_emission ? grad_emitted->contiguous() : at::Tensor();
  const int64_t* start_p = st0.const_data_ptr<int64_t>();
  const int64_t* size_p = sz.const_data_ptr<int64_t>();
  const int64_t* ray_p = ray.const_data_ptr<int64_t>();
  int64_t total = 0;
  for (int64_t s = 0; s < S; ++s) {
    TORCH_CHECK(size_p[s] >= 0 && ray_p[s] >= 0 && ray_p[s] < R, "skipped_splat: slot ", s, " has size ", size_p[s],
                " and ray ", ray_p[s], " (of ", R, ")");
    total += size_p[s];
  }
  const Strides st{H * W * NC, W * NC, NC, 1};

  AT_DISPATCH_FLOATING_TYPES(dtype, "skipped_splat", [&] {
    const scalar_t* op = o.const_data_ptr<scalar_t>();
    const scalar_t* dp = d.const_data_ptr<scalar_t>();
    const scalar_t* tp = tn.const_data_ptr<scalar_t>();
    const scalar_t* lp = len.const_data_ptr<scalar_t>();
    const scalar_t* ap = a.const_data_ptr<scalar_t>();
    const scalar_t* bp = with_slope ? b.const_data_ptr<scalar_t>() : nullptr;
    const scalar_t* trp = with_emission ? tr.const_data_ptr<scalar_t>() : nullptr;
    const scalar_t* gep = with_emission ? ge.const_data_ptr<scalar_t>() : nullptr;
    const scalar_t* origin = vo.const_data_ptr<scalar_t>();
    const scalar_t* scale = vs.const_data_ptr<scalar_t>();
    scalar_t* gv = out.mutable_data_ptr<scalar_t>();
    const scalar_t h = static_cast<scalar_t>(step), half = static_cast<scalar_t>(0.5);
    const std::vector<scalar_t> f(fractions.begin(), fractions.end()), w(weights.begin(), weights.end());
    const scalar_t top_z = static_cast<scalar_t>(D - 1);

    // The z layer (lower corner, clamped as CornerBlock::fill clamps) of node j of interval k of slot s.
    const auto node_point = [&](int64_t s, int64_t k, int64_t j, scalar_t p[3]) {
      const int64_t r = ray_p[s];
      const scalar_t t = tp[r], L = lp[r];
      const scalar_t begin = static_cast<scalar_t>(k) * h, rest = L - begin;
      const scalar_t delta = rest < scalar_t(0) ? scalar_t(0) : (rest > h ? h : rest);
      const scalar_t node = begin + f[j] * delta;
      for (int c = 0; c < 3; ++c) p[c] = (op[3 * r + c] + t * dp[3 * r + c]) + node * dp[3 * r + c];
    };
    const auto layer = [&](const scalar_t p[3]) -> int64_t {
      scalar_t z = (p[2] - origin[2]) * scale[2];
      z = z > 0 ? z : 0;
      z = z < top_z ? z : top_z;
      return static_cast<int64_t>(z);
    };
    // Slabs balanced by the nodes' z (each slot counted at its middle interval).
    const int64_t n_slabs = std::max<int64_t>(1, std::min<int64_t>({at::get_num_threads(), D, (K * total + 4095) / 4096}));
    std::vector<int64_t> cuts{0, D};
    if (n_slabs > 1) {
      std::vector<int64_t> histogram(D, 0);
      for (int64_t s = 0; s < S; ++s) {
        if (size_p[s] == 0) continue;
        scalar_t p[3];
        node_point(s, start_p[s] + size_p[s] / 2, 0, p);
        histogram[layer(p)] += size_p[s];
      }
      cuts = slab_cuts(histogram, n_slabs, total);
    }

    dispatch_layout(out, NC, [&](auto index, auto channels) {
      using index_t = decltype(index);
      constexpr int NCC = decltype(channels)::value;
      const int64_t nc = NCC > 0 ? NCC : NC;
      const bool lanes = NCC == 4 && kHaveLanes4;
      at::parallel_for(0, static_cast<int64_t>(cuts.size()) - 1, 1, [&](int64_t slab_begin, int64_t slab_end) {
        CornerBlock<scalar_t, index_t> blk;
        scalar_t points[3 * kBlock];
        std::vector<scalar_t> values(kBlock * nc);
        for (int64_t slab = slab_begin; slab < slab_end; ++slab) {
          const int64_t z_lo = cuts[slab], z_hi = cuts[slab + 1];
          if (z_lo >= z_hi) continue;
          std::fill(gv + z_lo * st.d, gv + z_hi * st.d, scalar_t(0));
          int n = 0;
          const auto flush = [&]() {
            blk.fill(points, n, origin, scale, D, H, W, st, false);
            for (int j = 0; j < n; ++j) blk.scatter(j, values.data() + j * nc, gv, st, nc, lanes, z_lo, z_hi);
            n = 0;
          };
          for (int64_t s = 0; s < S; ++s) {
            const int64_t count = size_p[s];
            if (count == 0) continue;
            const int64_t k0 = start_p[s];
            if (n_slabs > 1) {  // z is monotone along the stretch: pass it where it misses the slab
              scalar_t p0[3], p1[3];
              node_point(s, k0, 0, p0);
              node_point(s, k0 + count - 1, K - 1, p1);
              const int64_t z0 = layer(p0), z1 = layer(p1);
              if (std::max(z0, z1) + 2 < z_lo || std::min(z0, z1) - 1 > z_hi) continue;  // (a layer of slack)
            }
            const int64_t r = ray_p[s];
            const scalar_t t = tp[r], L = lp[r];
            const scalar_t d0 = dp[3 * r], d1 = dp[3 * r + 1], d2 = dp[3 * r + 2];
            const scalar_t b0 = op[3 * r] + t * d0, b1 = op[3 * r + 1] + t * d1, b2 = op[3 * r + 2] + t * d2;
            const scalar_t A = ap[s], B = with_slope ? bp[s] : scalar_t(0), T = with_emission ? trp[s] : scalar_t(0);
            const scalar_t* g = with_emission ? gep + C * r : nullptr;
            for (int64_t k = k0; k < k0 + count; ++k) {
              const scalar_t begin = static_cast<scalar_t>(k) * h, rest = L - begin;
              const scalar_t delta = rest < scalar_t(0) ? scalar_t(0) : (rest > h ? h : rest);
              const scalar_t coefficient = (with_slope ? A + B * ((t + begin) + half * delta) : A) * delta;
              const scalar_t light = T * delta;
              for (int64_t j = 0; j < K; ++j) {
                const scalar_t node = begin + f[j] * delta;
                points[3 * n] = b0 + node * d0;
                points[3 * n + 1] = b1 + node * d1;
                points[3 * n + 2] = b2 + node * d2;
                scalar_t* v = values.data() + n * nc;
                int64_t c = 0;
                if (density) v[c++] = coefficient * w[j];
                for (int64_t e = 0; e < C; ++e) v[c++] = (g[e] * light) * w[j];
                if (++n == kBlock) flush();
              }
            }
          }
          if (n > 0) flush();
        }
      });
    });
  });
  return out;
}

}  // namespace

TORCH_LIBRARY_IMPL(torchvol, CPU, m) { m.impl("skipped_splat", &skipped_splat_cpu); }

}  // namespace torchvol
