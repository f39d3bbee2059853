// Majorant / minorant of a cell-centred trilinear field per coarse cell.
//
// Coarse cell c (cell_size s fine cells per axis) is reached by the trilinear
// field through fine indices c s - 1 ... (c + 1) s, clamped to the grid: the
// cell's own s values and one neighbour on each side (torchvol/march/tracking.py).
// Max and min over that box are separable: reduced along D, then H, then W, both
// bounds at once, one coarse z-slab per task (footprint_slabs).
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
#include <memory>
#include <utility>

namespace torchvol {
namespace {

// Rows first .. last (each of length n) of two row-major blocks folded into one row each:
// out_max = their max, out_min = their min, the first row copied and the others folded in
// order with a > m ? a : m (and <), both bounds in one sweep, which vectorises.
template <typename scalar_t>
void fold_rows(const scalar_t* in_max, const scalar_t* in_min, int64_t first, int64_t last, int64_t n,
               scalar_t* __restrict__ out_max, scalar_t* __restrict__ out_min) {
  std::copy(in_max + first * n, in_max + (first + 1) * n, out_max);
  std::copy(in_min + first * n, in_min + (first + 1) * n, out_min);
  for (int64_t row = first + 1; row <= last; ++row) {
    const scalar_t* __restrict__ a = in_max + row * n;
    const scalar_t* __restrict__ b = in_min + row * n;
    for (int64_t i = 0; i < n; ++i) {
      out_max[i] = a[i] > out_max[i] ? a[i] : out_max[i];
      out_min[i] = b[i] < out_min[i] ? b[i] : out_min[i];
    }
  }
}

// One coarse z-slab at a time, per thread: the slab's planes folded into one (max and min
// per (y, x)), its rows folded per coarse y, then each row's runs per coarse x; the same
// comparisons, in the same order, as reducing the whole volume along D, then H, then W,
// without writing the two intermediate volumes (at cell_size 2 they are half and a quarter
// of the grid, twice: most of the time).
template <typename scalar_t>
void footprint_slabs(const scalar_t* volume, int64_t D, int64_t H, int64_t W, int64_t s, scalar_t* out_max,
                     scalar_t* out_min) {
  const int64_t Dc = (D + s - 1) / s, Hc = (H + s - 1) / s, Wc = (W + s - 1) / s, plane = H * W;
  const auto span = [s](int64_t c, int64_t n) {  // the fine indices coarse cell c's footprint reaches
    return std::make_pair(std::max<int64_t>(c * s - 1, 0), std::min<int64_t>((c + 1) * s, n - 1));
  };
  at::parallel_for(0, Dc, 1, [&](int64_t begin, int64_t end) {
    std::unique_ptr<scalar_t[]> plane_max(new scalar_t[plane]), plane_min(new scalar_t[plane]),
        row_max(new scalar_t[W]), row_min(new scalar_t[W]);
    for (int64_t cz = begin; cz < end; ++cz) {
      const auto [z0, z1] = span(cz, D);
      scalar_t* pmx = plane_max.get();
      scalar_t* pmn = plane_min.get();
      fold_rows(volume, volume, z0, z1, plane, pmx, pmn);  // the slab's planes
      for (int64_t cy = 0; cy < Hc; ++cy) {
        const auto [y0, y1] = span(cy, H);
        scalar_t* rmx = row_max.get();
        scalar_t* rmn = row_min.get();
        fold_rows(pmx, pmn, y0, y1, W, rmx, rmn);  // that plane's rows of coarse row cy
        scalar_t* omx = out_max + (cz * Hc + cy) * Wc;
        scalar_t* omn = out_min + (cz * Hc + cy) * Wc;
        for (int64_t cx = 0; cx < Wc; ++cx) {
          const auto [x0, x1] = span(cx, W);
          scalar_t mx = rmx[x0], mn = rmn[x0];
          for (int64_t x = x0 + 1; x <= x1; ++x) {
            mx = rmx[x] > mx ? rmx[x] : mx;
            mn = rmn[x] < mn ? rmn[x] : mn;
          }
          omx[cx] = mx;
          omn[cx] = mn;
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
  const int64_t s = cell_size, D = v.size(0), H = v.size(1), W = v.size(2);
  auto out_max = at::empty({(D + s - 1) / s, (H + s - 1) / s, (W + s - 1) / s}, v.options());
  auto out_min = at::empty_like(out_max);
  if (v.scalar_type() == at::kBool) {  // as bytes 0 / 1: the same max and min, and the loops vectorise
    footprint_slabs<uint8_t>(reinterpret_cast<const uint8_t*>(v.const_data_ptr<bool>()), D, H, W, s,
                             reinterpret_cast<uint8_t*>(out_max.mutable_data_ptr<bool>()),
                             reinterpret_cast<uint8_t*>(out_min.mutable_data_ptr<bool>()));
    return {out_max, out_min};
  }
  AT_DISPATCH_FLOATING_TYPES(v.scalar_type(), "footprint_bounds", [&] {
    footprint_slabs<scalar_t>(v.const_data_ptr<scalar_t>(), D, H, W, s, out_max.mutable_data_ptr<scalar_t>(),
                              out_min.mutable_data_ptr<scalar_t>());
  });
  return {out_max, out_min};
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
      // Per block of cells, in a small buffer: density > limit, or some emission channel
      // != 0 (NaN too, as the twin: a NaN must not be skipped out of sight), as values 1 / 0
      // (loops over floats vectorise; byte-wise boolean ones did not), then the test.
      constexpr int64_t block = 1024;
      scalar_t level[block];
      for (int64_t first = begin; first < end; first += block) {
        const int64_t count = std::min(block, end - first);
        for (int64_t i = 0; i < count; ++i) level[i] = dp[first + i] > limit ? scalar_t(1) : scalar_t(0);
        for (int64_t c = 0; c < C; ++c) {
          const scalar_t* __restrict__ src = ep + c * n + first;
          for (int64_t i = 0; i < count; ++i) level[i] = src[i] != scalar_t(0) ? scalar_t(1) : level[i];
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
    // Per line, the window's offsets in the outer loop: each pass a shifted comparison over the
    // line, which vectorises; per cell the same picks in the same order (offset 1, 2, ...).
    at::parallel_for(0, outer, std::max<int64_t>(1, 8192 / n), [&](int64_t begin, int64_t end) {
      for (int64_t o = begin; o < end; ++o) {
        const scalar_t* __restrict__ src = in + o * n;
        scalar_t* __restrict__ dst = out + o * n;
        std::copy(src, src + n, dst);
        for (int64_t j = 1; j <= std::min(span, n - 1); ++j) {
          const scalar_t* __restrict__ shifted = src + j;
          for (int64_t i = 0; i < n - j; ++i) dst[i] = pick<scalar_t, TakeMax>(shifted[i], dst[i]);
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
