// The gradient that the intervals dropped by empty-space skipping send to the grid
// (torchvol/march/skipped.py), in one pass: each skipped interval's quadrature nodes are placed as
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
//
// skipped_coefficients gives skipped_splat its slots from a chunk's kept intervals, one pass
// per ray: the stretch before each kept interval and the one after the last, and each
// stretch's coefficients from the kept intervals' scans (torchvol/march/skipped.py).
#include <ATen/ATen.h>
#include <ATen/Dispatch.h>
#include <ATen/Parallel.h>
#include <torch/library.h>

#include <algorithm>
#include <cmath>
#include <optional>
#include <tuple>
#include <vector>

#include "composite.h"
#include "recycled.h"
#include "segments.h"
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


// The slots of a chunk (R rays, M kept intervals packed by offsets, interval k of a ray at
// interval_index): ray r's slots are offsets[r] + r + j, j = 0 .. n_r; slot j < n_r is the
// stretch just before its kept interval j, slot n_r the one after its last (to the end of
// its path, or nothing after it where the ray may have stopped: optical_depth >=
// stop_optical_depth). Coefficients (eq. G1-G4 of docs/physics.md), with T the transmittance
// before the stretch and D, B the depth sum and emitted radiance of the kept intervals
// behind it (all per-ray sums in double, rounded once):
//   along = g_tau - g_depth D - sum_c g_E,c B_c,  slope = g_depth T,  transmittance = T
// (optical_depth_only: along = g_tau, no slope nor transmittance).
std::tuple<at::Tensor, at::Tensor, at::Tensor, at::Tensor, at::Tensor, at::Tensor> skipped_coefficients_cpu(
    const at::Tensor& density, const at::Tensor& length, const std::optional<at::Tensor>& midpoint,
    const std::optional<at::Tensor>& source, const at::Tensor& optical_depth, const at::Tensor& interval_index,
    const at::Tensor& offsets, const at::Tensor& path_length, const at::Tensor& grad_tau,
    const std::optional<at::Tensor>& grad_depth, const std::optional<at::Tensor>& grad_emitted, double step,
    double stop_optical_depth, bool color, bool optical_depth_only) {
  const char* op = "skipped_coefficients";
  TORCH_CHECK(density.dim() == 1, op, ": density must have shape (M,), got ", density.sizes());
  const int64_t M = density.size(0);
  TORCH_CHECK(length.dim() == 1 && length.size(0) == M, op, ": length must have shape (", M, ",), got ",
              length.sizes());
  TORCH_CHECK(interval_index.dim() == 1 && interval_index.size(0) == M && interval_index.scalar_type() == at::kLong,
              op, ": interval_index must be an int64 tensor (", M, ",), got ", interval_index.scalar_type(), " ",
              interval_index.sizes());
  TORCH_CHECK(offsets.dim() == 1 && offsets.size(0) >= 1 && offsets.scalar_type() == at::kLong, op,
              ": offsets must be an int64 tensor (R + 1,), got ", offsets.scalar_type(), " ", offsets.sizes());
  const int64_t R = offsets.size(0) - 1;
  for (const auto* t : {&optical_depth, &path_length, &grad_tau}) {
    TORCH_CHECK(t->dim() == 1 && t->size(0) == R, op, ": optical_depth, path_length and grad_tau must have shape (",
                R, ",), got ", t->sizes());
  }
  const bool with_midpoint = !optical_depth_only && midpoint.has_value() && midpoint->defined();
  const bool with_depth = !optical_depth_only && grad_depth.has_value() && grad_depth->defined();
  TORCH_CHECK(optical_depth_only || (with_midpoint && with_depth), op,
              ": midpoint and grad_depth are needed unless optical_depth_only");
  if (with_midpoint) {
    TORCH_CHECK(midpoint->sizes() == length.sizes(), op, ": midpoint must have shape (", M, ",), got ",
                midpoint->sizes());
    TORCH_CHECK(grad_depth->dim() == 1 && grad_depth->size(0) == R, op, ": grad_depth must have shape (", R,
                ",), got ", grad_depth->sizes());
  }
  // The emitted radiance behind a stretch matters only with both the kept intervals' source and its gradient.
  const bool emitting = !optical_depth_only && source.has_value() && source->defined() && grad_emitted.has_value() &&
                        grad_emitted->defined();
  const int64_t C = emitting ? source->size(1) : 0;
  if (emitting) {
    TORCH_CHECK(source->dim() == 2 && source->size(0) == M, op, ": source must have shape (", M, ", C), got ",
                source->sizes());
    TORCH_CHECK(grad_emitted->dim() == 2 && grad_emitted->size(0) == R && grad_emitted->size(1) == C, op,
                ": grad_emitted must have shape (", R, ", ", C, "), got ", grad_emitted->sizes());
  }
  TORCH_CHECK(step > 0, op, ": step must be > 0, got ", step);
  const auto dtype = density.scalar_type();
  for (const auto* t : {&length, &optical_depth, &path_length, &grad_tau}) {
    TORCH_CHECK(t->scalar_type() == dtype, op, ": all float inputs must have dtype ", dtype, ", got ",
                t->scalar_type());
  }
  for (const auto* t : {&midpoint, &source, &grad_depth, &grad_emitted}) {
    if (t->has_value() && (*t)->defined()) {
      TORCH_CHECK((*t)->scalar_type() == dtype, op, ": all float inputs must have dtype ", dtype, ", got ",
                  (*t)->scalar_type());
    }
  }
  const auto off = offsets.contiguous();
  const int64_t* off_p = off.const_data_ptr<int64_t>();
  TORCH_CHECK(off_p[0] == 0 && off_p[R] == M, op, ": offsets must run from 0 to M = ", M, ", got ", off_p[0], " to ",
              off_p[R]);
  const int64_t S = M + R;
  const auto long_options = offsets.options();
  auto start = at::empty({S}, long_options), size = at::empty({S}, long_options), ray = at::empty({S}, long_options);
  auto along = at::empty({S}, density.options());
  auto slope = at::empty({optical_depth_only ? 0 : S}, density.options());
  auto transmittance = at::empty({optical_depth_only ? 0 : S}, density.options());
  // density and source keep their strides (columns of one stacked lookup, usually: no copy).
  const auto d_in = length.contiguous(), k_in = interval_index.contiguous(),
             od_in = optical_depth.contiguous(), len_in = path_length.contiguous(), gt_in = grad_tau.contiguous();
  const at::Tensor m_in = with_midpoint ? midpoint->contiguous() : at::Tensor();
  const at::Tensor gd_in = with_depth ? grad_depth->contiguous() : at::Tensor();
  const at::Tensor e_in = emitting ? *source : at::Tensor();
  const int64_t ds = density.stride(0), es0 = emitting ? e_in.stride(0) : 0, es1 = emitting ? e_in.stride(1) : 0;
  const at::Tensor ge_in = emitting ? grad_emitted->contiguous() : at::Tensor();
  AT_DISPATCH_FLOATING_TYPES(dtype, "skipped_coefficients", [&] {
    const scalar_t* sp = density.const_data_ptr<scalar_t>();
    const scalar_t* dp = d_in.const_data_ptr<scalar_t>();
    const int64_t* kp = k_in.const_data_ptr<int64_t>();
    const scalar_t* odp = od_in.const_data_ptr<scalar_t>();
    const scalar_t* lp = len_in.const_data_ptr<scalar_t>();
    const scalar_t* gtp = gt_in.const_data_ptr<scalar_t>();
    const scalar_t* mp = with_midpoint ? m_in.const_data_ptr<scalar_t>() : nullptr;
    const scalar_t* gdp = with_depth ? gd_in.const_data_ptr<scalar_t>() : nullptr;
    const scalar_t* ep = emitting ? e_in.const_data_ptr<scalar_t>() : nullptr;
    const scalar_t* gep = emitting ? ge_in.const_data_ptr<scalar_t>() : nullptr;
    int64_t* start_p = start.mutable_data_ptr<int64_t>();
    int64_t* size_p = size.mutable_data_ptr<int64_t>();
    int64_t* ray_p = ray.mutable_data_ptr<int64_t>();
    scalar_t* along_p = along.mutable_data_ptr<scalar_t>();
    scalar_t* slope_p = optical_depth_only ? nullptr : slope.mutable_data_ptr<scalar_t>();
    scalar_t* tr_p = optical_depth_only ? nullptr : transmittance.mutable_data_ptr<scalar_t>();
    const scalar_t h = static_cast<scalar_t>(step);
    const bool stops = std::isfinite(stop_optical_depth);
    const scalar_t stop_at = static_cast<scalar_t>(stop_optical_depth);
    parallel_for_segments(off_p, R, kSegmentGrain, [&](int64_t begin, int64_t end) {
      for (int64_t r = begin; r < end; ++r) {
        TORCH_CHECK(off_p[r] <= off_p[r + 1], op, ": offsets must be non-decreasing");
      }
      // T before each kept interval, its alpha = 1 - e^-tau and source factor (1 - e^-tau) / tau
      // as composite_rays has them (composite.h), so that the slots' T are the march's; a block
      // of rays at a time (the optical depth alone needs none of them).
      RayTerms<scalar_t> terms;
      std::vector<double> emitted_behind(C);
      for_segment_blocks(off_p, begin, end, kTermsBlock, [&](int64_t b0, int64_t b1) {
        if (!optical_depth_only) {
          terms.compute_rays(sp, ds, dp, off_p, b0, b1);
          if (C > 0 && !color) terms.source_factors(off_p[b1] - off_p[b0]);
        }
        const int64_t base = terms.base;
        const scalar_t* T = terms.T.data();
        const scalar_t* alpha = terms.alpha.data();
        const scalar_t* rel = terms.rel.data();
        for (int64_t r = b0; r < b1; ++r) {
          const int64_t first = off_p[r], last = off_p[r + 1], n = last - first, slot0 = first + r;
          // Geometry: the stretch before each kept interval, then the one after the last.
          int64_t previous = -1;
          for (int64_t j = 0; j < n; ++j) {
            const int64_t k = kp[first + j];
            TORCH_CHECK(k > previous, op, ": interval_index must increase within each ray, got ", k, " after ",
                        previous, " (ray ", r, ")");
            start_p[slot0 + j] = previous + 1;
            size_p[slot0 + j] = k - previous - 1;
            ray_p[slot0 + j] = r;
            previous = k;
          }
          const scalar_t steps = std::ceil(lp[r] / h);  // (as the twin: the path's intervals, in scalar_t)
          int64_t n_full = std::max<int64_t>(steps > 0 ? static_cast<int64_t>(steps) : 0, previous + 1);
          if (stops && odp[r] >= stop_at) n_full = previous + 1;
          start_p[slot0 + n] = previous + 1;
          size_p[slot0 + n] = n_full - previous - 1;
          ray_p[slot0 + n] = r;
          const double g_tau = static_cast<double>(gtp[r]);
          if (optical_depth_only) {
            for (int64_t j = 0; j <= n; ++j) along_p[slot0 + j] = static_cast<scalar_t>(g_tau);
            continue;
          }
          // What lies behind each stretch, from the ray's end (sums in double): the depth sum
          // D = sum w m and the emitted radiance B = sum f L (f = w in colour mode, else T delta
          // (1 - e^-tau) / tau), w = T alpha.
          const double g_depth = static_cast<double>(gdp[r]);
          const scalar_t* g_e = emitting ? gep + r * C : nullptr;
          const scalar_t T_end = exp_neg(static_cast<scalar_t>(terms.totals[r - b0]));
          along_p[slot0 + n] = static_cast<scalar_t>(g_tau);
          slope_p[slot0 + n] = static_cast<scalar_t>(g_depth * static_cast<double>(T_end));
          tr_p[slot0 + n] = T_end;
          double depth_behind = 0.0;
          std::fill(emitted_behind.begin(), emitted_behind.end(), 0.0);
          for (int64_t j = n - 1; j >= 0; --j) {
            const int64_t i = first + j, t = i - base;
            const double Tj = static_cast<double>(T[t]), w = Tj * static_cast<double>(alpha[t]);
            depth_behind += w * static_cast<double>(mp[i]);
            double a = g_tau - g_depth * depth_behind;
            if (C > 0) {
              const double factor = color ? w : Tj * static_cast<double>(dp[i]) * static_cast<double>(rel[t]);
              const scalar_t* e = ep + i * es0;
              for (int64_t c = 0; c < C; ++c) {
                emitted_behind[c] += factor * static_cast<double>(e[c * es1]);
                a -= static_cast<double>(g_e[c]) * emitted_behind[c];
              }
            }
            along_p[slot0 + j] = static_cast<scalar_t>(a);
            slope_p[slot0 + j] = static_cast<scalar_t>(g_depth * Tj);
            tr_p[slot0 + j] = T[t];
          }
        }
      });
    });
  });
  return {start, size, ray, along, slope, transmittance};
}

}  // namespace

TORCH_LIBRARY_IMPL(torchvol, CPU, m) {
  m.impl("skipped_splat", &skipped_splat_cpu);
  m.impl("skipped_coefficients", &skipped_coefficients_cpu);
}

}  // namespace torchvol
