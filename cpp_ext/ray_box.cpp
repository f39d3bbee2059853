// Ray / axis-aligned box clipping (slab method, Kay & Kajiya 1986; pbrt-v4
// Bounds3::IntersectP). Discrete and non-differentiable: the renderer uses the
// interval only to place samples; values that carry gradients are computed in
// torch from the returned t.
#include <ATen/ATen.h>
#include <ATen/Dispatch.h>
#include <ATen/Parallel.h>
#include <torch/library.h>

#include <limits>
#include <tuple>

namespace torchvol {
namespace {

template <typename scalar_t>
void ray_box_kernel(const scalar_t* origins, const scalar_t* directions, const scalar_t* bounds,
                    scalar_t* t_near, scalar_t* t_far, int64_t n_rays) {
  constexpr scalar_t inf = std::numeric_limits<scalar_t>::infinity();
  at::parallel_for(0, n_rays, 2048, [&](int64_t begin, int64_t end) {
    for (int64_t r = begin; r < end; ++r) {
      scalar_t lo_t = -inf, hi_t = inf;
      for (int64_t a = 0; a < 3; ++a) {
        const scalar_t o = origins[3 * r + a];
        const scalar_t d = directions[3 * r + a];
        const scalar_t lo = bounds[a], hi = bounds[3 + a];
        scalar_t t0, t1;
        if (d == scalar_t(0)) {
          // Parallel to this slab: inside it for every t, or never.
          const bool inside = (o >= lo) && (o <= hi);
          t0 = inside ? -inf : inf;
          t1 = inside ? inf : -inf;
        } else {
          const scalar_t inv = scalar_t(1) / d;
          const scalar_t ta = (lo - o) * inv, tb = (hi - o) * inv;
          t0 = ta < tb ? ta : tb;
          t1 = ta < tb ? tb : ta;
        }
        lo_t = t0 > lo_t ? t0 : lo_t;
        hi_t = t1 < hi_t ? t1 : hi_t;
      }
      lo_t = lo_t > scalar_t(0) ? lo_t : scalar_t(0);  // rays that start inside
      const bool hit = hi_t > lo_t;
      t_near[r] = hit ? lo_t : scalar_t(0);
      t_far[r] = hit ? hi_t : scalar_t(0);
    }
  });
}

std::tuple<at::Tensor, at::Tensor> ray_box_intersect_cpu(const at::Tensor& origins,
                                                         const at::Tensor& directions,
                                                         const at::Tensor& bounds) {
  TORCH_CHECK(origins.dim() == 2 && origins.size(1) == 3,
              "ray_box_intersect: origins must have shape (N, 3), got ", origins.sizes());
  TORCH_CHECK(directions.sizes() == origins.sizes(),
              "ray_box_intersect: directions must have the shape of origins ", origins.sizes(),
              ", got ", directions.sizes());
  TORCH_CHECK(bounds.dim() == 2 && bounds.size(0) == 2 && bounds.size(1) == 3,
              "ray_box_intersect: bounds must have shape (2, 3), got ", bounds.sizes());
  TORCH_CHECK(origins.scalar_type() == directions.scalar_type() &&
                  origins.scalar_type() == bounds.scalar_type(),
              "ray_box_intersect: origins, directions and bounds must share a dtype, got ",
              origins.scalar_type(), ", ", directions.scalar_type(), ", ", bounds.scalar_type());
  TORCH_CHECK(origins.device().is_cpu() && directions.device().is_cpu() && bounds.device().is_cpu(),
              "ray_box_intersect: the C++ kernel runs on CPU tensors");
  const auto o = origins.contiguous();
  const auto d = directions.contiguous();
  const auto b = bounds.contiguous();
  const int64_t n_rays = o.size(0);
  auto t_near = at::empty({n_rays}, o.options());
  auto t_far = at::empty({n_rays}, o.options());
  AT_DISPATCH_FLOATING_TYPES(o.scalar_type(), "ray_box_intersect", [&] {
    ray_box_kernel<scalar_t>(o.const_data_ptr<scalar_t>(), d.const_data_ptr<scalar_t>(),
                             b.const_data_ptr<scalar_t>(), t_near.mutable_data_ptr<scalar_t>(),
                             t_far.mutable_data_ptr<scalar_t>(), n_rays);
  });
  return {t_near, t_far};
}

}  // namespace

TORCH_LIBRARY_IMPL(torchvol, CPU, m) { m.impl("ray_box_intersect", &ray_box_intersect_cpu); }

}  // namespace torchvol
