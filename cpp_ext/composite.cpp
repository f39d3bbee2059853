// Fused compositing of packed intervals along rays, and its backward.
//
// Per ray r, intervals k = offsets[r] .. offsets[r + 1] - 1 in order, with
// constant density s_k over length d_k (tau_k = s_k d_k), midpoint distance m_k
// and emission e_k (C channels):
//
//   T_k = exp(-sum_{j<k} tau_j),  w_k = T_k (1 - exp(-tau_k)),
//   f_k = T_k d_k (1 - exp(-tau_k)) / tau_k   ("source": emission per unit length)
//   f_k = w_k                                 ("color": the source is s_k e_k),
//   emitted_r = sum_k f_k e_k,  optical_depth_r = sum_k tau_k,  depth_r = sum_k w_k m_k.
//
// This is torchvol/march/quadrature.py's `composite` plus the depth sum in one pass,
// which is its torch twin (tests/ops/test_composite.py). Everything is accumulated in
// double and rounded once. The backward walks each ray from its end, carrying
// the suffix sum of what every later interval contributes (each depends on
// tau_k through its transmittance): d loss / d tau_k = local terms - suffix_k + g_tau.
// T_k = exp(-before_k) with before_k scanned in double and rounded once (never a
// product of (1 - alpha)) and alpha_k = 1 - exp(-tau_k), in the input's precision as
// the twin has them (float32: vectorisable polynomial forms); the rest, and every sum,
// in double.
#include <ATen/ATen.h>
#include <ATen/Dispatch.h>
#include <ATen/Parallel.h>
#include <torch/library.h>

#include <algorithm>
#include <cmath>
#include <cstring>
#include <optional>
#include <type_traits>
#include <tuple>
#include <vector>

#include "composite.h"
#include "segments.h"

namespace torchvol {
namespace {

// Its derivative, (e^{-x} - exprel(x)) / x, from alpha and exprel(x).
inline double exprel_neg_derivative(double x, double alpha, double exprel) {
  if (x < 1e-2) {  // sum_{n>=1} n (-1)^n x^{n-1} / (n + 1)!, Horner over 6 terms (error < 1e-16)
    return -1.0 / 2 + x * (1.0 / 3 + x * (-1.0 / 8 + x * (1.0 / 30 + x * (-1.0 / 144 + x * (1.0 / 840)))));
  }
  return ((1.0 - alpha) - exprel) / x;
}

struct Checked {
  // density and emission keep their strides (they are usually columns of one stacked
  // lookup: no copy); emission is (M, C), C may be 0.
  at::Tensor density, length, midpoint, offsets, emission;
  int64_t rays, intervals, channels, density_stride, emission_stride0, emission_stride1;
};

Checked check_inputs(const char* op, const at::Tensor& density, const at::Tensor& length, const at::Tensor& midpoint,
                     const at::Tensor& offsets, const std::optional<at::Tensor>& emission) {
  TORCH_CHECK(density.dim() == 1, op, ": density must have shape (M,), got ", density.sizes());
  const int64_t m = density.size(0);
  TORCH_CHECK(length.dim() == 1 && length.size(0) == m && midpoint.dim() == 1 && midpoint.size(0) == m, op,
              ": length and midpoint must have shape (M,) = (", m, ",), got ", length.sizes(), " and ",
              midpoint.sizes());
  TORCH_CHECK(length.scalar_type() == density.scalar_type() && midpoint.scalar_type() == density.scalar_type(), op,
              ": density, length and midpoint must share a dtype");
  TORCH_CHECK(offsets.dim() == 1 && offsets.size(0) >= 1 && offsets.scalar_type() == at::kLong, op,
              ": offsets must be an int64 tensor (R + 1,), got ", offsets.scalar_type(), " ", offsets.sizes());
  Checked c;
  c.density = density;
  c.density_stride = density.stride(0);
  c.length = length.contiguous();
  c.midpoint = midpoint.contiguous();
  c.offsets = offsets.contiguous();
  if (emission.has_value() && emission->defined()) {
    TORCH_CHECK(emission->dim() == 2 && emission->size(0) == m, op, ": emission must have shape (M, C) with M = ", m,
                ", got ", emission->sizes());
    TORCH_CHECK(emission->scalar_type() == density.scalar_type(), op, ": emission must have density's dtype");
    c.emission = *emission;
  } else {
    c.emission = at::empty({m, 0}, density.options());
  }
  c.emission_stride0 = c.emission.stride(0);
  c.emission_stride1 = c.emission.stride(1);
  c.rays = c.offsets.size(0) - 1;
  c.intervals = m;
  c.channels = c.emission.size(1);
  const int64_t* off = c.offsets.const_data_ptr<int64_t>();
  TORCH_CHECK(off[0] == 0 && off[c.rays] == m, op, ": offsets must run from 0 to M = ", m, ", got ", off[0], " to ",
              off[c.rays]);
  return c;
}

std::tuple<at::Tensor, at::Tensor, at::Tensor> composite_rays_cpu(const at::Tensor& density, const at::Tensor& length,
                                                                  const at::Tensor& midpoint,
                                                                  const at::Tensor& offsets,
                                                                  const std::optional<at::Tensor>& emission,
                                                                  bool color) {
  const Checked in = check_inputs("composite_rays", density, length, midpoint, offsets, emission);
  const int64_t R = in.rays, C = in.channels;
  auto emitted = at::empty({R, C}, in.density.options());
  auto optical_depth = at::empty({R}, in.density.options());
  auto depth = at::empty({R}, in.density.options());
  AT_DISPATCH_FLOATING_TYPES(in.density.scalar_type(), "composite_rays", [&] {
    const scalar_t* s = in.density.const_data_ptr<scalar_t>();
    const scalar_t* d = in.length.const_data_ptr<scalar_t>();
    const scalar_t* mid = in.midpoint.const_data_ptr<scalar_t>();
    const scalar_t* e = in.emission.const_data_ptr<scalar_t>();
    const int64_t* off = in.offsets.const_data_ptr<int64_t>();
    const int64_t ds = in.density_stride, es0 = in.emission_stride0, es1 = in.emission_stride1;
    scalar_t* out_e = emitted.mutable_data_ptr<scalar_t>();
    scalar_t* out_tau = optical_depth.mutable_data_ptr<scalar_t>();
    scalar_t* out_depth = depth.mutable_data_ptr<scalar_t>();
    parallel_for_segments(off, R, kSegmentGrain, [&](int64_t begin, int64_t end) {
      double stack[kStackChannels];
      std::vector<double> heap(C > kStackChannels ? C : 0);
      double* acc = C > kStackChannels ? heap.data() : stack;
      for (int64_t r = begin; r < end; ++r) {
        TORCH_CHECK(off[r] <= off[r + 1], "composite_rays: offsets must be non-decreasing");
      }
      // The terms of a block of rays at once (the exponentials in one pass over its
      // intervals), then each ray's sums: the values of composite_ray, ray by ray.
      RayTerms<scalar_t> terms;
      const ForwardInputs<scalar_t> args{d, mid, e, es0, es1, C, color};
      for_segment_blocks(off, begin, end, kTermsBlock, [&](int64_t b0, int64_t b1) {
        terms.compute_rays(s, ds, d, off, b0, b1);
        if (C > 0 && !color) terms.source_factors(off[b1] - off[b0]);
        for (int64_t r = b0; r < b1; ++r) {
          double depth_sum;
          ray_outputs(terms, args, off[r], off[r + 1], acc, &depth_sum);
          for (int64_t c = 0; c < C; ++c) out_e[r * C + c] = static_cast<scalar_t>(acc[c]);
          out_tau[r] = static_cast<scalar_t>(terms.totals[r - b0]);
          out_depth[r] = static_cast<scalar_t>(depth_sum);
        }
      });
    });
  });
  return {emitted, optical_depth, depth};
}

// What the backward reads and writes per interval besides the RayTerms.
template <typename scalar_t>
struct BackwardArgs {
  const scalar_t* density;
  int64_t density_stride;
  const scalar_t* length;
  const scalar_t* midpoint;
  const scalar_t* emission;
  int64_t emission_stride0, emission_stride1, channels;
  bool color;
  scalar_t* grad_density;
  scalar_t* grad_length;    // null where not asked for
  scalar_t* grad_midpoint;  // null where not asked for
  scalar_t* grad_emission;
};

// Per-interval scratch of the backward (double), reused across rays.
struct BackwardScratch {
  std::vector<double> local, contrib, df_dlength;
  void resize(int64_t n, bool with_length) {
    local.resize(n);
    contrib.resize(n);
    if (with_length) df_dlength.resize(n);
  }
};

// One ray's gradients: NC channels when known at compile time (-1: any), the ray's output
// gradients ge[0 .. C), g_tau, g_depth. Two passes: first every interval's own terms (no
// dependence between intervals, so the loop vectorises: branch-free selects where the
// scalar forms branch, the same values), then the scan from the ray's end that subtracts
// what every later interval contributes through its transmittance.
template <typename scalar_t, int NC>
inline void ray_backward(const RayTerms<scalar_t>& terms, const BackwardArgs<scalar_t> a, const scalar_t* ge,
                         double g_tau, double g_depth, int64_t first, int64_t last, BackwardScratch& scratch) {
  const int64_t C = NC >= 0 ? NC : a.channels;
  const int64_t n = last - first;
  constexpr int kLocal = NC > 0 ? NC : 1;
  double ge_local[kLocal] = {};
  if (NC > 0) {
    for (int c = 0; c < NC; ++c) ge_local[c] = static_cast<double>(ge[c]);
  }
  scratch.resize(n, a.grad_length != nullptr);
  double* __restrict__ local = scratch.local.data();      // d/d tau of the interval's own terms
  double* __restrict__ contrib = scratch.contrib.data();  // what it adds to the suffix
  double* __restrict__ slope = scratch.df_dlength.data();  // g df/d(length) at fixed tau
  const bool want_length = a.grad_length != nullptr;
  const scalar_t* __restrict__ d = a.length + first;
  const scalar_t* __restrict__ mid = a.midpoint + first;
  const scalar_t* __restrict__ e = a.emission + first * a.emission_stride0;
  const scalar_t* __restrict__ tau_p = terms.tau.data() + (first - terms.base);
  const scalar_t* __restrict__ T_p = terms.T.data() + (first - terms.base);
  const scalar_t* __restrict__ alpha_p = terms.alpha.data() + (first - terms.base);
  scalar_t* __restrict__ out_e = a.grad_emission + first * C;
  const int64_t es0 = a.emission_stride0, es1 = a.emission_stride1;
  const bool color = a.color;
  for (int64_t j = 0; j < n; ++j) {
    const double dk = d[j], tau = tau_p[j], T = T_p[j], alpha = alpha_p[j];
    const double w = T * alpha, dw_dtau = T * (1.0 - alpha);
    double g = 0.0;  // sum_c grad_emitted_c e_kc
    for (int64_t c = 0; c < C; ++c)
      g += (NC > 0 ? ge_local[c] : static_cast<double>(ge[c])) * static_cast<double>(e[j * es0 + c * es1]);
    double f = 0.0, df_dtau = 0.0, df_dlength = 0.0;
    if (NC != 0) {
      // "source": exprel_neg and exprel_neg_derivative as selects (both sides computed,
      // no branch: the loop vectorises), the same values; "color": w and its slope.
      const double x = tau < 1e-8 ? 1.0 - 0.5 * tau : alpha / tau;
      const double series =
          -1.0 / 2 + tau * (1.0 / 3 + tau * (-1.0 / 8 + tau * (1.0 / 30 + tau * (-1.0 / 144 + tau * (1.0 / 840)))));
      const double dx = tau < 1e-2 ? series : ((1.0 - alpha) - x) / tau;
      f = color ? w : T * dk * x;
      df_dtau = color ? dw_dtau : T * dk * dx;
      df_dlength = color ? 0.0 : T * x;
    }
    const double m = mid[j];
    local[j] = g * df_dtau + g_depth * m * dw_dtau;
    contrib[j] = g * f + g_depth * m * w;
    if (want_length) slope[j] = g * df_dlength;  // (invariant: the compiler unswitches it)
    for (int64_t c = 0; c < C; ++c)
      out_e[j * C + c] = static_cast<scalar_t>((NC > 0 ? ge_local[c] : static_cast<double>(ge[c])) * f);
  }
  if (a.grad_midpoint) {
    for (int64_t j = 0; j < n; ++j) {
      a.grad_midpoint[first + j] = static_cast<scalar_t>(g_depth * (static_cast<double>(T_p[j]) * alpha_p[j]));
    }
  }
  const scalar_t* __restrict__ s = a.density + first * a.density_stride;
  const int64_t ds = a.density_stride;
  scalar_t* __restrict__ gd = a.grad_density + first;
  scalar_t* __restrict__ gl = a.grad_length ? a.grad_length + first : nullptr;
  double suffix = 0.0;  // sum over later intervals j of g_j f_j + g_depth m_j w_j
  for (int64_t j = n - 1; j >= 0; --j) {
    const double grad_tau = local[j] - suffix + g_tau;
    gd[j] = static_cast<scalar_t>(grad_tau * static_cast<double>(d[j]));
    if (gl) gl[j] = static_cast<scalar_t>(grad_tau * static_cast<double>(s[j * ds]) + slope[j]);
    suffix += contrib[j];
  }
}

// Gradients of density, length, midpoint and emission (the last (M, 0) without emission;
// length's and midpoint's (0,) unless asked for).
std::tuple<at::Tensor, at::Tensor, at::Tensor, at::Tensor> composite_rays_backward_cpu(
    const at::Tensor& grad_emitted, const at::Tensor& grad_optical_depth, const at::Tensor& grad_depth,
    const at::Tensor& density, const at::Tensor& length, const at::Tensor& midpoint, const at::Tensor& offsets,
    const std::optional<at::Tensor>& emission, bool color, bool length_grad, bool midpoint_grad) {
  const Checked in = check_inputs("composite_rays_backward", density, length, midpoint, offsets, emission);
  const int64_t R = in.rays, C = in.channels, M = in.intervals;
  TORCH_CHECK(grad_emitted.dim() == 2 && grad_emitted.size(0) == R && grad_emitted.size(1) == C,
              "composite_rays_backward: grad_emitted must have shape (R, C) = (", R, ", ", C, "), got ",
              grad_emitted.sizes());
  TORCH_CHECK(grad_optical_depth.dim() == 1 && grad_optical_depth.size(0) == R && grad_depth.dim() == 1 &&
                  grad_depth.size(0) == R,
              "composite_rays_backward: grad_optical_depth and grad_depth must have shape (R,) = (", R, ",)");
  const auto g_e = grad_emitted.to(in.density.scalar_type()).contiguous();
  const auto g_tau = grad_optical_depth.to(in.density.scalar_type()).contiguous();
  const auto g_depth = grad_depth.to(in.density.scalar_type()).contiguous();
  auto grad_density = at::empty({M}, in.density.options());
  auto grad_length = at::empty({length_grad ? M : 0}, in.density.options());
  auto grad_midpoint = at::empty({midpoint_grad ? M : 0}, in.density.options());
  auto grad_emission = at::empty({M, C}, in.density.options());
  AT_DISPATCH_FLOATING_TYPES(in.density.scalar_type(), "composite_rays_backward", [&] {
    const BackwardArgs<scalar_t> args{in.density.const_data_ptr<scalar_t>(),
                                      in.density_stride,
                                      in.length.const_data_ptr<scalar_t>(),
                                      in.midpoint.const_data_ptr<scalar_t>(),
                                      in.emission.const_data_ptr<scalar_t>(),
                                      in.emission_stride0,
                                      in.emission_stride1,
                                      C,
                                      color,
                                      grad_density.mutable_data_ptr<scalar_t>(),
                                      length_grad ? grad_length.mutable_data_ptr<scalar_t>() : nullptr,
                                      midpoint_grad ? grad_midpoint.mutable_data_ptr<scalar_t>() : nullptr,
                                      grad_emission.mutable_data_ptr<scalar_t>()};
    const int64_t* off = in.offsets.const_data_ptr<int64_t>();
    const scalar_t* ge = g_e.const_data_ptr<scalar_t>();
    const scalar_t* gt = g_tau.const_data_ptr<scalar_t>();
    const scalar_t* gd = g_depth.const_data_ptr<scalar_t>();
    parallel_for_segments(off, R, kSegmentGrain, [&](int64_t begin, int64_t end) {
      for (int64_t r = begin; r < end; ++r) {
        TORCH_CHECK(off[r] <= off[r + 1], "composite_rays_backward: offsets must be non-decreasing");
      }
      // The terms of a block of rays at once, as the forward has them (see there).
      RayTerms<scalar_t> terms;
      BackwardScratch scratch;
      for_segment_blocks(off, begin, end, kTermsBlock, [&](int64_t b0, int64_t b1) {
        terms.compute_rays(args.density, args.density_stride, args.length, off, b0, b1);
        for (int64_t r = b0; r < b1; ++r) {
          const int64_t first = off[r], last = off[r + 1];
          const scalar_t* ge_r = ge + r * C;
          switch (C) {  // the usual channel counts with their gradients in registers
            case 0: ray_backward<scalar_t, 0>(terms, args, ge_r, gt[r], gd[r], first, last, scratch); break;
            case 1: ray_backward<scalar_t, 1>(terms, args, ge_r, gt[r], gd[r], first, last, scratch); break;
            case 3: ray_backward<scalar_t, 3>(terms, args, ge_r, gt[r], gd[r], first, last, scratch); break;
            case 4: ray_backward<scalar_t, 4>(terms, args, ge_r, gt[r], gd[r], first, last, scratch); break;
            default: ray_backward<scalar_t, -1>(terms, args, ge_r, gt[r], gd[r], first, last, scratch);
          }
        }
      });
    });
  });
  return {grad_density, grad_length, grad_midpoint, grad_emission};
}

}  // namespace

TORCH_LIBRARY_IMPL(torchvol, CPU, m) {
  m.impl("composite_rays", &composite_rays_cpu);
  m.impl("composite_rays_backward", &composite_rays_backward_cpu);
}

}  // namespace torchvol
