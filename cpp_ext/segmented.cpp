// Segmented (per-ray) work over packed samples: exclusive scans and sums (docs/design.md §5:
// one scan per ray, never one float32 cumsum across rays; accumulated in double),
// broadcasts, sample positions and the intervals' geometry.
#include <ATen/ATen.h>
#include <ATen/Dispatch.h>
#include <ATen/Parallel.h>
#include <torch/library.h>

#include <algorithm>
#include <optional>
#include <tuple>
#include <vector>

#include "segments.h"

namespace torchvol {
namespace {

at::Tensor segmented_cumsum_cpu(const at::Tensor& values, const at::Tensor& offsets, bool reverse) {
  TORCH_CHECK(values.dim() == 1, "segmented_cumsum: values must have shape (M,), got ", values.sizes());
  TORCH_CHECK(offsets.dim() == 1 && offsets.size(0) >= 1 && offsets.scalar_type() == at::kLong,
              "segmented_cumsum: offsets must be an int64 tensor (R + 1,), got ", offsets.scalar_type(),
              " ", offsets.sizes());
  const auto v = values.contiguous();
  const auto off = offsets.contiguous();
  const int64_t n_segments = off.size(0) - 1;
  const int64_t* off_ptr = off.const_data_ptr<int64_t>();
  TORCH_CHECK(off_ptr[0] == 0 && off_ptr[n_segments] == v.size(0),
              "segmented_cumsum: offsets must run from 0 to len(values) = ", v.size(0), ", got ",
              off_ptr[0], " to ", off_ptr[n_segments]);
  auto out = at::empty_like(v);
  AT_DISPATCH_FLOATING_TYPES(v.scalar_type(), "segmented_cumsum", [&] {
    const scalar_t* in = v.const_data_ptr<scalar_t>();
    scalar_t* o = out.mutable_data_ptr<scalar_t>();
    parallel_for_segments(off_ptr, n_segments, kSegmentGrain, [&](int64_t begin, int64_t end) {
      for (int64_t s = begin; s < end; ++s) {
        const int64_t first = off_ptr[s], last = off_ptr[s + 1];
        TORCH_CHECK(first <= last, "segmented_cumsum: offsets must be non-decreasing");
        double running = 0.0;
        if (!reverse) {
          for (int64_t i = first; i < last; ++i) {
            o[i] = static_cast<scalar_t>(running);
            running += static_cast<double>(in[i]);
          }
        } else {
          for (int64_t i = last - 1; i >= first; --i) {
            o[i] = static_cast<scalar_t>(running);
            running += static_cast<double>(in[i]);
          }
        }
      }
    });
  });
  return out;
}

at::Tensor segmented_sum_cpu(const at::Tensor& values, const at::Tensor& offsets) {
  TORCH_CHECK(values.dim() == 1 || values.dim() == 2,
              "segmented_sum: values must have shape (M,) or (M, C), got ", values.sizes());
  TORCH_CHECK(offsets.dim() == 1 && offsets.size(0) >= 1 && offsets.scalar_type() == at::kLong,
              "segmented_sum: offsets must be an int64 tensor (R + 1,), got ", offsets.scalar_type(), " ",
              offsets.sizes());
  const auto v = values.dim() == 1 ? values.reshape({-1, 1}).contiguous() : values.contiguous();
  const auto off = offsets.contiguous();
  const int64_t n_segments = off.size(0) - 1, channels = v.size(1);
  const int64_t* off_ptr = off.const_data_ptr<int64_t>();
  TORCH_CHECK(off_ptr[0] == 0 && off_ptr[n_segments] == v.size(0),
              "segmented_sum: offsets must run from 0 to len(values) = ", v.size(0), ", got ", off_ptr[0], " to ",
              off_ptr[n_segments]);
  auto out = at::empty({n_segments, channels}, v.options());
  AT_DISPATCH_FLOATING_TYPES(v.scalar_type(), "segmented_sum", [&] {
    const scalar_t* in = v.const_data_ptr<scalar_t>();
    scalar_t* o = out.mutable_data_ptr<scalar_t>();
    parallel_for_segments(off_ptr, n_segments, kSegmentGrain, [&](int64_t begin, int64_t end) {
      std::vector<double> running(channels);
      for (int64_t s = begin; s < end; ++s) {
        std::fill(running.begin(), running.end(), 0.0);
        for (int64_t i = off_ptr[s]; i < off_ptr[s + 1]; ++i)
          for (int64_t c = 0; c < channels; ++c) running[c] += static_cast<double>(in[i * channels + c]);
        for (int64_t c = 0; c < channels; ++c) o[s * channels + c] = static_cast<scalar_t>(running[c]);
      }
    });
  });
  return values.dim() == 1 ? out.reshape({n_segments}) : out;
}

at::Tensor segment_broadcast_cpu(const at::Tensor& values, const at::Tensor& offsets,
                                 std::optional<int64_t> total_hint) {
  TORCH_CHECK(values.dim() == 1 || values.dim() == 2,
              "segment_broadcast: values must have shape (R,) or (R, C), got ", values.sizes());
  TORCH_CHECK(offsets.dim() == 1 && offsets.size(0) == values.size(0) + 1 && offsets.scalar_type() == at::kLong,
              "segment_broadcast: offsets must be an int64 tensor (R + 1,) = (", values.size(0) + 1, ",), got ",
              offsets.scalar_type(), " ", offsets.sizes());
  const auto v = values.dim() == 1 ? values.reshape({-1, 1}).contiguous() : values.contiguous();
  const auto off = offsets.contiguous();
  const int64_t n_segments = v.size(0), channels = v.size(1);
  const int64_t* off_ptr = off.const_data_ptr<int64_t>();
  TORCH_CHECK(off_ptr[0] == 0, "segment_broadcast: offsets must start at 0, got ", off_ptr[0]);
  const int64_t total = off_ptr[n_segments];
  TORCH_CHECK(!total_hint.has_value() || *total_hint == total, "segment_broadcast: total must be offsets[-1] = ",
              total, ", got ", total_hint.value_or(-1));
  auto out = at::empty({total, channels}, v.options());
  AT_DISPATCH_FLOATING_TYPES(v.scalar_type(), "segment_broadcast", [&] {
    const scalar_t* in = v.const_data_ptr<scalar_t>();
    scalar_t* o = out.mutable_data_ptr<scalar_t>();
    parallel_for_segments(off_ptr, n_segments, kSegmentGrain, [&](int64_t begin, int64_t end) {
      for (int64_t s = begin; s < end; ++s)
        for (int64_t i = off_ptr[s]; i < off_ptr[s + 1]; ++i)
          for (int64_t c = 0; c < channels; ++c) o[i * channels + c] = in[s * channels + c];
    });
  });
  return values.dim() == 1 ? out.reshape({total}) : out;
}

// Points along rays: out[m, k] = base[r] + distances[m, k] * directions[r] for the rows
// m of segment r (a segment broadcast of both fused with the axpy: no (M, 3) copies).
at::Tensor ray_points_cpu(const at::Tensor& base, const at::Tensor& directions, const at::Tensor& offsets,
                          const at::Tensor& distances) {
  TORCH_CHECK(base.dim() == 2 && base.size(1) == 3 && directions.sizes() == base.sizes(),
              "ray_points: base and directions must have shape (R, 3), got ", base.sizes(), " and ",
              directions.sizes());
  TORCH_CHECK(distances.dim() == 2, "ray_points: distances must have shape (M, K), got ", distances.sizes());
  TORCH_CHECK(base.scalar_type() == directions.scalar_type() && base.scalar_type() == distances.scalar_type(),
              "ray_points: base, directions and distances must share a dtype");
  const int64_t R = base.size(0), K = distances.size(1);
  TORCH_CHECK(offsets.dim() == 1 && offsets.size(0) == R + 1 && offsets.scalar_type() == at::kLong,
              "ray_points: offsets must be an int64 tensor (R + 1,) = (", R + 1, ",), got ", offsets.scalar_type(),
              " ", offsets.sizes());
  const auto b = base.contiguous(), d = directions.contiguous(), s = distances.contiguous(), off = offsets.contiguous();
  const int64_t* off_ptr = off.const_data_ptr<int64_t>();
  TORCH_CHECK(off_ptr[0] == 0 && off_ptr[R] == s.size(0), "ray_points: offsets must run from 0 to M = ", s.size(0),
              ", got ", off_ptr[0], " to ", off_ptr[R]);
  auto out = at::empty({s.size(0), K, 3}, s.options());
  AT_DISPATCH_FLOATING_TYPES(s.scalar_type(), "ray_points", [&] {
    const scalar_t* bp = b.const_data_ptr<scalar_t>();
    const scalar_t* dp = d.const_data_ptr<scalar_t>();
    const scalar_t* sp = s.const_data_ptr<scalar_t>();
    scalar_t* op = out.mutable_data_ptr<scalar_t>();
    parallel_for_segments(off_ptr, R, kSegmentGrain, [&](int64_t begin, int64_t end) {
      for (int64_t r = begin; r < end; ++r) {
        TORCH_CHECK(off_ptr[r] <= off_ptr[r + 1], "ray_points: offsets must be non-decreasing");
        const scalar_t b0 = bp[3 * r], b1 = bp[3 * r + 1], b2 = bp[3 * r + 2];
        const scalar_t d0 = dp[3 * r], d1 = dp[3 * r + 1], d2 = dp[3 * r + 2];
        for (int64_t i = off_ptr[r] * K; i < off_ptr[r + 1] * K; ++i) {
          const scalar_t t = sp[i];
          op[3 * i] = b0 + t * d0;
          op[3 * i + 1] = b1 + t * d1;
          op[3 * i + 2] = b2 + t * d2;
        }
      }
    });
  });
  return out;
}

// Geometry of packed intervals (torchvol/march/quadrature.py's interval_geometry and the
// midpoint distances render needs, in one pass): interval k of ray r (path length L_r)
// is [k step, min((k + 1) step, L_r)] from the box entry, its length min(max(L_r - k step,
// 0), step) taken directly (docs/design.md §5); node j is start + fractions[j] * length (the
// quadrature rule's nodes, torchvol/ops/rules.py, passed as data); midpoint[m] = (t_near[r] + start)
// + length / 2 where t_near is given. The same float operations as the torch twin, in the same order.
std::tuple<at::Tensor, at::Tensor, at::Tensor> interval_nodes_cpu(const std::optional<at::Tensor>& interval_index,
                                                                  const at::Tensor& offsets,
                                                                  const at::Tensor& path_length,
                                                                  const std::optional<at::Tensor>& t_near, double step,
                                                                  c10::ArrayRef<double> fractions) {
  const bool indexed = interval_index.has_value() && interval_index->defined();
  if (indexed) {
    TORCH_CHECK(interval_index->dim() == 1 && interval_index->scalar_type() == at::kLong,
                "interval_nodes: interval_index must be an int64 tensor (M,), got ", interval_index->scalar_type(),
                " ", interval_index->sizes());
  }
  TORCH_CHECK(path_length.dim() == 1, "interval_nodes: path_length must have shape (R,), got ", path_length.sizes());
  const int64_t R = path_length.size(0);
  TORCH_CHECK(offsets.dim() == 1 && offsets.size(0) == R + 1 && offsets.scalar_type() == at::kLong,
              "interval_nodes: offsets must be an int64 tensor (R + 1,) = (", R + 1, ",), got ",
              offsets.scalar_type(), " ", offsets.sizes());
  const auto off = offsets.contiguous();
  const int64_t* off_ptr = off.const_data_ptr<int64_t>();
  TORCH_CHECK(off_ptr[0] == 0 && off_ptr[R] >= 0, "interval_nodes: offsets must run from 0 to M >= 0, got ",
              off_ptr[0], " to ", off_ptr[R]);
  const int64_t M = indexed ? interval_index->size(0) : off_ptr[R];
  const bool with_midpoint = t_near.has_value() && t_near->defined();
  if (with_midpoint) {
    TORCH_CHECK(t_near->sizes() == path_length.sizes() && t_near->scalar_type() == path_length.scalar_type(),
                "interval_nodes: t_near must match path_length (", R, ",) ", path_length.scalar_type(), ", got ",
                t_near->scalar_type(), " ", t_near->sizes());
  }
  TORCH_CHECK(step > 0, "interval_nodes: step must be > 0, got ", step);
  const int64_t K = static_cast<int64_t>(fractions.size());
  TORCH_CHECK(K >= 1, "interval_nodes: a rule needs at least one node, got none");
  for (const double f : fractions) {
    TORCH_CHECK(f >= 0.0 && f <= 1.0, "interval_nodes: node fractions must lie in [0, 1], got ", f);
  }
  const at::Tensor idx = indexed ? interval_index->contiguous() : at::Tensor();
  const auto len = path_length.contiguous();
  const at::Tensor tn = with_midpoint ? t_near->contiguous() : at::Tensor();
  TORCH_CHECK(off_ptr[0] == 0 && off_ptr[R] == M, "interval_nodes: offsets must run from 0 to M = ", M, ", got ",
              off_ptr[0], " to ", off_ptr[R]);
  auto length = at::empty({M}, len.options());
  auto nodes = at::empty({M, K}, len.options());
  auto midpoint = at::empty({with_midpoint ? M : 0}, len.options());
  AT_DISPATCH_FLOATING_TYPES(len.scalar_type(), "interval_nodes", [&] {
    const int64_t* kp = indexed ? idx.const_data_ptr<int64_t>() : nullptr;
    const scalar_t* lp = len.const_data_ptr<scalar_t>();
    const scalar_t* tp = with_midpoint ? tn.const_data_ptr<scalar_t>() : nullptr;
    scalar_t* out_length = length.mutable_data_ptr<scalar_t>();
    scalar_t* out_nodes = nodes.mutable_data_ptr<scalar_t>();
    scalar_t* out_mid = with_midpoint ? midpoint.mutable_data_ptr<scalar_t>() : nullptr;
    const scalar_t h = static_cast<scalar_t>(step), half = static_cast<scalar_t>(0.5);
    std::vector<scalar_t> f(fractions.begin(), fractions.end());  // node j at start + f[j] * length
    parallel_for_segments(off_ptr, R, kSegmentGrain, [&](int64_t begin, int64_t end) {
      for (int64_t r = begin; r < end; ++r) {
        TORCH_CHECK(off_ptr[r] <= off_ptr[r + 1], "interval_nodes: offsets must be non-decreasing");
        const scalar_t L = lp[r];
        const int64_t first = off_ptr[r];
        for (int64_t m = first; m < off_ptr[r + 1]; ++m) {
          const scalar_t start = static_cast<scalar_t>(kp ? kp[m] : m - first) * h;
          const scalar_t rest = L - start;
          const scalar_t d = rest < scalar_t(0) ? scalar_t(0) : (rest > h ? h : rest);
          out_length[m] = d;
          for (int64_t j = 0; j < K; ++j) out_nodes[K * m + j] = start + f[j] * d;
          if (with_midpoint) out_mid[m] = (tp[r] + start) + half * d;
        }
      }
    });
  });
  return {length, nodes, midpoint};
}

// Its backward: (grad_base (R, 3), grad_directions (R, 3), grad_distances (M, K)); the
// per-ray sums accumulate in double.
std::tuple<at::Tensor, at::Tensor, at::Tensor> ray_points_backward_cpu(const at::Tensor& grad,
                                                                       const at::Tensor& directions,
                                                                       const at::Tensor& offsets,
                                                                       const at::Tensor& distances) {
  TORCH_CHECK(distances.dim() == 2 && grad.dim() == 3 && grad.size(0) == distances.size(0) &&
                  grad.size(1) == distances.size(1) && grad.size(2) == 3,
              "ray_points_backward: grad must have shape (M, K, 3) with distances (M, K), got ", grad.sizes(), " and ",
              distances.sizes());
  const int64_t R = directions.size(0), K = distances.size(1);
  TORCH_CHECK(offsets.dim() == 1 && offsets.size(0) == R + 1, "ray_points_backward: offsets must have shape (R + 1,)");
  const auto g = grad.contiguous(), d = directions.contiguous(), s = distances.contiguous(), off = offsets.contiguous();
  const int64_t* off_ptr = off.const_data_ptr<int64_t>();
  auto grad_base = at::empty({R, 3}, s.options());
  auto grad_dir = at::empty({R, 3}, s.options());
  auto grad_dist = at::empty_like(s);
  AT_DISPATCH_FLOATING_TYPES(s.scalar_type(), "ray_points_backward", [&] {
    const scalar_t* gp = g.const_data_ptr<scalar_t>();
    const scalar_t* dp = d.const_data_ptr<scalar_t>();
    const scalar_t* sp = s.const_data_ptr<scalar_t>();
    scalar_t* gb = grad_base.mutable_data_ptr<scalar_t>();
    scalar_t* gd = grad_dir.mutable_data_ptr<scalar_t>();
    scalar_t* gs = grad_dist.mutable_data_ptr<scalar_t>();
    parallel_for_segments(off_ptr, R, kSegmentGrain, [&](int64_t begin, int64_t end) {
      for (int64_t r = begin; r < end; ++r) {
        const double d0 = dp[3 * r], d1 = dp[3 * r + 1], d2 = dp[3 * r + 2];
        double b0 = 0, b1 = 0, b2 = 0, e0 = 0, e1 = 0, e2 = 0;
        for (int64_t i = off_ptr[r] * K; i < off_ptr[r + 1] * K; ++i) {
          const double g0 = gp[3 * i], g1 = gp[3 * i + 1], g2 = gp[3 * i + 2], t = sp[i];
          b0 += g0;
          b1 += g1;
          b2 += g2;
          e0 += t * g0;
          e1 += t * g1;
          e2 += t * g2;
          gs[i] = static_cast<scalar_t>(g0 * d0 + g1 * d1 + g2 * d2);
        }
        gb[3 * r] = static_cast<scalar_t>(b0);
        gb[3 * r + 1] = static_cast<scalar_t>(b1);
        gb[3 * r + 2] = static_cast<scalar_t>(b2);
        gd[3 * r] = static_cast<scalar_t>(e0);
        gd[3 * r + 1] = static_cast<scalar_t>(e1);
        gd[3 * r + 2] = static_cast<scalar_t>(e2);
      }
    });
  });
  return {grad_base, grad_dir, grad_dist};
}

}  // namespace

TORCH_LIBRARY_IMPL(torchvol, CPU, m) {
  m.impl("segmented_cumsum", &segmented_cumsum_cpu);
  m.impl("segmented_sum", &segmented_sum_cpu);
  m.impl("segment_broadcast", &segment_broadcast_cpu);
  m.impl("ray_points", &ray_points_cpu);
  m.impl("ray_points_backward", &ray_points_backward_cpu);
  m.impl("interval_nodes", &interval_nodes_cpu);
}

}  // namespace torchvol
