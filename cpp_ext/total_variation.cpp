// The 3-D total variation prior of a fit, and its gradient, each in one pass over the volume.
//
// volume (..., D, H, W): value = sum over the last three axes of the mean absolute difference
// between neighbouring cells along that axis (an axis of one cell adds nothing); the gradient
// of `grad * value` is, per cell, w_a (sign(v - v_prev) - sign(v_next - v)) over the axes a,
// w_a = grad / (the count of differences along a). The gradient is summed per cell in the
// order of the torch expression's in-place updates (torchvol/ops/total_variation.py), so the
// two agree bit for bit; it is computed per plane of (leading index, z), independently, so it
// does not depend on the thread count. The value is summed in blocks of 256 cells (in the volume's
// precision), the blocks and planes in double, in a fixed order.
#include <ATen/ATen.h>
#include <ATen/Dispatch.h>
#include <ATen/Parallel.h>
#include <torch/library.h>

#include <algorithm>
#include <array>
#include <cmath>
#include <vector>

#include "recycled.h"

namespace torchvol {
namespace {

template <typename scalar_t>
inline scalar_t sign_of(scalar_t x) {
  return static_cast<scalar_t>((x > 0) - (x < 0));
}

// Σ |a[i] - b[i]|, i < n: blocks of 256 summed in 8 lanes of scalar_t (vectorised), the blocks in double.
template <typename scalar_t>
double abs_difference_sum(const scalar_t* a, const scalar_t* b, int64_t n) {
  constexpr int kLanes = 8;
  double total = 0;
  for (int64_t start = 0; start < n; start += 256) {
    const int64_t end = std::min<int64_t>(n, start + 256);
    scalar_t lanes[kLanes] = {};
    int64_t i = start;
    for (; i + kLanes <= end; i += kLanes)
      for (int l = 0; l < kLanes; ++l) lanes[l] += std::abs(a[i + l] - b[i + l]);
    double block = 0;
    for (; i < end; ++i) block += std::abs(a[i] - b[i]);
    for (int l = 0; l < kLanes; ++l) block += lanes[l];
    total += block;
  }
  return total;
}

struct Extent {
  int64_t planes, D, H, W;  // planes = leading count * D
};

Extent extent_of(const char* op, const at::Tensor& volume) {
  TORCH_CHECK(volume.dim() >= 3, op, ": volume must have shape (..., D, H, W), got ", volume.sizes());
  const int64_t D = volume.size(-3), H = volume.size(-2), W = volume.size(-1);
  return {D == 0 ? 0 : volume.numel() / (H * W == 0 ? 1 : H * W), D, H, W};
}

// The number of differences along each axis (z, y, x): the volume's count with that axis one shorter.
std::array<int64_t, 3> counts(const at::Tensor& volume, const Extent& e) {
  const int64_t n = volume.numel();
  const int64_t sizes[3] = {e.D, e.H, e.W};
  std::array<int64_t, 3> out{};
  for (int a = 0; a < 3; ++a) out[a] = sizes[a] > 1 ? n / sizes[a] * (sizes[a] - 1) : 0;
  return out;
}

at::Tensor total_variation_3d_cpu(const at::Tensor& volume) {
  const Extent e = extent_of("total_variation_3d", volume);
  const auto v = volume.contiguous();
  const auto count = counts(v, e);
  const int64_t HW = e.H * e.W;
  std::vector<std::array<double, 3>> sums(static_cast<size_t>(e.planes), {0.0, 0.0, 0.0});
  AT_DISPATCH_FLOATING_TYPES(v.scalar_type(), "total_variation_3d", [&] {
    const scalar_t* vp = v.const_data_ptr<scalar_t>();
    at::parallel_for(0, e.planes, 1, [&](int64_t begin, int64_t end) {
      for (int64_t plane = begin; plane < end; ++plane) {
        const scalar_t* p = vp + plane * HW;
        const bool has_next_z = plane % e.D != e.D - 1;
        double z = 0, y = 0, x = 0;
        // Contiguous runs (each vectorises): the plane against the next, the plane against itself
        // a row on, each row against itself a cell on.
        if (has_next_z) z = abs_difference_sum(p + HW, p, HW);
        y = abs_difference_sum(p + e.W, p, HW - e.W);
        for (int64_t j = 0; j < e.H; ++j) x += abs_difference_sum(p + j * e.W + 1, p + j * e.W, e.W - 1);
        sums[plane] = {z, y, x};
      }
    });
  });
  double total[3] = {0, 0, 0};
  for (const auto& s : sums)
    for (int a = 0; a < 3; ++a) total[a] += s[a];
  double value = 0;
  for (int a = 0; a < 3; ++a) value += count[a] > 0 ? total[a] / static_cast<double>(count[a]) : 0.0;
  return at::scalar_tensor(value, v.options());
}

// out (the volume's shape, contiguous) = [out +] the gradient of grad_value * value: with
// accumulate, each cell's gradient is summed first, then added to out (one pass, no volume of its own).
template <bool accumulate>
void total_variation_gradient(const at::Tensor& volume, const Extent& e, double grad_value, at::Tensor& out) {
  const auto v = volume.contiguous();
  const auto count = counts(v, e);
  const int64_t HW = e.H * e.W;
  AT_DISPATCH_FLOATING_TYPES(v.scalar_type(), "total_variation_3d_backward", [&] {
    const scalar_t g = static_cast<scalar_t>(grad_value);
    scalar_t w[3];  // grad / count in the volume's precision, as the torch expression divides
    for (int a = 0; a < 3; ++a) w[a] = count[a] > 0 ? g / static_cast<scalar_t>(static_cast<double>(count[a])) : 0;
    const scalar_t* vp = v.const_data_ptr<scalar_t>();
    scalar_t* op = out.mutable_data_ptr<scalar_t>();
    at::parallel_for(0, e.planes, 1, [&](int64_t begin, int64_t end) {
      std::vector<scalar_t> row_sum(accumulate ? e.W : 0);
      for (int64_t plane = begin; plane < end; ++plane) {
        const scalar_t* p = vp + plane * HW;
        scalar_t* o = op + plane * HW;
        const int64_t k = plane % e.D;
        const bool prev_z = k > 0, next_z = k + 1 < e.D;
        const int64_t W = e.W;
        for (int64_t j = 0; j < e.H; ++j) {
          const scalar_t* c = p + j * W;
          scalar_t* acc = accumulate ? row_sum.data() : o + j * W;
          // One pass over the row per neighbour (each vectorises); per cell the terms come in the
          // torch expression's order: per axis z, y, x, the pair before it (+), then the pair after (-).
          for (int64_t i = 0; i < W; ++i) acc[i] = 0;
          if (prev_z) {
            const scalar_t* q = c - HW;
            for (int64_t i = 0; i < W; ++i) acc[i] += sign_of<scalar_t>(c[i] - q[i]) * w[0];
          }
          if (next_z) {
            const scalar_t* q = c + HW;
            for (int64_t i = 0; i < W; ++i) acc[i] -= sign_of<scalar_t>(q[i] - c[i]) * w[0];
          }
          if (j > 0) {
            const scalar_t* q = c - W;
            for (int64_t i = 0; i < W; ++i) acc[i] += sign_of<scalar_t>(c[i] - q[i]) * w[1];
          }
          if (j + 1 < e.H) {
            const scalar_t* q = c + W;
            for (int64_t i = 0; i < W; ++i) acc[i] -= sign_of<scalar_t>(q[i] - c[i]) * w[1];
          }
          for (int64_t i = 1; i < W; ++i) acc[i] += sign_of<scalar_t>(c[i] - c[i - 1]) * w[2];
          for (int64_t i = 0; i + 1 < W; ++i) acc[i] -= sign_of<scalar_t>(c[i + 1] - c[i]) * w[2];
          if (accumulate) {
            scalar_t* out_row = o + j * W;
            for (int64_t i = 0; i < W; ++i) out_row[i] += acc[i];
          }
        }
      }
    });
  });
}

at::Tensor total_variation_3d_backward_cpu(const at::Tensor& grad, const at::Tensor& volume) {
  const Extent e = extent_of("total_variation_3d_backward", volume);
  TORCH_CHECK(grad.numel() == 1, "total_variation_3d_backward: grad must have one element, got ", grad.sizes());
  auto out = recycled::empty(volume.sizes(), volume.options());
  total_variation_gradient<false>(volume, e, grad.item<double>(), out);
  return out;
}

void total_variation_3d_accumulate_cpu(at::Tensor out, const at::Tensor& volume, double weight) {
  const Extent e = extent_of("total_variation_3d_accumulate_", volume);
  TORCH_CHECK(out.sizes() == volume.sizes() && out.is_contiguous() && out.scalar_type() == volume.scalar_type() &&
                  out.device() == volume.device(),
              "total_variation_3d_accumulate_: out must be a contiguous ", volume.scalar_type(), " tensor of shape ",
              volume.sizes(), ", got ", out.scalar_type(), " ", out.sizes(), out.is_contiguous() ? "" : " (not contiguous)");
  TORCH_CHECK(!out.is_same(volume), "total_variation_3d_accumulate_: out must not be the volume");
  total_variation_gradient<true>(volume, e, weight, out);
}

}  // namespace

TORCH_LIBRARY_IMPL(torchvol, CPU, m) {
  m.impl("total_variation_3d", &total_variation_3d_cpu);
  m.impl("total_variation_3d_backward", &total_variation_3d_backward_cpu);
  m.impl("total_variation_3d_accumulate_", &total_variation_3d_accumulate_cpu);
}

}  // namespace torchvol
