// Majorant / minorant of a cell-centred trilinear field per coarse cell.
//
// Coarse cell c (cell_size s fine cells per axis) is reached by the trilinear
// field through fine indices c s - 1 ... (c + 1) s, clamped to the grid: the
// cell's own s values and one neighbour on each side (torchvol/tracking.py).
// Max and min over that box are separable, so three passes (D, H, then W), each
// reading a (outer, n, inner) block and writing (outer, n_coarse, inner), both
// bounds at once, in parallel over the outer x coarse rows.
//
// Bool grids (occupied_voxels' masks) pool the same way: max is any, min is all.
//
// window_reduce pools such coarse grids once more, over the cells an interval of
// the march can touch: out[i] = max (or min) of in[i .. i + span] per axis
// (truncated at the end), separable in the same way; bool grids take the max (any).
#include <ATen/ATen.h>
#include <ATen/Dispatch.h>
#include <ATen/Parallel.h>
#include <torch/library.h>

#include <algorithm>
#include <tuple>

namespace torchvol {
namespace {

template <typename scalar_t>
void pool_axis(const scalar_t* in_max, const scalar_t* in_min, scalar_t* out_max, scalar_t* out_min,
               int64_t outer, int64_t n, int64_t inner, int64_t n_coarse, int64_t s) {
  if (inner == 1) {  // the contiguous axis: one pass along each row
    at::parallel_for(0, outer, 64, [&](int64_t begin, int64_t end) {
      for (int64_t o = begin; o < end; ++o) {
        const scalar_t* a = in_max + o * n;
        const scalar_t* b = in_min + o * n;
        for (int64_t c = 0; c < n_coarse; ++c) {
          const int64_t first = std::max<int64_t>(c * s - 1, 0), last = std::min<int64_t>((c + 1) * s, n - 1);
          scalar_t mx = a[first], mn = b[first];
          for (int64_t j = first + 1; j <= last; ++j) {
            mx = a[j] > mx ? a[j] : mx;
            mn = b[j] < mn ? b[j] : mn;
          }
          out_max[o * n_coarse + c] = mx;
          out_min[o * n_coarse + c] = mn;
        }
      }
    });
    return;
  }
  at::parallel_for(0, outer * n_coarse, 1, [&](int64_t begin, int64_t end) {
    for (int64_t row = begin; row < end; ++row) {
      const int64_t o = row / n_coarse, c = row % n_coarse;
      const int64_t first = std::max<int64_t>(c * s - 1, 0), last = std::min<int64_t>((c + 1) * s, n - 1);
      scalar_t* __restrict__ mx = out_max + row * inner;
      scalar_t* __restrict__ mn = out_min + row * inner;
      std::copy(in_max + (o * n + first) * inner, in_max + (o * n + first + 1) * inner, mx);
      std::copy(in_min + (o * n + first) * inner, in_min + (o * n + first + 1) * inner, mn);
      for (int64_t j = first + 1; j <= last; ++j) {
        const scalar_t* __restrict__ a = in_max + (o * n + j) * inner;
        const scalar_t* __restrict__ b = in_min + (o * n + j) * inner;
        for (int64_t i = 0; i < inner; ++i) {  // one sweep for both bounds; vectorises (no aliasing)
          mx[i] = a[i] > mx[i] ? a[i] : mx[i];
          mn[i] = b[i] < mn[i] ? b[i] : mn[i];
        }
      }
    }
  });
}

std::tuple<at::Tensor, at::Tensor> footprint_bounds_cpu(const at::Tensor& volume, int64_t cell_size) {
  TORCH_CHECK(volume.dim() == 3, "footprint_bounds: volume must have shape (D, H, W), got ", volume.sizes());
  TORCH_CHECK(cell_size >= 1, "footprint_bounds: cell_size must be >= 1, got ", cell_size);
  TORCH_CHECK(volume.numel() > 0, "footprint_bounds: volume must not be empty, got ", volume.sizes());
  const auto v = volume.contiguous();
  const int64_t s = cell_size;
  int64_t dims[3] = {v.size(0), v.size(1), v.size(2)};
  at::Tensor cur_max = v, cur_min = v;
  for (int axis = 0; axis < 3; ++axis) {
    const int64_t n = dims[axis], n_coarse = (n + s - 1) / s;
    int64_t outer = 1, inner = 1;
    for (int a = 0; a < axis; ++a) outer *= dims[a];
    for (int a = axis + 1; a < 3; ++a) inner *= dims[a];
    dims[axis] = n_coarse;
    auto next_max = at::empty({dims[0], dims[1], dims[2]}, v.options());
    auto next_min = at::empty({dims[0], dims[1], dims[2]}, v.options());
    AT_DISPATCH_FLOATING_TYPES_AND(at::kBool, v.scalar_type(), "footprint_bounds", [&] {
      pool_axis<scalar_t>(cur_max.const_data_ptr<scalar_t>(), cur_min.const_data_ptr<scalar_t>(),
                          next_max.mutable_data_ptr<scalar_t>(), next_min.mutable_data_ptr<scalar_t>(), outer, n,
                          inner, n_coarse, s);
    });
    cur_max = next_max;
    cur_min = next_min;
  }
  return {cur_max, cur_min};
}

at::Tensor occupied_voxels_cpu(const at::Tensor& density, const at::Tensor& emission, double threshold) {
  TORCH_CHECK(emission.dim() == 4 && density.dim() == 3 && emission.sizes().slice(1) == density.sizes(),
              "occupied_voxels: emission must have shape (C, D, H, W) and density (D, H, W), got ",
              emission.sizes(), " and ", density.sizes());
  TORCH_CHECK(emission.scalar_type() == density.scalar_type(), "occupied_voxels: dtypes differ: ",
              density.scalar_type(), " and ", emission.scalar_type());
  const auto e = emission.contiguous(), d = density.contiguous();
  auto out = at::empty(d.sizes(), d.options().dtype(at::kBool));
  const int64_t C = e.size(0), n = d.numel();
  AT_DISPATCH_FLOATING_TYPES(d.scalar_type(), "occupied_voxels", [&] {
    const scalar_t* ep = e.const_data_ptr<scalar_t>();
    const scalar_t* dp = d.const_data_ptr<scalar_t>();
    const scalar_t limit = static_cast<scalar_t>(threshold);
    bool* op = out.mutable_data_ptr<bool>();
    at::parallel_for(0, n, 1 << 15, [&](int64_t begin, int64_t end) {
      // Per block of cells, in a small buffer: max(density > limit, max_c |emission_c|) as
      // values (loops over floats vectorise; byte-wise boolean ones did not), then the test.
      constexpr int64_t block = 1024;
      scalar_t level[block];
      for (int64_t first = begin; first < end; first += block) {
        const int64_t count = std::min(block, end - first);
        for (int64_t i = 0; i < count; ++i) level[i] = dp[first + i] > limit ? scalar_t(1) : scalar_t(0);
        for (int64_t c = 0; c < C; ++c) {
          const scalar_t* __restrict__ src = ep + c * n + first;
          for (int64_t i = 0; i < count; ++i) {
            const scalar_t a = src[i] < scalar_t(0) ? -src[i] : src[i];
            level[i] = a > level[i] ? a : level[i];
          }
        }
        for (int64_t i = 0; i < count; ++i) op[first + i] = level[i] > scalar_t(0);
      }
    });
  });
  return out;
}

template <typename scalar_t, bool TakeMax>
inline scalar_t pick(scalar_t a, scalar_t b) {
  if constexpr (TakeMax) {
    return a > b ? a : b;
  } else {
    return a < b ? a : b;
  }
}

template <typename scalar_t, bool TakeMax>
void window_axis(const scalar_t* in, scalar_t* out, int64_t outer, int64_t n, int64_t inner, int64_t span) {
  if (inner == 1) {  // the contiguous axis: whole lines per task (no index division per cell)
    at::parallel_for(0, outer, std::max<int64_t>(1, 8192 / n), [&](int64_t begin, int64_t end) {
      for (int64_t o = begin; o < end; ++o) {
        const scalar_t* __restrict__ src = in + o * n;
        scalar_t* __restrict__ dst = out + o * n;
        for (int64_t i = 0; i < n; ++i) {
          scalar_t v = src[i];
          const int64_t last = std::min(i + span, n - 1);
          for (int64_t j = i + 1; j <= last; ++j) v = pick<scalar_t, TakeMax>(src[j], v);
          dst[i] = v;
        }
      }
    });
    return;
  }
  at::parallel_for(0, outer * n, 16, [&](int64_t begin, int64_t end) {
    for (int64_t row = begin; row < end; ++row) {  // row = (o, i): out[o, i, :] over in[o, i .. i + span, :]
      const int64_t o = row / n, i = row % n, last = std::min(i + span, n - 1);
      scalar_t* __restrict__ dst = out + row * inner;
      const scalar_t* first = in + (o * n + i) * inner;
      std::copy(first, first + inner, dst);
      for (int64_t j = i + 1; j <= last; ++j) {
        const scalar_t* __restrict__ src = in + (o * n + j) * inner;
        for (int64_t k = 0; k < inner; ++k) dst[k] = pick<scalar_t, TakeMax>(src[k], dst[k]);
      }
    }
  });
}

at::Tensor window_reduce_cpu(const at::Tensor& volume, int64_t span, bool take_max) {
  TORCH_CHECK(volume.dim() == 3, "window_reduce: volume must have shape (D, H, W), got ", volume.sizes());
  TORCH_CHECK(span >= 0, "window_reduce: span must be >= 0, got ", span);
  TORCH_CHECK(take_max || volume.scalar_type() != at::kBool, "window_reduce: bool volumes take the max (any)");
  at::Tensor cur = volume.contiguous();
  for (int axis = 0; axis < 3; ++axis) {
    const int64_t n = cur.size(axis);
    if (span == 0 || n == 1) continue;
    int64_t outer = 1, inner = 1;
    for (int a = 0; a < axis; ++a) outer *= cur.size(a);
    for (int a = axis + 1; a < 3; ++a) inner *= cur.size(a);
    auto next = at::empty_like(cur);
    AT_DISPATCH_FLOATING_TYPES_AND(at::kBool, cur.scalar_type(), "window_reduce", [&] {
      const scalar_t* in = cur.const_data_ptr<scalar_t>();
      scalar_t* out = next.mutable_data_ptr<scalar_t>();
      if (take_max) {
        window_axis<scalar_t, true>(in, out, outer, n, inner, span);
      } else {
        window_axis<scalar_t, false>(in, out, outer, n, inner, span);
      }
    });
    cur = next;
  }
  return cur.is_same(volume) ? cur.clone() : cur;
}

}  // namespace

TORCH_LIBRARY_IMPL(torchvol, CPU, m) {
  m.impl("footprint_bounds", &footprint_bounds_cpu);
  m.impl("occupied_voxels", &occupied_voxels_cpu);
  m.impl("window_reduce", &window_reduce_cpu);
}

}  // namespace torchvol
