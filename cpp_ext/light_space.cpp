// Light-space coordinates of points (torchvol/march/scattering.py's LightSpaceVolume), in one pass:
// the lattice coordinates at which a camera sample looks up a light volume's optical depth.
// frame (3, 3) holds the rows u, v, w of an orthonormal frame. Directional light (no origin):
// (p·u, p·v, p·w). Point light at origin o: with q = p - o, (q·u / w', q·v / w', |q|) where
// w' = max(q·w, the dtype's smallest normal) (w > 0 inside the lattice's cone; the floor guards
// rounding). Dot products are summed x, y, z in order. The torch twin
// (torchvol/ops/light_space.py) takes three matrix-vector products and a stack: several passes
// over the points, 10-20x slower at 2 M points.
#include <ATen/ATen.h>
#include <ATen/Dispatch.h>
#include <ATen/Parallel.h>
#include <torch/library.h>

#include <cmath>
#include <limits>
#include <optional>

namespace torchvol {
namespace {

at::Tensor light_coordinates_cpu(const at::Tensor& points, const at::Tensor& frame,
                                 const std::optional<at::Tensor>& origin) {
  TORCH_CHECK(points.dim() == 2 && points.size(1) == 3, "light_coordinates: points must have shape (P, 3), got ",
              points.sizes());
  TORCH_CHECK(frame.dim() == 2 && frame.size(0) == 3 && frame.size(1) == 3,
              "light_coordinates: frame must have shape (3, 3), got ", frame.sizes());
  const bool perspective = origin.has_value() && origin->defined();
  TORCH_CHECK(!perspective || origin->numel() == 3, "light_coordinates: origin must have 3 entries, got ",
              perspective ? origin->numel() : 0);
  const auto dtype = points.scalar_type();
  TORCH_CHECK(frame.scalar_type() == dtype && (!perspective || origin->scalar_type() == dtype),
              "light_coordinates: points, frame and origin must share a dtype, got ", dtype, ", ",
              frame.scalar_type(), (perspective ? ", " : ""), (perspective ? c10::toString(origin->scalar_type()) : ""));
  const auto p = points.contiguous(), f = frame.contiguous();
  const at::Tensor o = perspective ? origin->contiguous() : at::Tensor();
  const int64_t P = p.size(0);
  auto out = at::empty({P, 3}, p.options());
  AT_DISPATCH_FLOATING_TYPES(dtype, "light_coordinates", [&] {
    const scalar_t* pp = p.const_data_ptr<scalar_t>();
    const scalar_t* fp = f.const_data_ptr<scalar_t>();
    scalar_t* outp = out.mutable_data_ptr<scalar_t>();
    scalar_t c[3] = {0, 0, 0};
    if (perspective) {
      for (int a = 0; a < 3; ++a) c[a] = o.const_data_ptr<scalar_t>()[a];
    }
    const scalar_t f00 = fp[0], f01 = fp[1], f02 = fp[2], f10 = fp[3], f11 = fp[4], f12 = fp[5], f20 = fp[6],
                   f21 = fp[7], f22 = fp[8];
    const scalar_t tiny = std::numeric_limits<scalar_t>::min();
    at::parallel_for(0, P, 16384, [&](int64_t begin, int64_t end) {
      for (int64_t i = begin; i < end; ++i) {
        const scalar_t x = pp[3 * i] - c[0], y = pp[3 * i + 1] - c[1], z = pp[3 * i + 2] - c[2];
        const scalar_t u = x * f00 + y * f01 + z * f02, v = x * f10 + y * f11 + z * f12,
                       w = x * f20 + y * f21 + z * f22;
        if (!perspective) {
          outp[3 * i] = u;
          outp[3 * i + 1] = v;
          outp[3 * i + 2] = w;
          continue;
        }
        const scalar_t depth = w > tiny ? w : tiny;
        outp[3 * i] = u / depth;
        outp[3 * i + 1] = v / depth;
        outp[3 * i + 2] = std::sqrt(x * x + y * y + z * z);
      }
    });
  });
  return out;
}

}  // namespace

TORCH_LIBRARY_IMPL(torchvol, CPU, m) { m.impl("light_coordinates", &light_coordinates_cpu); }

}  // namespace torchvol
