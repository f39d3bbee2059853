// The forward terms of compositing one ray (composite.cpp's composite_rays), shared with the
// fused march (march.cpp), which composites each ray as it walks it: the same arithmetic,
// so the same bits. In an anonymous namespace, as they were in composite.cpp: each
// translation unit gets its own copy (the AVX2 clones of clones.h need internal linkage).
#pragma once

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <type_traits>
#include <vector>

#include "clones.h"

namespace torchvol {
namespace {

// (1 - e^{-x}) / x for x >= 0 from alpha = 1 - e^{-x} = -expm1(-x), accurate near 0.
inline double exprel_neg(double x, double alpha) { return x < 1e-8 ? 1.0 - 0.5 * x : alpha / x; }

// e^{-x} for float x, branch-free so that loops over arrays vectorise (with
// -fno-trapping-math, setup.py): x = n ln2 - r, e^{-x} = 2^-n e^r with |r| <= ln2 / 2
// and e^r by its Taylor polynomial to r^7 (truncation < 1e-8 relative: within 2 ulp of
// std::exp); 0 beyond x = 87 (< 2e-38); x below -87 (negative optical depths, from
// unvalidated grids) is taken as -87 (e^87 = 6e37, where std::exp overflows at 88.7).
inline float exp_neg_float(float x) {
  const float big = 87.0f;
  const float xc = x < big ? (x > -big ? x : -big) : big;
  const float v = xc * 1.44269504f;
  // round(x / ln2), |n| <= 126, halves away from 0: copysign, not a select on v's sign (GCC
  // then computes what follows twice, once per side, in the vectorised loops: 69 -> 57 AVX2
  // instructions per 8 values; the same n for every float, -0 included: checked on all 2^32).
  const int n = static_cast<int>(v + std::copysign(0.5f, v));
  const float nf = static_cast<float>(n);
  const float r = (nf * 0.693145752f - xc) + nf * 1.42860677e-06f;  // n ln2 - x, ln2 split hi + lo
  float p = 1.0f / 5040;
  p = p * r + 1.0f / 720;
  p = p * r + 1.0f / 120;
  p = p * r + 1.0f / 24;
  p = p * r + 1.0f / 6;
  p = p * r + 0.5f;
  p = p * r + 1.0f;
  p = p * r + 1.0f;
  const int bits = (127 - n) << 23;  // 2^-n
  float scale;
  std::memcpy(&scale, &bits, sizeof scale);
  // 0 past the clamp; NaN stays NaN (x itself: a select, so the loop still vectorises),
  // as in torch.exp and the float64 path.
  const float keep = x < big ? 1.0f : (x >= big ? 0.0f : x);
  return p * scale * keep;
}

// 1 - e^{-x} for float x near 0: its Taylor polynomial, for |x| < 1/4 (no cancellation;
// truncation < 1e-9 relative). Elsewhere 1 - e^{-x} (cancellation at most a factor 3.5).
inline float one_minus_exp_neg_series(float x) {
  float p = -1.0f / 40320;
  p = p * x + 1.0f / 5040;
  p = p * x - 1.0f / 720;
  p = p * x + 1.0f / 120;
  p = p * x - 1.0f / 24;
  p = p * x + 1.0f / 6;
  p = p * x - 0.5f;
  p = p * x + 1.0f;
  return p * x;
}

// Array forms of the float32 exponentials, also compiled for AVX2 and AVX-512 (clones.h):
// composite_rays forward 10-15 % faster with AVX2 where the CPU has it, the same bits.
TORCHVOL_AVX512_CLONES void exp_neg_floats(const float* __restrict__ x, float* __restrict__ out, int64_t n) {
  for (int64_t j = 0; j < n; ++j) out[j] = exp_neg_float(x[j]);
}

// 1 - e^{-x}: the series for |x| < 1/4, else 1 - exp_neg_float(x). Two loops, each a single
// select, so that both vectorise (one loop with both selects does not: GCC leaves it scalar,
// 4-5x the instructions).
TORCHVOL_AVX512_CLONES void one_minus_exp_neg_floats(const float* __restrict__ x, float* __restrict__ out,
                                                    int64_t n) {
  for (int64_t j = 0; j < n; ++j) out[j] = exp_neg_float(x[j]);
  for (int64_t j = 0; j < n; ++j) {
    const float magnitude = x[j] < 0.0f ? -x[j] : x[j];  // (NaN: not below 1/4, takes 1 - e^{-x})
    out[j] = magnitude < 0.25f ? one_minus_exp_neg_series(x[j]) : 1.0f - out[j];
  }
}

// e^{-x} as RayTerms computes T: exp_neg_float for float32, std::exp for float64.
template <typename scalar_t>
inline scalar_t exp_neg(scalar_t x) {
  if constexpr (std::is_same_v<scalar_t, float>) {
    return exp_neg_float(x);
  } else {
    return std::exp(-x);
  }
}

// Intervals whose terms (RayTerms::compute_rays) are computed in one pass: whole rays, about
// this many intervals (a few short rays share one vectorised pass; the arrays stay in cache).
constexpr int64_t kTermsBlock = 2048;

// Per interval of one ray (n intervals): T = exp(-before) with `before` the exclusive
// optical depth scanned in double and rounded once (never a product of (1 - alpha)),
// and alpha = 1 - exp(-tau). float32: the branch-free forms above over whole arrays
// (they vectorise); float64: std::exp / std::expm1.
template <typename scalar_t>
struct RayTerms {
  std::vector<scalar_t> tau, before, T, alpha, rel;
  std::vector<double> totals;  // each ray's optical depth (compute_rays)
  int64_t base = 0;            // the packed index of entry 0

  // Fills the per-interval terms of one ray's n intervals (s, d point at its first, the
  // packed interval `first`); returns its optical depth (the scan's total).
  double compute(const scalar_t* s, int64_t ds, const scalar_t* d, int64_t n, int64_t first = 0) {
    base = first;
    resize(n);
    const double running = scan(s, ds, d, 0, n);
    exponentials(n);
    return running;
  }

  // The terms of every interval of rays begin .. end - 1, packed by off (interval k of the
  // packed arrays s (stride ds) and d at entry k - base), each ray scanned on its own: per
  // interval the values compute() gives ray by ray, with the exponentials over the whole
  // range in one pass (rays of a few intervals pay no per-ray pass). totals[r - begin] is
  // ray r's optical depth.
  void compute_rays(const scalar_t* s, int64_t ds, const scalar_t* d, const int64_t* off, int64_t begin,
                    int64_t end) {
    base = off[begin];
    const int64_t n = off[end] - base;
    resize(n);
    totals.resize(end - begin);
    for (int64_t r = begin; r < end; ++r) {
      totals[r - begin] = scan(s + off[r] * ds, ds, d + off[r], off[r] - base, off[r + 1] - off[r]);
    }
    exponentials(n);
  }

  // rel = (1 - exp(-tau)) / tau (exprel_neg) after compute: the source factor of "source"
  // emission. float32 as a branch-free select over the array (the division vectorises).
  void source_factors(int64_t n) {
    rel.resize(n);
    scalar_t* __restrict__ out = rel.data();
    const scalar_t* __restrict__ a = alpha.data();
    const scalar_t* __restrict__ x = tau.data();
    if constexpr (std::is_same_v<scalar_t, float>) {
      for (int64_t j = 0; j < n; ++j) {
        const float quotient = a[j] / x[j], series = 1.0f - 0.5f * x[j];  // (0 / 0 where unused)
        out[j] = x[j] < 1e-8f ? series : quotient;
      }
    } else {
      for (int64_t j = 0; j < n; ++j) out[j] = exprel_neg(x[j], a[j]);
    }
  }

 private:
  void resize(int64_t n) {
    tau.resize(n);
    before.resize(n);
    T.resize(n);
    alpha.resize(n);
  }

  // One ray's n intervals into entries at .. at + n - 1: tau and the exclusive scan `before`
  // (in double, rounded once); returns the total.
  double scan(const scalar_t* s, int64_t ds, const scalar_t* d, int64_t at, int64_t n) {
    double running = 0.0;
    for (int64_t j = 0; j < n; ++j) {
      tau[at + j] = s[j * ds] * d[j];
      before[at + j] = static_cast<scalar_t>(running);
      running += static_cast<double>(tau[at + j]);
    }
    return running;
  }

  void exponentials(int64_t n) {
    scalar_t* __restrict__ t = T.data();
    scalar_t* __restrict__ a = alpha.data();
    const scalar_t* __restrict__ b = before.data();
    const scalar_t* __restrict__ x = tau.data();
    if constexpr (std::is_same_v<scalar_t, float>) {
      exp_neg_floats(b, t, n);
      one_minus_exp_neg_floats(x, a, n);
    } else {
      for (int64_t j = 0; j < n; ++j) t[j] = std::exp(-b[j]);
      for (int64_t j = 0; j < n; ++j) a[j] = -std::expm1(-x[j]);
    }
  }
};

// What the forward reads per interval besides the RayTerms (copied into the worker, so
// that the loop keeps them in registers). padded: one more value may be read past each
// interval's last channel (the fused march's interleaved values: the next interval's, or
// padding after the last).
template <typename scalar_t>
struct ForwardInputs {
  const scalar_t* length;
  const scalar_t* midpoint;
  const scalar_t* emission;
  int64_t emission_stride0, emission_stride1, channels;
  bool color;
  bool padded = false;
};

#if defined(__GNUC__) || defined(__clang__)
// ray_forward for float32 and 3 channels side by side (emission stride 1, padded): the three
// channel sums and the depth sum as the 4 lanes of one double vector, each lane the scalar
// loop's arithmetic (the product in double, then the sum, in interval order): the same bits.
// The channels and the midpoint go in one 4-float load (the padding value replaced by the
// midpoint), widened at once. Also compiled for AVX2 (clones.h): 4 double lanes in one register.
TORCHVOL_AVX2_CLONES double ray_forward_rgb(const float* __restrict__ T, const float* __restrict__ alpha,
                                            const float* __restrict__ rel, const float* __restrict__ d,
                                            const float* __restrict__ mid, const float* __restrict__ e, int64_t es0,
                                            int64_t n, bool color, double* acc) {
  typedef float F4 __attribute__((vector_size(16)));
  typedef double D4 __attribute__((vector_size(32)));
  D4 sums = {0.0, 0.0, 0.0, 0.0};
  for (int64_t k = 0; k < n; ++k) {
    const double Tk = T[k], w = Tk * static_cast<double>(alpha[k]);
    const double f = color ? w : Tk * static_cast<double>(d[k]) * static_cast<double>(rel[k]);
    F4 v;
    std::memcpy(&v, e + k * es0, sizeof v);  // e0, e1, e2 and the padding value
    v[3] = mid[k];
    const D4 wide = __builtin_convertvector(v, D4), weight = {f, f, f, w};
    sums = sums + wide * weight;
  }
  acc[0] = sums[0];
  acc[1] = sums[1];
  acc[2] = sums[2];
  return sums[3];
}
#endif

// One ray's emitted radiance (into acc[0 .. C)) and depth sum (returned), sums in double.
// NC is the channel count when known at compile time (its sums then stay in registers),
// -1 for any.
template <typename scalar_t, int NC>
inline double ray_forward(const RayTerms<scalar_t>& terms, const ForwardInputs<scalar_t> in, int64_t first,
                          int64_t last, double* acc) {
  const int64_t C = NC >= 0 ? NC : in.channels;
  constexpr int kLocal = NC > 0 ? NC : 1;
  double local[kLocal] = {};
  double* sums = NC >= 0 ? local : acc;
  if (NC < 0) std::fill(acc, acc + C, 0.0);
  double depth_sum = 0.0;
  const scalar_t* __restrict__ d = in.length;
  const scalar_t* __restrict__ mid = in.midpoint;
  const scalar_t* __restrict__ e = in.emission;
  const int64_t es0 = in.emission_stride0, es1 = in.emission_stride1;
  for (int64_t k = first; k < last; ++k) {
    const int64_t j = k - terms.base;
    const double dk = d[k];
    const double T = terms.T[j], alpha = terms.alpha[j], w = T * alpha;
    if (NC != 0) {
      const double f = in.color ? w : T * dk * static_cast<double>(terms.rel[j]);
      const scalar_t* ek = e + k * es0;
      for (int64_t c = 0; c < C; ++c) sums[c] += f * static_cast<double>(ek[c * es1]);
    }
    depth_sum += w * static_cast<double>(mid[k]);
  }
  if (NC > 0) std::copy(local, local + NC, acc);
  return depth_sum;
}

// Stack accumulators for up to this many channels (a heap vector beyond).
constexpr int64_t kStackChannels = 16;

// One ray's emitted radiance (into acc[0 .. C), C = args.channels) and depth sum (into
// *depth) from its terms (intervals first .. last - 1 in `args`, at entries first - terms.base
// ... of `terms`, filled by compute or compute_rays, with source_factors where "source"
// emission needs them).
template <typename scalar_t>
inline void ray_outputs(const RayTerms<scalar_t>& terms, const ForwardInputs<scalar_t>& args, int64_t first,
                        int64_t last, double* acc, double* depth) {
#if defined(__GNUC__) || defined(__clang__)
  if constexpr (std::is_same_v<scalar_t, float>) {
    if (args.channels == 3 && args.padded && args.emission_stride1 == 1) {
      const int64_t j = first - terms.base;
      *depth = ray_forward_rgb(terms.T.data() + j, terms.alpha.data() + j,
                               (args.color ? terms.alpha.data() : terms.rel.data()) + j, args.length + first,
                               args.midpoint + first, args.emission + first * args.emission_stride0,
                               args.emission_stride0, last - first, args.color, acc);
      return;
    }
  }
#endif
  switch (args.channels) {  // the usual channel counts with their sums in registers
    case 0: *depth = ray_forward<scalar_t, 0>(terms, args, first, last, acc); break;
    case 1: *depth = ray_forward<scalar_t, 1>(terms, args, first, last, acc); break;
    case 3: *depth = ray_forward<scalar_t, 3>(terms, args, first, last, acc); break;
    case 4: *depth = ray_forward<scalar_t, 4>(terms, args, first, last, acc); break;
    default: *depth = ray_forward<scalar_t, -1>(terms, args, first, last, acc);
  }
}

// One ray's compositing (composite_rays' forward, per ray): density s (stride ds), lengths,
// midpoints and emission of its intervals first .. last - 1 in `args` -> its emitted radiance
// into acc[0 .. C) (C = args.channels), its depth sum into *depth; returns its optical depth.
template <typename scalar_t>
inline double composite_ray(RayTerms<scalar_t>& terms, const scalar_t* s, int64_t ds,
                            const ForwardInputs<scalar_t>& args, int64_t first, int64_t last, double* acc,
                            double* depth) {
  const double optical = terms.compute(s, ds, args.length + first, last - first, first);
  if (args.channels > 0 && !args.color) terms.source_factors(last - first);
  ray_outputs(terms, args, first, last, acc, depth);
  return optical;
}

}  // namespace
}  // namespace torchvol
