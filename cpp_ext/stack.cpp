// Density (D, H, W) and emission (C, D, H, W) stacked channels-last into one (D, H, W, 1 + C)
// volume, each voxel's 1 + C values side by side (what one trilinear lookup of every field reads,
// trilinear.h): out[v, 0] = density[v], out[v, 1 + c] = emission[c, v]. A copy, bit for bit:
// torch.cat([density[..., None], emission.permute(1, 2, 3, 0)], -1) gives the same tensor,
// 4-6x slower on CPU (its strided reads of the permuted emission). Voxels are split between
// threads in runs; each run streams the 1 + C input planes and writes its part of the output once.
#include <ATen/ATen.h>
#include <ATen/Dispatch.h>
#include <ATen/Parallel.h>
#include <torch/library.h>

#include <vector>

#include "recycled.h"

namespace torchvol {
namespace {

template <typename scalar_t, int NC>
void interleave(const scalar_t* __restrict__ d, const scalar_t* __restrict__ e, scalar_t* __restrict__ out,
                int64_t n, int64_t channels, int64_t begin, int64_t end) {
  const int64_t C = NC > 0 ? NC : channels, stride = 1 + C;
  for (int64_t v = begin; v < end; ++v) {
    scalar_t* o = out + v * stride;
    o[0] = d[v];
    for (int64_t c = 0; c < C; ++c) o[1 + c] = e[c * n + v];
  }
}

void check_fields(const char* op, const at::Tensor& density, const at::Tensor& emission) {
  TORCH_CHECK(density.dim() == 3, op, ": density must have shape (D, H, W), got ", density.sizes());
  TORCH_CHECK(emission.dim() == 4 && emission.size(1) == density.size(0) && emission.size(2) == density.size(1) &&
                  emission.size(3) == density.size(2),
              op, ": emission must have shape (C, D, H, W) with (D, H, W) = ", density.sizes(), ", got ",
              emission.sizes());
  TORCH_CHECK(emission.scalar_type() == density.scalar_type(), op, ": density and emission must have one dtype, got ",
              density.scalar_type(), " and ", emission.scalar_type());
}

// Fills out (D, H, W, 1 + C), contiguous, from density and emission (checked).
void fill_stacked(const at::Tensor& density, const at::Tensor& emission, at::Tensor& out) {
  const auto d = density.contiguous(), e = emission.contiguous();
  const int64_t C = e.size(0), n = d.numel();
  if (n == 0) return;
  AT_DISPATCH_FLOATING_TYPES(d.scalar_type(), "stack_channels", [&] {
    const scalar_t* dp = d.const_data_ptr<scalar_t>();
    const scalar_t* ep = e.const_data_ptr<scalar_t>();
    scalar_t* op = out.mutable_data_ptr<scalar_t>();
    at::parallel_for(0, n, 1 << 15, [&](int64_t begin, int64_t end) {
      switch (C) {  // the usual channel counts unrolled
        case 1: interleave<scalar_t, 1>(dp, ep, op, n, C, begin, end); break;
        case 3: interleave<scalar_t, 3>(dp, ep, op, n, C, begin, end); break;
        default: interleave<scalar_t, 0>(dp, ep, op, n, C, begin, end);
      }
    });
  });
}

at::Tensor stack_channels_cpu(const at::Tensor& density, const at::Tensor& emission) {
  check_fields("stack_channels", density, emission);
  // (Every element is written; memory recycled where large, recycled.h: a training step stacks
  // its fields afresh.)
  auto out = recycled::empty({density.size(0), density.size(1), density.size(2), 1 + emission.size(0)},
                             density.options());
  fill_stacked(density, emission, out);
  return out;
}

// The same volume written into out, an existing buffer (no fresh pages to fault in: on a
// large volume the first touch of fresh memory costs several times the copy).
void stack_channels_into_cpu(const at::Tensor& density, const at::Tensor& emission, at::Tensor out) {
  check_fields("stack_channels_into", density, emission);
  const std::vector<int64_t> shape = {density.size(0), density.size(1), density.size(2), 1 + emission.size(0)};
  TORCH_CHECK(out.sizes() == c10::IntArrayRef(shape) && out.is_contiguous() &&
                  out.scalar_type() == density.scalar_type() && out.device() == density.device(),
              "stack_channels_into: out must be a contiguous ", density.scalar_type(), " tensor of shape ",
              c10::IntArrayRef(shape), " on ", density.device(), ", got ", out.scalar_type(), " ", out.sizes(),
              out.is_contiguous() ? "" : " (not contiguous)", " on ", out.device());
  fill_stacked(density, emission, out);
}

}  // namespace

TORCH_LIBRARY_IMPL(torchvol, CPU, m) {
  m.impl("stack_channels", &stack_channels_cpu);
  m.impl("stack_channels_into", &stack_channels_into_cpu);
}

}  // namespace torchvol
