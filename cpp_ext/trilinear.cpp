// Trilinear lookup of a channels-last grid at many points, and its backward.
//
// volume (D, H, W, C) holds values at integer positions i = 0 .. n - 1 per axis;
// a point p has continuous index i = (p - origin) * scale per axis (x -> W,
// y -> H, z -> D), clamped to [0, n - 1] (border padding), and takes the
// trilinear blend of its 8 neighbours. torch.nn.functional.grid_sample with
// padding_mode="border" is the same map (torchvol/ops.py, trilinear_torch).
// The volume is read with its strides where it is a dense permutation (a channels-first
// grid seen channels-last), so no copy is needed. The forward and the points' gradient
// are parallel over points; the volume gradient over slabs of z (each task scatters
// the corners in its slab), deterministic whatever the thread count.
//
// Points are taken in blocks: first every point's corners and weights (branch-free
// arithmetic the compiler vectorises, with int32 indices where the volume allows), then
// the gathers or scatters, which no longer wait on that arithmetic point by point.
#include <ATen/ATen.h>
#include <ATen/Dispatch.h>
#include <ATen/Parallel.h>
#include <torch/library.h>

#include <algorithm>
#include <cstring>
#include <limits>
#include <tuple>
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

at::Tensor usable_layout(const at::Tensor& volume) {
  return volume.is_non_overlapping_and_dense() ? volume : volume.contiguous();
}

Strides strides_of(const at::Tensor& v) { return {v.stride(0), v.stride(1), v.stride(2), v.stride(3)}; }

constexpr int kBlock = 64;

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

  // (Also compiled for AVX2, clones.h: 8 lanes where the CPU has them.)
  TORCHVOL_AVX2_CLONES void fill(const scalar_t* points, int n, const scalar_t* origin, const scalar_t* scale,
                                 int64_t D, int64_t H, int64_t W, const Strides& st, bool with_slopes) {
    const scalar_t topx = static_cast<scalar_t>(W - 1), topy = static_cast<scalar_t>(H - 1),
                   topz = static_cast<scalar_t>(D - 1);
    const index_t sw = static_cast<index_t>(st.w), sh = static_cast<index_t>(st.h), sd = static_cast<index_t>(st.d);
    const index_t lastx = static_cast<index_t>(W - 1), lasty = static_cast<index_t>(H - 1),
                  lastz = static_cast<index_t>(D - 1);
    for (int j = 0; j < n; ++j) {  // branch-free: vectorised
      const scalar_t rx = (points[3 * j] - origin[0]) * scale[0], ry = (points[3 * j + 1] - origin[1]) * scale[1],
                     rz = (points[3 * j + 2] - origin[2]) * scale[2];
      scalar_t fx = rx > 0 ? rx : 0, fy = ry > 0 ? ry : 0, fz = rz > 0 ? rz : 0;  // also NaN
      fx = fx < topx ? fx : topx;
      fy = fy < topy ? fy : topy;
      fz = fz < topz ? fz : topz;
      const index_t x0 = static_cast<index_t>(fx), y0 = static_cast<index_t>(fy), z = static_cast<index_t>(fz);
      tx[j] = fx - static_cast<scalar_t>(x0);
      ty[j] = fy - static_cast<scalar_t>(y0);
      tz[j] = fz - static_cast<scalar_t>(z);
      z0[j] = z;
      base[j] = z * sd + y0 * sh + x0 * sw;
      dx[j] = x0 < lastx ? sw : 0;
      dy[j] = y0 < lasty ? sh : 0;
      dz[j] = z < lastz ? sd : 0;
    }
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

  // The 8 weights of point j (the product order fixes the rounding: forward and
  // backward use the same).
  void weights(int j, scalar_t w[8]) const {
    const scalar_t wz0 = 1 - tz[j], wy0 = 1 - ty[j], wx0 = 1 - tx[j];
    const scalar_t w00 = wz0 * wy0, w01 = wz0 * ty[j], w10 = tz[j] * wy0, w11 = tz[j] * ty[j];
    w[0] = w00 * wx0;
    w[1] = w00 * tx[j];
    w[2] = w01 * wx0;
    w[3] = w01 * tx[j];
    w[4] = w10 * wx0;
    w[5] = w10 * tx[j];
    w[6] = w11 * wx0;
    w[7] = w11 * tx[j];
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
};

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

void check_inputs(const at::Tensor& volume, const at::Tensor& points, const at::Tensor& origin,
                  const at::Tensor& scale) {
  TORCH_CHECK(volume.dim() == 4, "trilinear: volume must have shape (D, H, W, C), got ", volume.sizes());
  TORCH_CHECK(volume.size(0) > 0 && volume.size(1) > 0 && volume.size(2) > 0,
              "trilinear: volume must not be empty, got ", volume.sizes());
  TORCH_CHECK(points.dim() == 2 && points.size(1) == 3, "trilinear: points must have shape (P, 3), got ",
              points.sizes());
  TORCH_CHECK(origin.numel() == 3 && scale.numel() == 3, "trilinear: origin and scale must have 3 entries");
  for (const auto* t : {&points, &origin, &scale}) {
    TORCH_CHECK(t->scalar_type() == volume.scalar_type(), "trilinear: all inputs must have dtype ",
                volume.scalar_type(), ", got ", t->scalar_type());
  }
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

at::Tensor trilinear_cpu(const at::Tensor& volume, const at::Tensor& points, const at::Tensor& origin,
                         const at::Tensor& scale) {
  check_inputs(volume, points, origin, scale);
  const auto v = usable_layout(volume), p = points.contiguous(), o = origin.contiguous(), s = scale.contiguous();
  const int64_t D = v.size(0), H = v.size(1), W = v.size(2), C = v.size(3), P = p.size(0);
  const Strides st = strides_of(v);
  auto out = at::empty({P, C}, v.options());
  AT_DISPATCH_FLOATING_TYPES(v.scalar_type(), "trilinear", [&] {
    const scalar_t* vp = v.const_data_ptr<scalar_t>();
    const scalar_t* pp = p.const_data_ptr<scalar_t>();
    const scalar_t* op = o.const_data_ptr<scalar_t>();
    const scalar_t* sp = s.const_data_ptr<scalar_t>();
    scalar_t* outp = out.mutable_data_ptr<scalar_t>();
    dispatch_layout(v, C, [&](auto index, auto channels) {
      using index_t = decltype(index);
      constexpr int NC = decltype(channels)::value;
      const int64_t nc = NC > 0 ? NC : C;
      const bool lanes = NC == 4 && kHaveLanes4 && st.c == 1;  // a corner's channels side by side
      at::parallel_for(0, P, 2048, [&](int64_t begin, int64_t end) {
        CornerBlock<scalar_t, index_t> b;
        for (int64_t i0 = begin; i0 < end; i0 += kBlock) {
          const int n = static_cast<int>(std::min<int64_t>(kBlock, end - i0));
          b.fill(pp + 3 * i0, n, op, sp, D, H, W, st, false);
          for (int j = 0; j < n; ++j) {
            scalar_t w[8];
            int64_t off[8];
            b.weights(j, w);
            b.offsets(j, off);
            const scalar_t* q = vp + b.base[j];
            scalar_t* out_j = outp + (i0 + j) * nc;
            if (lanes) {  // one 4-lane multiply-add per corner
              Lanes4<scalar_t> acc = Lanes4<scalar_t>::zero();
              for (int k = 0; k < 8; ++k) acc = acc + Lanes4<scalar_t>::load(q + off[k]) * w[k];
              acc.store(out_j);
              continue;
            }
            for (int64_t c = 0; c < nc; ++c) {
              const scalar_t* qc = q + c * st.c;
              scalar_t acc = 0;
              for (int k = 0; k < 8; ++k) acc += w[k] * qc[off[k]];
              out_j[c] = acc;
            }
          }
        }
      });
    });
  });
  return out;
}

std::tuple<at::Tensor, at::Tensor> trilinear_backward_cpu(const at::Tensor& grad, const at::Tensor& volume,
                                                          const at::Tensor& points, const at::Tensor& origin,
                                                          const at::Tensor& scale, bool volume_grad,
                                                          bool points_grad) {
  check_inputs(volume, points, origin, scale);
  const auto g = grad.contiguous(), v = usable_layout(volume), p = points.contiguous(), o = origin.contiguous(),
             s = scale.contiguous();
  const int64_t D = v.size(0), H = v.size(1), W = v.size(2), C = v.size(3), P = p.size(0);
  const Strides st = strides_of(v);
  TORCH_CHECK(g.dim() == 2 && g.size(0) == P && g.size(1) == C, "trilinear_backward: grad must have shape (", P,
              ", ", C, "), got ", g.sizes());
  // Gradients not asked for come back empty (numel 0).
  auto grad_volume = volume_grad ? at::zeros_like(v) : at::empty({0}, v.options());
  auto grad_points = points_grad ? at::empty_like(p) : at::empty({0}, p.options());
  AT_DISPATCH_FLOATING_TYPES(v.scalar_type(), "trilinear_backward", [&] {
    const scalar_t* gp = g.const_data_ptr<scalar_t>();
    const scalar_t* vp = v.const_data_ptr<scalar_t>();
    const scalar_t* pp = p.const_data_ptr<scalar_t>();
    const scalar_t* op = o.const_data_ptr<scalar_t>();
    const scalar_t* sp = s.const_data_ptr<scalar_t>();
    dispatch_layout(v, C, [&](auto index, auto channels) {
      using index_t = decltype(index);
      constexpr int NC = decltype(channels)::value;
      const int64_t nc = NC > 0 ? NC : C;
      const bool lanes = NC == 4 && kHaveLanes4 && st.c == 1;
      if (volume_grad) {
        // The volume is cut into slabs along z, one task each; every task reads all points
        // and scatters only the corners in its slab: no per-thread copies of the volume
        // to zero and sum, and each cell's sum runs over the points in order, so the
        // result does not depend on the thread count. The cuts balance the points' z
        // (from a sample of them).
        scalar_t* gv = grad_volume.mutable_data_ptr<scalar_t>();
        const int64_t n_slabs =
            std::max<int64_t>(1, std::min<int64_t>({at::get_num_threads(), D, (P + 4095) / 4096}));
        std::vector<int64_t> cuts(n_slabs + 1, 0);
        cuts[n_slabs] = D;
        if (n_slabs > 1) {
          std::vector<int64_t> histogram(D, 0);
          const int64_t stride = std::max<int64_t>(1, P / 65536);
          int64_t sampled = 0;
          for (int64_t i = 0; i < P; i += stride, ++sampled) {
            const scalar_t z = (pp[3 * i + 2] - op[2]) * sp[2];  // the lower corner's z, as in fill
            ++histogram[static_cast<int64_t>(z > 0 ? std::min<scalar_t>(z, static_cast<scalar_t>(D - 1)) : 0)];
          }
          int64_t running = 0, slab = 1;
          for (int64_t z = 0; z < D && slab < n_slabs; ++z) {
            running += histogram[z];
            while (slab < n_slabs && running * n_slabs >= slab * sampled) cuts[slab++] = z + 1;
          }
          for (; slab < n_slabs; ++slab) cuts[slab] = D;
        }
        at::parallel_for(0, n_slabs, 1, [&](int64_t begin, int64_t end) {
          CornerBlock<scalar_t, index_t> b;
          for (int64_t slab = begin; slab < end; ++slab) {
            const int64_t z_lo = cuts[slab], z_hi = cuts[slab + 1];
            if (z_lo >= z_hi) continue;
            for (int64_t i0 = 0; i0 < P; i0 += kBlock) {
              const int n = static_cast<int>(std::min<int64_t>(kBlock, P - i0));
              b.fill(pp + 3 * i0, n, op, sp, D, H, W, st, false);
              for (int j = 0; j < n; ++j) {
                // Corners at z0 (k < 4) and z0 + 1 (k >= 4; z0 itself at the last layer).
                const int64_t za = b.z0[j], zb = b.dz[j] != 0 ? za + 1 : za;
                const bool lower = za >= z_lo && za < z_hi, upper = zb >= z_lo && zb < z_hi;
                if (!lower && !upper) continue;
                scalar_t w[8];
                int64_t off[8];
                b.weights(j, w);
                b.offsets(j, off);
                scalar_t* q = gv + b.base[j];
                const scalar_t* g_j = gp + (i0 + j) * nc;
                const int k_lo = lower ? 0 : 4, k_hi = upper ? 8 : 4;
                if (lanes) {
                  const auto gj = Lanes4<scalar_t>::load(g_j);
                  for (int k = k_lo; k < k_hi; ++k) (Lanes4<scalar_t>::load(q + off[k]) + gj * w[k]).store(q + off[k]);
                  continue;
                }
                for (int k = k_lo; k < k_hi; ++k)
                  for (int64_t c = 0; c < nc; ++c) q[off[k] + c * st.c] += w[k] * g_j[c];
              }
            }
          }
        });
      }
      if (points_grad) {
        scalar_t* gpt = grad_points.mutable_data_ptr<scalar_t>();
        at::parallel_for(0, P, 2048, [&](int64_t begin, int64_t end) {
          CornerBlock<scalar_t, index_t> b;
          for (int64_t i0 = begin; i0 < end; i0 += kBlock) {
            const int n = static_cast<int>(std::min<int64_t>(kBlock, end - i0));
            b.fill(pp + 3 * i0, n, op, sp, D, H, W, st, true);
            for (int j = 0; j < n; ++j) {
              int64_t off[8];
              b.offsets(j, off);
              const scalar_t* q = vp + b.base[j];
              const scalar_t* g_j = gp + (i0 + j) * nc;
              // d value / d t per axis: differences of the corner values along that axis,
              // blended over the other two; times d t / d p (0 where clamped).
              const scalar_t tx = b.tx[j], ty = b.ty[j], tz = b.tz[j];
              scalar_t dx = 0, dy = 0, dz = 0;
              for (int64_t c = 0; c < nc; ++c) {
                const scalar_t* qc = q + c * st.c;
                const scalar_t v000 = qc[off[0]], v001 = qc[off[1]], v010 = qc[off[2]], v011 = qc[off[3]];
                const scalar_t v100 = qc[off[4]], v101 = qc[off[5]], v110 = qc[off[6]], v111 = qc[off[7]];
                const scalar_t gx = ((1 - tz) * ((1 - ty) * (v001 - v000) + ty * (v011 - v010)) +
                                     tz * ((1 - ty) * (v101 - v100) + ty * (v111 - v110)));
                const scalar_t gy = ((1 - tz) * ((1 - tx) * (v010 - v000) + tx * (v011 - v001)) +
                                     tz * ((1 - tx) * (v110 - v100) + tx * (v111 - v101)));
                const scalar_t gz = ((1 - ty) * ((1 - tx) * (v100 - v000) + tx * (v101 - v001)) +
                                     ty * ((1 - tx) * (v110 - v010) + tx * (v111 - v011)));
                dx += g_j[c] * gx;
                dy += g_j[c] * gy;
                dz += g_j[c] * gz;
              }
              scalar_t* out = gpt + 3 * (i0 + j);
              out[0] = dx * b.gx[j];
              out[1] = dy * b.gy[j];
              out[2] = dz * b.gz[j];
            }
          }
        });
      }
    });
  });
  return {grad_volume, grad_points};
}

}  // namespace

TORCH_LIBRARY_IMPL(torchvol, CPU, m) {
  m.impl("trilinear", &trilinear_cpu);
  m.impl("trilinear_backward", &trilinear_backward_cpu);
}

}  // namespace torchvol
