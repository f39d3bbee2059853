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
#include <ATen/ATen.h>
#include <ATen/Dispatch.h>
#include <ATen/Parallel.h>
#include <torch/library.h>

#include <algorithm>
#include <cstring>
#include <tuple>
#include <vector>

namespace torchvol {
namespace {

template <typename scalar_t>
struct Corner {  // one axis: lower index, upper index, weight of the upper one, d(index)/d(point)
  int64_t i0, i1;
  scalar_t t, didp;
};

template <typename scalar_t>
inline Corner<scalar_t> corner(scalar_t p, scalar_t origin, scalar_t scale, int64_t n) {
  scalar_t i = (p - origin) * scale;
  scalar_t didp = scale;
  const scalar_t top = static_cast<scalar_t>(n - 1);
  if (!(i > scalar_t(0))) {  // also NaN: the first cell
    i = scalar_t(0);
    didp = scalar_t(0);
  } else if (i >= top) {
    i = top;
    didp = scalar_t(0);
  }
  const int64_t i0 = static_cast<int64_t>(i);
  return {i0, std::min(i0 + 1, n - 1), i - static_cast<scalar_t>(i0), didp};
}

template <typename scalar_t>
struct Lookup {
  int64_t index[8];
  scalar_t weight[8];
  Corner<scalar_t> x, y, z;
};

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

template <typename scalar_t>
inline Lookup<scalar_t> locate(const scalar_t* p, const scalar_t* origin, const scalar_t* scale, int64_t D,
                               int64_t H, int64_t W, const Strides& st) {
  Lookup<scalar_t> l;
  l.x = corner(p[0], origin[0], scale[0], W);
  l.y = corner(p[1], origin[1], scale[1], H);
  l.z = corner(p[2], origin[2], scale[2], D);
  const int64_t zs[2] = {l.z.i0, l.z.i1}, ys[2] = {l.y.i0, l.y.i1}, xs[2] = {l.x.i0, l.x.i1};
  const scalar_t wz[2] = {1 - l.z.t, l.z.t}, wy[2] = {1 - l.y.t, l.y.t}, wx[2] = {1 - l.x.t, l.x.t};
  int k = 0;
  for (int a = 0; a < 2; ++a)
    for (int b = 0; b < 2; ++b)
      for (int c = 0; c < 2; ++c, ++k) {
        l.index[k] = zs[a] * st.d + ys[b] * st.h + xs[c] * st.w;
        l.weight[k] = wz[a] * wy[b] * wx[c];
      }
  return l;
}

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
    at::parallel_for(0, P, 2048, [&](int64_t begin, int64_t end) {
      for (int64_t i = begin; i < end; ++i) {
        const auto l = locate(pp + 3 * i, op, sp, D, H, W, st);
        for (int64_t c = 0; c < C; ++c) {
          scalar_t acc = 0;
          const scalar_t* q = vp + c * st.c;
          for (int k = 0; k < 8; ++k) acc += l.weight[k] * q[l.index[k]];
          outp[i * C + c] = acc;
        }
      }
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
    if (volume_grad) {
      // The volume is cut into slabs along z, one task each; every task reads all points
      // and scatters only the corners in its slab: no per-thread copies of the volume
      // to zero and sum, and each cell's sum runs over the points in order, so the
      // result does not depend on the thread count. The cuts balance the points' z
      // (from a sample of them).
      scalar_t* gv = grad_volume.mutable_data_ptr<scalar_t>();
      const int64_t n_slabs = std::max<int64_t>(1, std::min<int64_t>({at::get_num_threads(), D, (P + 4095) / 4096}));
      std::vector<int64_t> cuts(n_slabs + 1, 0);
      cuts[n_slabs] = D;
      if (n_slabs > 1) {
        std::vector<int64_t> histogram(D, 0);
        const int64_t stride = std::max<int64_t>(1, P / 65536);
        int64_t sampled = 0;
        for (int64_t i = 0; i < P; i += stride, ++sampled) ++histogram[corner(pp[3 * i + 2], op[2], sp[2], D).i0];
        int64_t running = 0, slab = 1;
        for (int64_t z = 0; z < D && slab < n_slabs; ++z) {
          running += histogram[z];
          while (slab < n_slabs && running * n_slabs >= slab * sampled) cuts[slab++] = z + 1;
        }
        for (; slab < n_slabs; ++slab) cuts[slab] = D;
      }
      at::parallel_for(0, n_slabs, 1, [&](int64_t begin, int64_t end) {
        for (int64_t slab = begin; slab < end; ++slab) {
          const int64_t z_lo = cuts[slab], z_hi = cuts[slab + 1];
          if (z_lo >= z_hi) continue;
          const bool whole = z_lo == 0 && z_hi == D;  // one slab: every corner is in it
          for (int64_t i = 0; i < P; ++i) {
            const auto l = [&] {
              return locate(pp + 3 * i, op, sp, D, H, W, st);
            };
            const scalar_t* gi = gp + i * C;
            if (whole) {
              const auto all = l();
              for (int k = 0; k < 8; ++k)
                for (int64_t c = 0; c < C; ++c) gv[all.index[k] + c * st.c] += all.weight[k] * gi[c];
              continue;
            }
            const auto cz = corner(pp[3 * i + 2], op[2], sp[2], D);
            if (cz.i1 < z_lo || cz.i0 >= z_hi) continue;  // no corner in this slab
            const auto some = l();
            for (int a = 0; a < 2; ++a) {
              const int64_t z = a == 0 ? cz.i0 : cz.i1;
              if (z < z_lo || z >= z_hi) continue;
              for (int k = 4 * a; k < 4 * a + 4; ++k)
                for (int64_t c = 0; c < C; ++c) gv[some.index[k] + c * st.c] += some.weight[k] * gi[c];
            }
          }
        }
      });
    }
    if (points_grad) {
      scalar_t* gpt = grad_points.mutable_data_ptr<scalar_t>();
      at::parallel_for(0, P, 2048, [&](int64_t begin, int64_t end) {
        for (int64_t i = begin; i < end; ++i) {
          const auto l = locate(pp + 3 * i, op, sp, D, H, W, st);
          const scalar_t* gi = gp + i * C;
          // d value / d t per axis: differences of the corner values along that axis,
          // blended over the other two; times d t / d p (0 where clamped).
          const scalar_t tx = l.x.t, ty = l.y.t, tz = l.z.t;
          scalar_t dx = 0, dy = 0, dz = 0;
          for (int64_t c = 0; c < C; ++c) {
            const scalar_t* q = vp + c * st.c;
            const scalar_t v000 = q[l.index[0]], v001 = q[l.index[1]], v010 = q[l.index[2]], v011 = q[l.index[3]];
            const scalar_t v100 = q[l.index[4]], v101 = q[l.index[5]], v110 = q[l.index[6]], v111 = q[l.index[7]];
            const scalar_t gx = ((1 - tz) * ((1 - ty) * (v001 - v000) + ty * (v011 - v010)) +
                                 tz * ((1 - ty) * (v101 - v100) + ty * (v111 - v110)));
            const scalar_t gy = ((1 - tz) * ((1 - tx) * (v010 - v000) + tx * (v011 - v001)) +
                                 tz * ((1 - tx) * (v110 - v100) + tx * (v111 - v101)));
            const scalar_t gz = ((1 - ty) * ((1 - tx) * (v100 - v000) + tx * (v101 - v001)) +
                                 ty * ((1 - tx) * (v110 - v010) + tx * (v111 - v011)));
            dx += gi[c] * gx;
            dy += gi[c] * gy;
            dz += gi[c] * gz;
          }
          gpt[3 * i] = dx * l.x.didp;
          gpt[3 * i + 1] = dy * l.y.didp;
          gpt[3 * i + 2] = dz * l.z.didp;
        }
      });
    }
  });
  return {grad_volume, grad_points};
}

}  // namespace

TORCH_LIBRARY_IMPL(torchvol, CPU, m) {
  m.impl("trilinear", &trilinear_cpu);
  m.impl("trilinear_backward", &trilinear_backward_cpu);
}

}  // namespace torchvol
