// Trilinear lookup of a channels-last grid at many points, and its backward.
//
// volume (D, H, W, C) holds values at integer positions i = 0 .. n - 1 per axis;
// a point p has continuous index i = (p - origin) * scale per axis (x -> W,
// y -> H, z -> D), clamped to [0, n - 1] (border padding), and takes the
// trilinear blend of its 8 neighbours. torch.nn.functional.grid_sample with
// padding_mode="border" is the same map (torchvol/ops/trilinear.py, trilinear_torch).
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

#include "recycled.h"
#include "trilinear.h"

namespace torchvol {
namespace {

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
          b.blend_all(n, vp, st, nc, lanes, outp + i0 * nc, nc);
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
  // (Memory recycled from the previous chunks' volumes: recycled.h.)
  auto grad_volume = volume_grad ? recycled::zeros_like(v) : at::empty({0}, v.options());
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
          cuts = slab_cuts(histogram, n_slabs, sampled);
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
                if (j + b.kAhead < n) b.prefetch(j + b.kAhead, gv, true);
                b.scatter(j, gp + (i0 + j) * nc, gv, st, nc, lanes, z_lo, z_hi);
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
