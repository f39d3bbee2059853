// The trilinear lookup of trilinear.cpp (cell-centred grid, border clamp) in parts: the
// volume's layout, the corners and weights of a block of points, and each point's blend,
// shared with the fused march (march.cpp): the same arithmetic, so the same bits. In an
// anonymous namespace, as they were in trilinear.cpp: each translation unit gets its own
// copy (the AVX2 clones of clones.h need internal linkage).
#pragma once

#include <ATen/ATen.h>

#include <algorithm>
#include <cstdint>
#include <cstring>
#include <limits>
#include <type_traits>
#include <vector>

#include "clones.h"

namespace torchvol {
namespace {

// Element strides of a (D, H, W, C) volume: its own where it is a dense, non-overlapping
// permutation (a channels-first grid seen channels-last: no copy), else those of a
// contiguous copy. The gradient volume has the same layout (zeros_like preserves it).
struct Strides {
  int64_t d, h, w, c;
};

[[maybe_unused]] at::Tensor usable_layout(const at::Tensor& volume) {
  return volume.is_non_overlapping_and_dense() ? volume : volume.contiguous();
}

[[maybe_unused]] Strides strides_of(const at::Tensor& v) { return {v.stride(0), v.stride(1), v.stride(2), v.stride(3)}; }

// Four values as one vector (GCC/Clang vector extension: SSE on x86-64, NEON on arm64);
// lane by lane the same arithmetic as the scalar loops. Other compilers take those.
#if defined(__GNUC__) || defined(__clang__)
constexpr bool kHaveLanes4 = true;
template <typename scalar_t>
struct Lanes4 {
  typedef scalar_t vec __attribute__((vector_size(4 * sizeof(scalar_t))));
  vec v;
  static Lanes4 zero() { return {vec{0, 0, 0, 0}}; }
  static Lanes4 load(const scalar_t* p) {
    Lanes4 r;
    std::memcpy(&r.v, p, sizeof(vec));
    return r;
  }
  void store(scalar_t* p) const { std::memcpy(p, &v, sizeof(vec)); }
  Lanes4 operator*(scalar_t s) const { return {v * s}; }
  Lanes4 operator+(const Lanes4& o) const { return {v + o.v}; }
};
#else
constexpr bool kHaveLanes4 = false;
template <typename scalar_t>
struct Lanes4 {  // never used (kHaveLanes4 is false): keeps the code compiling
  static Lanes4 zero() { return {}; }
  static Lanes4 load(const scalar_t*) { return {}; }
  void store(scalar_t*) const {}
  Lanes4 operator*(scalar_t) const { return {}; }
  Lanes4 operator+(const Lanes4&) const { return {}; }
};
#endif

constexpr int kBlock = 64;

// The 4-channel blend of CornerBlock::blend: pair[k] (k = 0 .. 3) is the offset of the x = 0
// corner of (z, y) pair k from q, x that of its x = 1 corner from it, wzy[k] the pair's
// weight; out = ((sum over k of the x = 0 terms) + (sum over k of the x = 1 terms)), each sum
// in k order. Both corners of a pair go in one 8-lane vector (two 4-channel halves joined in
// registers: __builtin_shufflevector, not through memory, which stalls store forwarding).
#if defined(__GNUC__) || defined(__clang__)
template <typename scalar_t>
inline void blend_lanes4(const scalar_t* q, const int64_t pair[4], int64_t x, scalar_t wx0, scalar_t tx,
                         const scalar_t wzy[4], scalar_t* out) {
  using Half = typename Lanes4<scalar_t>::vec;
  typedef scalar_t Both __attribute__((vector_size(8 * sizeof(scalar_t))));
  const Half lo_w = {wx0, wx0, wx0, wx0}, hi_w = {tx, tx, tx, tx};
  const Both wx = __builtin_shufflevector(lo_w, hi_w, 0, 1, 2, 3, 4, 5, 6, 7);
  const auto corners = [&](int k) {  // the pair's x = 0 and x = 1 corners, 4 channels each
    Both v;
    if (x == 4) {  // side by side in memory (channels-last, 4 channels): one load
      std::memcpy(&v, q + pair[k], sizeof(Both));
      return v;
    }
    Half a, b;  // the border (x = 0: the same corner twice) or another layout
    std::memcpy(&a, q + pair[k], sizeof(Half));
    std::memcpy(&b, q + pair[k] + x, sizeof(Half));
    return Both(__builtin_shufflevector(a, b, 0, 1, 2, 3, 4, 5, 6, 7));
  };
  Both acc = corners(0) * (wx * wzy[0]);  // lanes: w_0 v_0 | w_1 v_1
  for (int k = 1; k < 4; ++k) acc = acc + corners(k) * (wx * wzy[k]);
  const Half sum = __builtin_shufflevector(acc, acc, 0, 1, 2, 3) + __builtin_shufflevector(acc, acc, 4, 5, 6, 7);
  std::memcpy(out, &sum, sizeof(Half));
}
#else
template <typename scalar_t>  // never called (kHaveLanes4 is false): keeps the code compiling
inline void blend_lanes4(const scalar_t*, const int64_t*, int64_t, scalar_t, scalar_t, const scalar_t*, scalar_t*) {}
#endif

// The corners of a block of up to kBlock points. Per axis the continuous index
// i = (p - origin) * scale is clamped to [0, n - 1] (NaN to 0); the lower corner is
// floor(i), the upper one the next (the same at n - 1), with weight t = i - floor(i).
// d(index)/d(point) is the scale inside (0, n - 1) and 0 where clamped. Corner
// k = 4a + 2b + c (z, y, x bits) sits at base + a dz + b dy + c dx.
template <typename scalar_t, typename index_t>
struct CornerBlock {
  index_t base[kBlock], dx[kBlock], dy[kBlock], dz[kBlock], z0[kBlock];
  scalar_t tx[kBlock], ty[kBlock], tz[kBlock];
  scalar_t gx[kBlock], gy[kBlock], gz[kBlock];  // d index / d point (with_slopes only)

  // The top index and element strides of the volume's axes.
  struct Limits {
    scalar_t topx, topy, topz;
    index_t sw, sh, sd, lastx, lasty, lastz;
    Limits(int64_t D, int64_t H, int64_t W, const Strides& st)
        : topx(static_cast<scalar_t>(W - 1)), topy(static_cast<scalar_t>(H - 1)), topz(static_cast<scalar_t>(D - 1)),
          sw(static_cast<index_t>(st.w)), sh(static_cast<index_t>(st.h)), sd(static_cast<index_t>(st.d)),
          lastx(static_cast<index_t>(W - 1)), lasty(static_cast<index_t>(H - 1)), lastz(static_cast<index_t>(D - 1)) {}
  };

  // Point j's corners and weights from its continuous index (rx, ry, rz).
  inline void corner(int j, scalar_t rx, scalar_t ry, scalar_t rz, const Limits& lim) {
    scalar_t fx = rx > 0 ? rx : 0, fy = ry > 0 ? ry : 0, fz = rz > 0 ? rz : 0;  // also NaN
    fx = fx < lim.topx ? fx : lim.topx;
    fy = fy < lim.topy ? fy : lim.topy;
    fz = fz < lim.topz ? fz : lim.topz;
    const index_t x0 = static_cast<index_t>(fx), y0 = static_cast<index_t>(fy), z = static_cast<index_t>(fz);
    tx[j] = fx - static_cast<scalar_t>(x0);
    ty[j] = fy - static_cast<scalar_t>(y0);
    tz[j] = fz - static_cast<scalar_t>(z);
    z0[j] = z;
    base[j] = z * lim.sd + y0 * lim.sh + x0 * lim.sw;
    dx[j] = x0 < lim.lastx ? lim.sw : 0;
    dy[j] = y0 < lim.lasty ? lim.sh : 0;
    dz[j] = z < lim.lastz ? lim.sd : 0;
  }

  // (Also compiled for AVX2 and AVX-512, clones.h: 8 or 16 lanes where the CPU has them.)
  TORCHVOL_AVX512_CLONES void fill(const scalar_t* points, int n, const scalar_t* origin, const scalar_t* scale,
                                 int64_t D, int64_t H, int64_t W, const Strides& st, bool with_slopes) {
    const Limits lim(D, H, W, st);
    for (int j = 0; j < n; ++j) {  // branch-free: vectorised
      corner(j, (points[3 * j] - origin[0]) * scale[0], (points[3 * j + 1] - origin[1]) * scale[1],
             (points[3 * j + 2] - origin[2]) * scale[2], lim);
    }
    const scalar_t topx = lim.topx, topy = lim.topy, topz = lim.topz;
    if (with_slopes) {
      for (int j = 0; j < n; ++j) {
        const scalar_t rx = (points[3 * j] - origin[0]) * scale[0], ry = (points[3 * j + 1] - origin[1]) * scale[1],
                       rz = (points[3 * j + 2] - origin[2]) * scale[2];
        gx[j] = (rx > 0 && rx < topx) ? scale[0] : 0;
        gy[j] = (ry > 0 && ry < topy) ? scale[1] : 0;
        gz[j] = (rz > 0 && rz < topz) ? scale[2] : 0;
      }
    }
  }

  // fill for points given as coordinate arrays x, y, z (n each; without slopes): the same
  // arithmetic, the same corners; the loads of a loop over arrays need no shuffles.
  TORCHVOL_AVX512_CLONES void fill_soa(const scalar_t* x, const scalar_t* y, const scalar_t* z, int n,
                                     const scalar_t* origin, const scalar_t* scale, int64_t D, int64_t H, int64_t W,
                                     const Strides& st) {
    const Limits lim(D, H, W, st);
    for (int j = 0; j < n; ++j) {  // branch-free: vectorised
      corner(j, (x[j] - origin[0]) * scale[0], (y[j] - origin[1]) * scale[1], (z[j] - origin[2]) * scale[2], lim);
    }
  }

  // The 8 weights of point j (the product order fixes the rounding: forward and
  // backward use the same).
  void weights(int j, scalar_t w[8]) const {
    scalar_t wzy[4];
    const scalar_t wx0 = pair_weights(j, wzy);
    for (int k = 0; k < 4; ++k) {
      w[2 * k] = wzy[k] * wx0;
      w[2 * k + 1] = wzy[k] * tx[j];
    }
  }

  // The weights of the (z, y) pairs of point j's corners, in corner order (pair k holds corners
  // 2k, x = 0, and 2k + 1, x = 1), into wzy; returns the x = 0 weight 1 - tx (x = 1: tx).
  scalar_t pair_weights(int j, scalar_t wzy[4]) const {
    const scalar_t wz0 = 1 - tz[j], wy0 = 1 - ty[j];
    wzy[0] = wz0 * wy0;
    wzy[1] = wz0 * ty[j];
    wzy[2] = tz[j] * wy0;
    wzy[3] = tz[j] * ty[j];
    return 1 - tx[j];
  }

  void offsets(int j, int64_t off[8]) const {
    const int64_t x = dx[j], y = dy[j], z = dz[j];
    off[0] = 0;
    off[1] = x;
    off[2] = y;
    off[3] = y + x;
    off[4] = z;
    off[5] = z + x;
    off[6] = z + y;
    off[7] = z + y + x;
  }

  // Adds point j's values g_j (nc channels) times its weights to the corners of the gradient
  // volume gv whose z lies in [z_lo, z_hi) (the slab of a task: trilinear_backward's and
  // skipped_splat's parallel scheme), in corner order.
  void scatter(int j, const scalar_t* g_j, scalar_t* gv, const Strides& st, int64_t nc, bool lanes, int64_t z_lo,
               int64_t z_hi) const {
    // Corners at z0 (k < 4) and z0 + 1 (k >= 4; z0 itself at the last layer).
    const int64_t za = z0[j], zb = dz[j] != 0 ? za + 1 : za;
    const bool lower = za >= z_lo && za < z_hi, upper = zb >= z_lo && zb < z_hi;
    if (!lower && !upper) return;
    scalar_t w[8];
    int64_t off[8];
    weights(j, w);
    offsets(j, off);
    scalar_t* q = gv + base[j];
    const int k_lo = lower ? 0 : 4, k_hi = upper ? 8 : 4;
    if (lanes) {
      const auto gj = Lanes4<scalar_t>::load(g_j);
      for (int k = k_lo; k < k_hi; ++k) (Lanes4<scalar_t>::load(q + off[k]) + gj * w[k]).store(q + off[k]);
      return;
    }
    for (int k = k_lo; k < k_hi; ++k)
      for (int64_t c = 0; c < nc; ++c) q[off[k] + c * st.c] += w[k] * g_j[c];
  }

  // The nc channels of point j's trilinear value into out. The sum runs over the corners in
  // two halves, x = 0 (even k) and x = 1 (odd k), each in corner order, then adds them:
  //   (((w0 v0 + w2 v2) + w4 v4) + w6 v6) + (((w1 v1 + w3 v3) + w5 v5) + w7 v7),
  // the order in which `lanes` (NC = 4 channels side by side, st.c = 1) sums: both x corners of
  // a (z, y) pair in one 8-lane multiply-add, 4 of them per point, then the halves folded.
  void blend(int j, const scalar_t* volume, const Strides& st, int64_t nc, bool lanes, scalar_t* out) const {
    const scalar_t* q = volume + base[j];
    scalar_t wzy[4];
    const scalar_t wx0 = pair_weights(j, wzy);
    const int64_t x = dx[j], y = dy[j], z = dz[j];
    const int64_t pair[4] = {0, y, z, z + y};  // offsets of the x = 0 corners; x = 1 adds x
    if (lanes) {
      blend_lanes4(q, pair, x, wx0, tx[j], wzy, out);
      return;
    }
    for (int64_t c = 0; c < nc; ++c) {
      const scalar_t* qc = q + c * st.c;
      scalar_t lo = qc[pair[0]] * (wx0 * wzy[0]), hi = qc[pair[0] + x] * (tx[j] * wzy[0]);
      for (int k = 1; k < 4; ++k) {
        lo = lo + qc[pair[k]] * (wx0 * wzy[k]);
        hi = hi + qc[pair[k] + x] * (tx[j] * wzy[k]);
      }
      out[c] = lo + hi;
    }
  }

  // blend for points 0 .. n - 1, point j's channels to out + j * out_stride (also compiled for
  // AVX2, clones.h: the 8-lane multiply-adds in one instruction each where the CPU has them).
  TORCHVOL_AVX2_CLONES void blend_all(int n, const scalar_t* volume, const Strides& st, int64_t nc, bool lanes,
                                      scalar_t* out, int64_t out_stride) const {
    // The corners of the point kAhead on are asked for while this one blends: a march's
    // lookups go across the volume's rows and planes, where the hardware prefetchers do not follow.
    if (lanes) {  // (the choice out of the loop)
      for (int j = 0; j < n; ++j) {
        if (j + kAhead < n) prefetch(j + kAhead, volume, false);
        blend(j, volume, st, 4, true, out + j * out_stride);
      }
      return;
    }
    for (int j = 0; j < n; ++j) {
      if (j + kAhead < n) prefetch(j + kAhead, volume, false);
      blend(j, volume, st, nc, false, out + j * out_stride);
    }
  }

  static constexpr int kAhead = 8;

  // Asks for the cache lines of point j's corners (its first channel's), to read or to write.
  void prefetch(int j, const scalar_t* volume, bool write) const {
    const scalar_t* q = volume + base[j];
    const int64_t y = dy[j], z = dz[j];
    if (write) {
      __builtin_prefetch(q, 1);
      __builtin_prefetch(q + y, 1);
      __builtin_prefetch(q + z, 1);
      __builtin_prefetch(q + z + y, 1);
    } else {
      __builtin_prefetch(q);
      __builtin_prefetch(q + y);
      __builtin_prefetch(q + z);
      __builtin_prefetch(q + z + y);
    }
  }
};

// Cuts 0 = c_0 <= c_1 <= ... <= c_n = D of the z layers into n slabs of about equal weight,
// from a histogram (D,) of the work per layer that sums to total: slab i is [c_i, c_{i+1}).
inline std::vector<int64_t> slab_cuts(const std::vector<int64_t>& histogram, int64_t n_slabs, int64_t total) {
  const int64_t D = static_cast<int64_t>(histogram.size());
  std::vector<int64_t> cuts(n_slabs + 1, 0);
  cuts[n_slabs] = D;
  int64_t running = 0, slab = 1;
  for (int64_t z = 0; z < D && slab < n_slabs; ++z) {
    running += histogram[z];
    while (slab < n_slabs && running * n_slabs >= slab * total) cuts[slab++] = z + 1;
  }
  for (; slab < n_slabs; ++slab) cuts[slab] = D;
  return cuts;
}

// Calls f(index type, channel count) with int32 indices where every element index of
// the volume fits, and C as a compile-time constant for 1, 3 and 4 channels (0: C at
// run time), so that the per-channel loops unroll.
template <typename F>
void dispatch_layout(const at::Tensor& v, int64_t C, const F& f) {
  const auto with_index = [&](auto index) {
    switch (C) {
      case 1: f(index, std::integral_constant<int, 1>{}); break;
      case 3: f(index, std::integral_constant<int, 3>{}); break;
      case 4: f(index, std::integral_constant<int, 4>{}); break;
      default: f(index, std::integral_constant<int, 0>{});
    }
  };
  if (v.numel() <= std::numeric_limits<int32_t>::max()) {
    with_index(int32_t{});
  } else {
    with_index(int64_t{});
  }
}

}  // namespace
}  // namespace torchvol
